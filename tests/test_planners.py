"""CEM / MPPI / random shooting and the sequential-QP planner, on models with known answers."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from hybrid.core import Proposal
from hybrid.models import EnsembleDynamics
from hybrid.mpc import LinearModel, LinearMPC, MPCSolution
from hybrid.planners import CEMPlanner, QPPlanner, QPPlannerConfig, SamplingConfig, TrajectoryScorer
from hybrid.tasks import Task, drone_task
from tests.builders import HORIZON, STATES, cem, qp
from tests.fake_models import RewardingLinearDynamics, ScaledEnsemble


def reference_mpc(drone: gym.Env, horizon: int = HORIZON) -> LinearMPC:
    """The drone's reward as the primer's MPC: outputs (height error, velocity, thrust)."""
    config, model = drone.unwrapped.config, drone.unwrapped.observation_model()
    outputs = LinearModel(
        model.A, model.B, C=[[1, 0, -1], [0, 1, 0], [0, 0, 0]], D=[[0], [0], [1]], c=model.c
    )
    weights = np.diag([1.0, config.velocity_weight, config.thrust_weight / config.max_thrust**2])
    return LinearMPC(outputs, horizon, Q=weights, S=np.zeros((1, 1)), u_min=0.0, u_max=config.max_thrust)


def optimum(drone: gym.Env, obs: np.ndarray, horizon: int = HORIZON) -> MPCSolution:
    config = drone.unwrapped.config
    return reference_mpc(drone, horizon).solve(
        obs.astype(np.float64), [0.0, 0.0, config.hover_thrust], np.array([config.hover_thrust])
    )


@pytest.mark.parametrize("obs", STATES, ids=["climb", "descend", "falling", "hover"])
def test_qp_planner_on_the_exact_model_gives_the_linear_mpc_action(drone, exact, obs) -> None:
    solution = optimum(drone, obs)
    plan = qp(exact, drone).plan(torch.as_tensor(obs))
    assert plan.ok and solution.ok
    assert abs(float(plan.actions[0, 0]) - solution.u[0, 0]) < 1e-4
    assert plan.expected_return == pytest.approx(-solution.cost, rel=1e-6, abs=1e-8)


def test_linearisation_recovers_the_exact_model_and_the_cost(drone, exact) -> None:
    planner = qp(exact, drone)
    obs = torch.tensor([1.0, 0.5, 2.0], dtype=torch.float64)
    nominal = torch.linspace(5.0, 15.0, HORIZON, dtype=torch.float64)[:, None]
    local = planner.local_model(obs, nominal)
    truth = drone.unwrapped.observation_model()
    np.testing.assert_allclose(local.A, np.broadcast_to(truth.A, local.A.shape), atol=1e-12)
    np.testing.assert_allclose(local.B, np.broadcast_to(truth.B, local.B.shape), atol=1e-12)
    np.testing.assert_allclose(local.c, np.broadcast_to(truth.c, local.c.shape), atol=1e-12)
    config = drone.unwrapped.config
    # -r = (p - ref)^2 + w_v v^2 + w_t ((u - m g) / u_max)^2 in z = (p, v, ref, u)
    thrust = config.thrust_weight / config.max_thrust**2
    hessian = 2 * np.array(
        [[1, 0, -1, 0], [0, config.velocity_weight, 0, 0], [-1, 0, 1, 0], [0, 0, 0, thrust]]
    )
    np.testing.assert_allclose(local.hessian, np.broadcast_to(hessian, local.hessian.shape), atol=1e-12)
    p, v, ref = local.states[:, 0], local.states[:, 1], local.states[:, 2]
    u = nominal[:, 0].numpy()
    gradient = np.stack(
        [
            2 * (p - ref),
            2 * config.velocity_weight * v,
            -2 * (p - ref),
            2 * thrust * (u - config.hover_thrust),
        ],
        axis=1,
    )
    np.testing.assert_allclose(local.gradient, gradient, atol=1e-10)


def test_linearisation_of_the_ensemble_matches_finite_differences(drone) -> None:
    torch.manual_seed(0)
    model = EnsembleDynamics(3, 1).double()
    planner = QPPlanner(model, drone_task(drone), drone.action_space, QPPlannerConfig(horizon=5))
    obs = torch.tensor([1.0, 0.2, 2.0], dtype=torch.float64)
    nominal = torch.tensor([[3.0], [8.0], [12.0], [6.0], [10.0]], dtype=torch.float64)
    local = planner.local_model(obs, nominal)
    step = 1e-6
    for t in range(5):
        z = np.concatenate([local.states[t], nominal[t].numpy()])
        columns = []
        for i in range(4):
            shift = np.zeros(4)
            shift[i] = step
            plus, minus = (torch.as_tensor((z + s)[None]) for s in (shift, -shift))
            with torch.no_grad():
                difference = (
                    model.predict(plus[:, :3], plus[:, 3:]).mean
                    - model.predict(minus[:, :3], minus[:, 3:]).mean
                )
            columns.append(difference.mean(dim=0)[0].numpy() / (2 * step))
        jacobian = np.stack(columns, axis=1)
        np.testing.assert_allclose(np.hstack([local.A[t], local.B[t]]), jacobian, rtol=1e-6, atol=1e-8)


def test_learned_reward_path_gives_the_known_reward_plan(drone) -> None:
    """The reward head's exact Hessian and the known reward's Gauss-Newton agree on a quadratic."""
    task = drone_task(drone)
    learned = RewardingLinearDynamics(drone.unwrapped.observation_model(), task.reward)
    unknown = Task("hybrid/DroneAltitude-v0", None, task.termination)
    obs = STATES[0]
    planner = QPPlanner(learned, unknown, drone.action_space, QPPlannerConfig(horizon=HORIZON))
    plan = planner.plan(torch.as_tensor(obs))
    assert plan.ok
    assert abs(float(plan.actions[0, 0]) - optimum(drone, obs).u[0, 0]) < 1e-4


@pytest.mark.parametrize("make", ["cem", "mppi", "qp"])
def test_planners_bring_the_drone_to_the_reference_within_bounds(drone, exact, make) -> None:
    planner = qp(exact, drone) if make == "qp" else cem(exact, drone, update=make)
    obs, _ = drone.reset(seed=0, options={"height": 1.0, "reference": 2.5})
    for _ in range(80):
        plan = planner.plan(torch.as_tensor(obs))
        assert plan.ok, plan.reason
        actions = plan.actions.numpy()
        assert (actions >= 0.0).all() and (actions <= drone.unwrapped.config.max_thrust).all()
        obs, _, terminated, _, _ = drone.step(actions[0].astype(np.float32))
        assert not terminated
    assert abs(obs[0] - 2.5) < 0.05 and abs(obs[1]) < 0.1


@pytest.mark.parametrize("update", ["cem", "mppi"])
def test_sampling_cost_falls_across_iterations(drone, exact, update) -> None:
    for seed, obs in enumerate(STATES[:3]):
        plan = cem(exact, drone, update=update, seed=seed).plan(torch.as_tensor(obs))
        assert plan.stats["planner/elite_return_last"] > plan.stats["planner/elite_return_first"]


@pytest.mark.parametrize("update", ["cem", "mppi", "random_shooting"])
def test_plans_stay_in_a_tight_box_even_from_a_proposal_outside_it(drone, exact, update) -> None:
    box = gym.spaces.Box(5.0, 12.0, shape=(1,), dtype=np.float32)
    planner = CEMPlanner(exact, drone_task(drone), box, SamplingConfig(horizon=HORIZON, update=update))
    outside = Proposal(torch.full((HORIZON, 1), 30.0), torch.zeros(HORIZON + 1, 3), torch.zeros(HORIZON))
    for obs in STATES:
        plan = planner.plan(torch.as_tensor(obs), outside)
        assert plan.ok
        assert float(plan.actions.min()) >= 5.0 and float(plan.actions.max()) <= 12.0


def test_same_seed_same_plan_other_seed_other_plan(drone, exact) -> None:
    obs = torch.as_tensor(STATES[1])
    first, second = cem(exact, drone, seed=3).plan(obs), cem(exact, drone, seed=3).plan(obs)
    assert torch.equal(first.actions, second.actions) and first.expected_return == second.expected_return
    assert not torch.equal(first.actions, cem(exact, drone, seed=4).plan(obs).actions)


def test_a_good_proposal_seeds_the_samples(drone, exact) -> None:
    obs = STATES[0]
    solution = optimum(drone, obs)
    proposal = Proposal(torch.tensor(solution.u), torch.zeros(HORIZON + 1, 3), torch.zeros(HORIZON))
    seeded = cem(exact, drone, population=50, elites=5, iterations=1).plan(torch.as_tensor(obs), proposal)
    unseeded = cem(exact, drone, population=50, elites=5, iterations=1).plan(torch.as_tensor(obs))
    assert seeded.expected_return == pytest.approx(-solution.cost, rel=1e-9)
    assert seeded.expected_return > unseeded.expected_return


def test_scorer_matches_step_by_step_simulation() -> None:
    """Candidate i on member i mod E ("split"), every candidate on every member ("all")."""
    model = ScaledEnsemble(size=2, ensemble_size=3)
    task = Task("scaled", None, None)
    rng = np.random.default_rng(0)
    obs = rng.normal(size=2)
    actions = rng.normal(size=(7, 4, 2))  # 7 candidates: not a multiple of 3 members

    def simulate(candidate: np.ndarray, gain: float) -> tuple[float, np.ndarray]:
        state, total, states = obs.copy(), 0.0, []
        for action in candidate:
            state = state + gain * action
            total -= (state**2).sum()
            states.append(state)
        return total, np.array(states)

    split = TrajectoryScorer(model, task, "split").score(torch.as_tensor(obs), torch.as_tensor(actions))
    expected = [simulate(actions[i], 1.0 + 0.5 * (i % 3))[0] for i in range(7)]
    np.testing.assert_allclose(split.returns.numpy(), expected, rtol=1e-12)

    penalty = 0.3
    every = TrajectoryScorer(model, task, "all", disagreement_penalty=penalty)
    scores = every.score(torch.as_tensor(obs), torch.as_tensor(actions))
    for i in range(7):
        runs = [simulate(actions[i], 1.0 + 0.5 * e) for e in range(3)]
        spread = np.stack([states for _, states in runs]).std(axis=0, ddof=1).mean(axis=-1).sum()
        np.testing.assert_allclose(scores.disagreement[i].item(), spread, rtol=1e-12)
        np.testing.assert_allclose(
            scores.returns[i].item(), np.mean([r for r, _ in runs]) - penalty * spread, rtol=1e-12
        )


def test_discount_and_termination_are_applied(drone, exact) -> None:
    task = drone_task(drone)
    actions = torch.zeros(1, 30, 1, dtype=torch.float64)  # free fall from 1 m crashes within 30 steps
    obs = torch.tensor([1.0, 0.0, 1.0], dtype=torch.float64)
    total = TrajectoryScorer(exact, task).score(obs, actions).returns.item()
    discounted = TrajectoryScorer(exact, task, discount=0.9).score(obs, actions).returns.item()
    state, expected, expected_discounted = obs, 0.0, 0.0
    for t in range(30):
        next_state = exact.predict(state[None], actions[0, t][None]).mean[0, 0]
        reward = task.reward(state, actions[0, t], next_state).item()
        expected += reward
        expected_discounted += 0.9**t * reward
        if bool(task.termination(state, actions[0, t], next_state)):
            break
        state = next_state
    else:
        pytest.fail("the drone should have crashed")
    assert total == pytest.approx(expected, rel=1e-12)
    assert discounted == pytest.approx(expected_discounted, rel=1e-12)


@pytest.mark.filterwarnings("ignore:`torch.jit.script` is deprecated:DeprecationWarning")  # torch.func's
def test_row_derivatives_match_torch_func_and_a_linear_cost_has_zero_curvature() -> None:
    """The QP planner's row-wise Jacobians and Hessians (autograd, one pass per output) against
    ``torch.func`` applied to each row alone, inside ``no_grad`` as the planner calls them."""
    from torch.func import hessian, jacrev

    from hybrid.planners.qp import row_hessians, row_jacobians

    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(4, 16), torch.nn.SiLU(), torch.nn.Linear(16, 3)).double()
    rows = torch.randn(6, 4, dtype=torch.float64)
    with torch.no_grad():
        jacobians, values = row_jacobians(net, rows, outputs=3)
        cost = lambda x: (net(x) ** 2).sum(dim=1, keepdim=True)  # noqa: E731
        hessians, gradients = row_hessians(cost, rows)
        linear_hessians, linear_gradients = row_hessians(lambda x: x @ torch.ones(4, 1, dtype=x.dtype), rows)
    torch.testing.assert_close(values, net(rows).detach())
    for t in range(len(rows)):
        torch.testing.assert_close(jacobians[t], jacrev(net)(rows[t]))
        single = lambda x: (net(x) ** 2).sum()  # noqa: E731
        torch.testing.assert_close(hessians[t], hessian(single)(rows[t]))
        torch.testing.assert_close(gradients[t], jacrev(single)(rows[t]))
    assert torch.equal(linear_hessians, torch.zeros(6, 4, 4, dtype=torch.float64))
    torch.testing.assert_close(linear_gradients, torch.ones(6, 4, dtype=torch.float64))
