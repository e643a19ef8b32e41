"""Batched System 2: plans for B states in one call, the agent on N envs at once, the lockstep
runner; each checked against the one-row path it must reproduce."""

from __future__ import annotations

import copy
import math

import gymnasium as gym
import numpy as np
import pytest
import torch

from hybrid.agent import AgentConfig, HybridAgent
from hybrid.core import GateDecision, Proposal
from hybrid.envs.drone import DroneAltitudeEnv
from hybrid.episodes import evaluate
from hybrid.errors import ConfigError, EnvFailureError, InputError, ObservationError
from hybrid.gates import AlwaysPlan, NeverPlan
from hybrid.linear_dynamics import LinearDynamics
from hybrid.models.dynamics import EnsembleConfig, EnsembleDynamics
from hybrid.models.policy import Policy, PolicyConfig
from hybrid.planners import CEMPlanner, QPPlanner, QPPlannerConfig, SamplingConfig
from hybrid.planners.common import row_seed
from hybrid.tasks import drone_task, task_for

pytestmark = pytest.mark.timeout(300)

ENV = "hybrid/DroneAltitude-v0"
STATES = torch.tensor(
    [[1.0, 0.0, 2.0], [3.0, 1.0, 1.0], [0.5, -0.5, 4.0], [2.0, 0.0, 2.0]], dtype=torch.float64
)
CEM = SamplingConfig(horizon=8, population=64, elites=8, iterations=3, seed=11)


def exact(drone) -> LinearDynamics:
    return LinearDynamics(drone.unwrapped.observation_model())


def hovering(states: torch.Tensor) -> torch.Tensor:
    """A policy for the drone's policy sequences: thrust rising as the drone sinks below 3 m."""
    return (10.0 + 4.0 * (3.0 - states[:, :1])).clamp(0.0, 20.0)


@pytest.mark.parametrize("policy", [None, hovering], ids=["no policy", "policy sequences"])
@pytest.mark.parametrize("update", ["cem", "mppi", "random_shooting"])
def test_batched_cem_plans_are_the_single_row_plans_with_their_rows_seeds(drone, update, policy) -> None:
    """With the default iCEM settings (coloured noise, decay, kept and shifted elites) and, with
    a policy, its closed-loop sequences."""
    config = SamplingConfig(**{**CEM.__dict__, "update": update})
    batched = CEMPlanner(exact(drone), drone_task(drone), drone.action_space, config, policy=policy)
    singles = [
        CEMPlanner(
            exact(drone),
            drone_task(drone),
            drone.action_space,
            SamplingConfig(**{**config.__dict__, "seed": row_seed(11, r)}),
            policy=policy,
        )
        for r in range(len(STATES))
    ]
    for _ in range(2):  # the second call starts from each row's own shifted warm start
        plans = batched.plan_batch(STATES)
        for r, single in enumerate(singles):
            alone = single.plan(STATES[r])
            # float64 exact model: the only difference is the rounding of a 4-row matmul
            torch.testing.assert_close(plans[r].actions, alone.actions, rtol=1e-9, atol=1e-9)
            assert plans[r].expected_return == pytest.approx(alone.expected_return, rel=1e-9)


def test_batched_cem_on_a_learned_float32_ensemble_matches_single_rows() -> None:
    env = gym.make("Pendulum-v1")
    torch.manual_seed(0)
    model = EnsembleDynamics(3, 1, EnsembleConfig(hidden_size=32))
    obs = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 2.0], [-1.0, 0.1, -3.0]])
    plans = CEMPlanner(model, task_for(env), env.action_space, CEM).plan_batch(obs)
    for r in range(3):
        single = CEMPlanner(
            model,
            task_for(env),
            env.action_space,
            SamplingConfig(**{**CEM.__dict__, "seed": row_seed(11, r)}),
        )
        alone = single.plan(obs[r])
        # float32: a larger matmul rounds differently (~1e-7 relative); the elite choice is
        # discrete, so this holds where no two candidates' returns lie within that rounding
        torch.testing.assert_close(plans[r].actions, alone.actions, rtol=1e-5, atol=1e-5)


def test_batched_qp_plans_are_the_single_row_plans(drone) -> None:
    config = QPPlannerConfig(horizon=8)
    batched = QPPlanner(exact(drone), drone_task(drone), drone.action_space, config)
    for _ in range(2):
        plans = batched.plan_batch(STATES)
        for r in range(len(STATES)):
            single = QPPlanner(exact(drone), drone_task(drone), drone.action_space, config)
            if _ == 1:
                single.plan(STATES[r])  # the same warm start as the batch's slot r
            torch.testing.assert_close(plans[r].actions, single.plan(STATES[r]).actions)


def test_batch_rows_and_proposals_are_checked(drone) -> None:
    planner = CEMPlanner(exact(drone), drone_task(drone), drone.action_space, CEM)
    with pytest.raises(InputError, match="distinct slots"):
        planner.plan_batch(STATES[:2], rows=[0, 0])
    with pytest.raises(InputError, match="2 proposals for 4"):
        planner.plan_batch(STATES, [None, None])
    bad = STATES.clone()
    bad[2, 1] = float("nan")
    with pytest.raises(InputError, match=r"obs\[2, 1\] = nan"):
        planner.plan_batch(bad)


class AltitudeGate:
    """Thinks where the altitude (state 0) is above 1.5."""

    def decide(self, proposal: Proposal) -> GateDecision:
        altitude = float(proposal.states[0, 0])
        return GateDecision(altitude > 1.5, altitude)


def agent(drone, gate, seed: int = 11, planner: str = "cem") -> HybridAgent:
    torch.manual_seed(0)
    policy = Policy(3, torch.tensor([0.0]), torch.tensor([20.0]), PolicyConfig(hidden_size=16))
    model = exact(drone)
    chosen = (
        CEMPlanner(
            model, drone_task(drone), drone.action_space, SamplingConfig(**{**CEM.__dict__, "seed": seed})
        )
        if planner == "cem"
        else QPPlanner(model, drone_task(drone), drone.action_space, QPPlannerConfig(horizon=8))
    )
    return HybridAgent(policy, model, chosen, gate, drone.action_space, AgentConfig(imagination_horizon=4))


def test_a_batch_mixing_thinking_and_acting_rows_gives_each_row_its_single_row_choice(drone) -> None:
    batch = agent(drone, AltitudeGate())
    obs = STATES.numpy()
    for _ in range(2):
        choices = batch.choose_batch(obs)
        assert [c.source for c in choices] == ["policy", "planner", "policy", "planner"]
        for r, choice in enumerate(choices):
            alone = agent(drone, AltitudeGate(), seed=row_seed(11, r))
            if _ == 1:
                alone.choose(obs[r])
            single = alone.choose(obs[r])
            assert single.source == choice.source
            np.testing.assert_allclose(choice.action, single.action, rtol=1e-5)


def test_reset_mask_clears_only_those_rows_warm_start_and_surprise(drone) -> None:
    batch = agent(drone, AlwaysPlan())
    obs = STATES.numpy()
    batch.choose_batch(obs)
    batch.choose_batch(obs)
    assert all(batch.planner.memory.shifted(r) is not None for r in range(4))
    batch.reset(np.array([False, True, False, True]))
    assert [batch.planner.memory.shifted(r) is None for r in range(4)] == [False, True, False, True]
    choices = batch.choose_batch(obs)
    assert [c.proposal.surprise is None for c in choices] == [False, True, False, True]
    with pytest.raises(InputError, match="boolean"):
        batch.reset(np.array([0, 1]))


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_act_in_a_gymnasium_vector_env_loop_with_autoreset(mode) -> None:
    envs = gym.make_vec(
        ENV,
        num_envs=3,
        vectorization_mode=mode,
        vector_kwargs={"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP},
        max_episode_steps=7,
    )
    drone = gym.make(ENV)
    hybrid = agent(drone, AltitudeGate())
    obs, _ = envs.reset(seed=0)
    hybrid.reset()
    ended = 0
    for _ in range(20):
        actions = hybrid.act(obs)
        assert actions.shape == (3, 1) and all(envs.single_action_space.contains(a) for a in actions)
        obs, _, terminated, truncated, _ = envs.step(actions)
        done = terminated | truncated
        ended += int(done.sum())
        hybrid.reset(done)  # SAME_STEP: obs of a done row is already its next episode's first
        assert all(hybrid.planner.memory.shifted(r) is None for r in np.flatnonzero(done))
    envs.close()
    assert ended >= 6  # every env ended at least two 7-step episodes


class NaNAboveModel(LinearDynamics):
    """The exact drone, predicting NaN from states above altitude 3 (a model failure there)."""

    def predict(self, obs, action):
        prediction = super().predict(obs, action)
        broken = (obs[..., 2] > 3.0)[..., None]
        mean = torch.where(broken, torch.full_like(prediction.mean, float("nan")), prediction.mean)
        return type(prediction)(mean, prediction.std, prediction.reward, prediction.terminated)


def test_a_row_whose_plan_fails_falls_back_alone(drone) -> None:
    hybrid = agent(drone, AlwaysPlan())
    broken = NaNAboveModel(drone.unwrapped.observation_model())
    hybrid.planner = CEMPlanner(broken, drone_task(drone), drone.action_space, CEM)
    choices = hybrid.choose_batch(STATES.numpy())
    assert [c.source for c in choices] == ["planner", "planner", "fallback", "planner"]
    assert "non-finite" in choices[2].reason and all(c.plan.ok for i, c in enumerate(choices) if i != 2)
    assert all(drone.action_space.contains(c.action) for c in choices)


def test_a_nan_row_is_refused_by_index_and_leaves_every_row_as_it_was(drone) -> None:
    hybrid = agent(drone, AlwaysPlan())
    obs = STATES.numpy()
    hybrid.choose_batch(obs)
    twin = copy.deepcopy(hybrid)
    bad = obs.copy()
    bad[3, 0] = np.inf
    with pytest.raises(ObservationError, match=r"observation\[3, 0\] = inf"):
        hybrid.choose_batch(bad)
    after, untouched = hybrid.choose_batch(obs), twin.choose_batch(obs)
    for a, b in zip(after, untouched, strict=True):
        np.testing.assert_array_equal(a.action, b.action)
        assert float(a.proposal.surprise) == float(b.proposal.surprise)


def test_the_lockstep_runner_matches_one_episode_after_another(drone) -> None:
    hybrid = agent(drone, AltitudeGate(), planner="qp")  # deterministic: no random stream
    played = {"episodes": 4, "seed": 3, "trace": True, "signals": ("disagreement",), "max_steps": 100}
    lockstep = evaluate(hybrid, ENV, **played)
    sequential = evaluate(hybrid, ENV, **played, lockstep=1)
    # the policy's float32 forward on 4 rows rounds differently from 1 row's (~1e-7 relative)
    np.testing.assert_allclose(lockstep.returns, sequential.returns, rtol=1e-4)
    assert lockstep.steps == sequential.steps
    assert 0 < lockstep.planner_share < 1  # both the policy and the planner act in the 100 steps
    assert abs(lockstep.planner_share - sequential.planner_share) < 0.02
    for column in ("episode", "step", "terminated"):
        np.testing.assert_array_equal(lockstep.trace[column], sequential.trace[column])


class SeedFaultDrone(DroneAltitudeEnv):
    """The drone, raising on the 5th step of the episode reset with seed 4."""

    def reset(self, *, seed=None, options=None):
        self.faulty, self.count = seed == 4, 0
        return super().reset(seed=seed, options=options)

    def step(self, action):
        self.count += 1
        if self.faulty and self.count == 5:
            raise RuntimeError("simulator crashed")
        return super().step(action)


def test_a_faulting_env_ends_only_its_own_episode_in_lockstep(drone) -> None:
    gym.register("hybrid-test/SeedFaultDrone-v0", SeedFaultDrone, max_episode_steps=200)
    hybrid = agent(drone, NeverPlan())
    faulty = evaluate(hybrid, "hybrid-test/SeedFaultDrone-v0", episodes=4, seed=2)
    clean = evaluate(hybrid, ENV, episodes=4, seed=2)
    assert faulty.faults == 1 and len(faulty.returns) == 3
    np.testing.assert_allclose(faulty.returns, np.delete(clean.returns, 2), rtol=1e-5)  # seed 4 is episode 2
    with pytest.raises(EnvFailureError):
        evaluate(hybrid, "hybrid-test/SeedFaultDrone-v0", episodes=1, seed=4, max_env_failures=1)


def test_a_batch_scored_in_chunks_gives_every_row_its_one_row_scores(drone, monkeypatch) -> None:
    scorer = CEMPlanner(exact(drone), drone_task(drone), drone.action_space, CEM).scorer
    actions = torch.rand(4, 10, 6, 1, dtype=torch.float64) * 20
    whole = scorer.score_batch(STATES, actions)
    monkeypatch.setattr("hybrid.planners.rollout.CHUNK_ROWS", 10)  # one observation per chunk
    chunked = scorer.score_batch(STATES, actions)
    for r in range(4):
        alone = scorer.score(STATES[r], actions[r]).returns
        torch.testing.assert_close(chunked.returns[r], alone)
        torch.testing.assert_close(whole.returns[r], alone)


def test_a_qp_row_whose_terminal_value_is_not_finite_falls_back_alone() -> None:
    from tests.fake_models import KnownValue
    from tests.test_value_planning import ACTIONS, integrator, zero_reward

    # NaN value right of x = 5: the row starting at 10 cannot reach a finite terminal value
    value = KnownValue(
        1, lambda obs: torch.where(obs[..., 0] > 5.0, math.nan, -((obs[..., 0] - 1) ** 2)), 0.9
    )
    planner = QPPlanner(integrator(), zero_reward(), ACTIONS, QPPlannerConfig(horizon=3), value)
    obs = torch.tensor([[0.0], [10.0], [2.0]], dtype=torch.float64)
    plans = planner.plan_batch(obs)
    assert [p.ok for p in plans] == [True, False, True]
    for r in (0, 2):
        single = QPPlanner(integrator(), zero_reward(), ACTIONS, QPPlannerConfig(horizon=3), value).plan(
            obs[r]
        )
        torch.testing.assert_close(plans[r].actions, single.actions)
    assert all(ACTIONS.contains(p.actions[0].numpy().astype(np.float32)) for p in plans)


def test_evaluate_plays_an_actor_one_episode_after_another(drone) -> None:
    class Hover:
        def act(self, obs):
            return np.array([9.81], np.float32)

        def reset(self):
            pass

    report = evaluate(Hover(), ENV, episodes=2, seed=0)
    assert report.planner_share == 0.0 and len(report.returns) == 2
    with pytest.raises(ConfigError, match="lockstep"):
        evaluate(Hover(), ENV, episodes=2, seed=0, lockstep=2)


def test_a_planner_without_plan_batch_serves_one_observation_and_refuses_a_batch(drone) -> None:
    from tests.builders import RaisingPlanner

    hybrid = agent(drone, AlwaysPlan())
    hybrid.planner = RaisingPlanner()  # plan() and reset() only
    assert hybrid.choose(STATES[0].numpy()).source == "fallback"  # one observation: as before
    with pytest.raises(ConfigError, match="no plan_batch"):
        hybrid.choose_batch(STATES.numpy())
    with pytest.raises(ConfigError, match="no plan_batch"):
        hybrid.choose_batch(STATES[:1].numpy(), rows=[2])
