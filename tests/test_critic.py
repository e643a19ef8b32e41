"""The critic of the current policy: its TD targets, its target network, its fixed point on a
linear-quadratic problem, the policy's critic term, and the planners' terminal value."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hybrid.errors import ConfigError, InputError
from hybrid.linear_dynamics import LinearDynamics
from hybrid.models.critic import (
    ActorCriticFitConfig,
    CriticConfig,
    PolicyValue,
    QEnsemble,
    actor_critic_updates,
    critic_update,
)
from hybrid.models.policy import Policy, PolicyConfig
from hybrid.mpc import LinearModel
from hybrid.planners import TrajectoryScorer
from hybrid.tasks import Task

pytestmark = pytest.mark.timeout(120)

UNIT = (-torch.ones(1), torch.ones(1))
"""The action box ``[-1, 1]``."""


def constant_target(critic: QEnsemble, constants: list[float]) -> None:
    """Make target member ``e`` the constant ``constants[e]`` (its head reads nothing)."""
    with torch.no_grad():
        critic.target.head.weight.zero_()
        critic.target.head.bias.copy_(torch.tensor(constants).reshape(-1, 1, 1))


def test_td_targets_bootstrap_a_truncation_and_not_a_termination() -> None:
    """A 3-state chain s0 -> s1 -> s2: the step into s2 once terminates and once is cut by a
    time limit (not terminated); Q' is 4, 7 and 5 on members 0-2, so the minimum of all is 4."""
    config = CriticConfig(ensemble_size=3, target_subset=3, discount=0.9, device="cpu")
    critic = QEnsemble(3, *UNIT, config)
    constant_target(critic, [4.0, 7.0, 5.0])
    states = torch.eye(3)
    reward = torch.tensor([1.0, 2.0, 2.0])
    terminated = torch.tensor([False, True, False])
    targets = critic.td_targets(reward, terminated, states[[1, 2, 2]], torch.zeros(3, 1))
    np.testing.assert_allclose(targets.numpy(), [1.0 + 0.9 * 4.0, 2.0, 2.0 + 0.9 * 4.0], rtol=1e-6)


def test_a_subset_of_two_is_the_minimum_of_two_members_drawn_per_call() -> None:
    critic = QEnsemble(1, *UNIT, CriticConfig(ensemble_size=3, target_subset=2, discount=0.5, device="cpu"))
    constant_target(critic, [1.0, 2.0, 3.0])
    generator, mirror = torch.Generator().manual_seed(0), torch.Generator()
    seen = set()
    for _ in range(40):
        mirror.set_state(generator.get_state())
        drawn = torch.randperm(3, generator=mirror)[:2]
        zero = torch.zeros(1, 1)
        target = float(critic.td_targets(torch.zeros(1), torch.tensor([False]), zero, zero, generator))
        assert target == pytest.approx(0.5 * (float(drawn.min()) + 1.0))
        seen.add(target)
    assert seen == {0.5, 1.0}  # the minimum of two of {1, 2, 3}: never 3


def test_the_target_network_lags_the_online_one_by_polyak() -> None:
    """After ``k`` updates towards fixed online weights ``W``, the target is
    ``W + (1 - tau)^k (W_0 - W)``."""
    critic = QEnsemble(2, *UNIT, CriticConfig(ensemble_size=2, polyak=0.1, device="cpu"))
    start = {name: value.clone() for name, value in critic.target.state_dict().items()}
    with torch.no_grad():
        for parameter in critic.online.parameters():
            parameter.add_(1.0)
    online = critic.online.state_dict()
    for _ in range(7):
        critic.update_target()
    for name, value in critic.target.state_dict().items():
        expected = online[name] + 0.9**7 * (start[name] - online[name])
        torch.testing.assert_close(value, expected, rtol=1e-5, atol=1e-6)
    assert not any(p.requires_grad for p in critic.target.parameters())


def test_refitting_the_statistics_changes_neither_network() -> None:
    critic = QEnsemble(3, *UNIT, CriticConfig(ensemble_size=2, device="cpu"))
    obs, action = torch.randn(50, 3) * 4 + 2, torch.rand(50, 1) * 2 - 1
    before = critic.q_values(obs, action).detach(), critic.target_values(obs, action)
    critic.refit_statistics(obs)
    torch.testing.assert_close(critic.q_values(obs, action).detach(), before[0], rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(critic.target_values(obs, action), before[1], rtol=1e-4, atol=1e-4)
    assert float(critic.input_normalizer.mean[0]) == pytest.approx(float(obs[:, 0].mean()))


def discounted_riccati(a: float, b: float, q: float, r: float, gamma: float) -> tuple[float, float]:
    """``(P, K)`` of ``x' = a x + b u``, reward ``-(q x^2 + r u^2)``, discount ``gamma``: the
    optimal value is ``-P x^2`` under ``u = -K x`` (the fixed point, iterated)."""
    P = q
    for _ in range(10_000):
        P = q + gamma * a * a * P - (gamma * a * b * P) ** 2 / (r + gamma * b * b * P)
    return P, gamma * a * b * P / (r + gamma * b * b * P)


@pytest.mark.timeout(240)
def test_on_a_linear_quadratic_problem_the_critic_of_the_optimal_policy_is_the_riccati_value() -> None:
    """Fitted to transitions around the optimal linear policy and bootstrapped by it, ``Q(x, -K x)``
    is within 0.05 (about 3% of the largest value on the grid) of ``-P x^2`` for |x| <= 0.8."""
    a, b, q, r, gamma = 1.0, 0.5, 1.0, 1.0, 0.9
    P, K = discounted_riccati(a, b, q, r, gamma)
    torch.manual_seed(0)
    critic = QEnsemble(
        1,
        -2 * torch.ones(1),
        2 * torch.ones(1),
        CriticConfig(
            ensemble_size=2, hidden_size=64, target_subset=1, discount=gamma, polyak=0.02, device="cpu"
        ),
    )
    x = torch.rand(20_000, 1) * 2 - 1
    u = -K * x + (torch.rand(20_000, 1) - 0.5) * 0.8  # the optimal policy, explored around
    x_next = a * x + b * u
    reward = -(q * x[:, 0] ** 2 + r * u[:, 0] ** 2)
    critic.refit_statistics(x)
    optimizer = torch.optim.Adam(critic.online.parameters(), lr=1e-3)
    generator = torch.Generator().manual_seed(0)
    terminated = torch.zeros(256, dtype=torch.bool)
    for _ in range(4000):
        rows = torch.randint(len(x), (256,), generator=generator)
        batch = (x[rows], u[rows], reward[rows], x_next[rows], terminated)
        critic_update(critic, optimizer, batch, -K * x_next[rows], generator)
        critic.update_target()
    grid = torch.linspace(-0.8, 0.8, 17)[:, None]
    learned = critic.q_values(grid, -K * grid).mean(dim=0).detach()
    riccati = -P * grid[:, 0] ** 2
    assert float((learned - riccati).abs().max()) < 0.05, (P, learned.tolist(), riccati.tolist())


def bandit(actions: list[float], rewards: list[float], copies: int = 200) -> dict[str, np.ndarray]:
    """One state (0), one step per episode: each action of ``actions`` with its reward."""
    n = len(actions) * copies
    return {
        "obs": np.zeros((n, 1), np.float32),
        "action": np.repeat(np.array(actions, np.float32), copies)[:, None],
        "next_obs": np.zeros((n, 1), np.float32),
        "reward": np.repeat(np.array(rewards, np.float32), copies),
        "terminated": np.ones(n, bool),
    }


def small_policy() -> Policy:
    torch.manual_seed(0)
    return Policy(1, *UNIT, PolicyConfig(heads=3, hidden_size=32, device="cpu"))


def small_critic() -> QEnsemble:
    return QEnsemble(1, *UNIT, CriticConfig(ensemble_size=3, hidden_size=32, device="cpu"))


def acting(policy: Policy) -> float:
    with torch.no_grad():
        return float(policy(torch.zeros(1, 1))[0])


@pytest.mark.parametrize("imitation_weight", [0.0, 0.1])
def test_the_critic_term_moves_the_policy_to_the_better_of_two_actions(imitation_weight) -> None:
    """A bandit: -0.5 pays 0, +0.5 pays 1. From about 0 the policy climbs past +0.3, with no
    labels or with a light weight on labels of the worse action."""
    policy, critic = small_policy(), small_critic()
    start = acting(policy)
    labels = (np.zeros((10, 1), np.float32), np.full((10, 1), -0.5, np.float32))
    fit = ActorCriticFitConfig(batch_size=64, imitation_weight=imitation_weight, critic_learning_rate=1e-3)
    metrics = actor_critic_updates(critic, policy, bandit([-0.5, 0.5], [0.0, 1.0]), labels, 600, fit)
    assert abs(start) < 0.3
    assert acting(policy) > 0.3
    assert metrics["critic/updates"] == 600.0


def test_a_heavy_imitation_weight_keeps_the_policy_on_its_labels() -> None:
    """The balance: with the labels weighted 100 to 1 against the scaled critic, the policy
    stays near the labelled action, the worse one."""
    policy, critic = small_policy(), small_critic()
    labels = (np.zeros((10, 1), np.float32), np.full((10, 1), -0.5, np.float32))
    fit = ActorCriticFitConfig(batch_size=64, imitation_weight=100.0)
    actor_critic_updates(critic, policy, bandit([-0.5, 0.5], [0.0, 1.0]), labels, 600, fit)
    assert acting(policy) == pytest.approx(-0.5, abs=0.1)


def test_updates_are_reproducible_from_their_seed() -> None:
    runs = []
    for _ in range(2):
        policy, critic = small_policy(), small_critic()
        torch.manual_seed(1)
        critic = small_critic()
        actor_critic_updates(
            critic, policy, bandit([-0.5, 0.5], [0.0, 1.0]), (np.zeros((0, 1)), np.zeros((0, 1))), 20
        )
        runs.append((policy.state_dict(), critic.state_dict()))
    for first, second in zip(runs[0], runs[1], strict=True):
        for name in first:
            assert torch.equal(first[name], second[name]), name


def test_bad_replays_and_settings_are_refused() -> None:
    policy, critic = small_policy(), small_critic()
    replay = bandit([0.0], [1.0], copies=3)
    none = (np.zeros((0, 1)), np.zeros((0, 1)))
    with pytest.raises(InputError, match="non-finite"):
        actor_critic_updates(critic, policy, {**replay, "reward": np.array([1.0, np.nan, 1.0])}, none, 1)
    with pytest.raises(InputError, match="no 'terminated'"):
        actor_critic_updates(critic, policy, {k: v for k, v in replay.items() if k != "terminated"}, none, 1)
    with pytest.raises(InputError, match=r"replay\['obs'\] must have shape \(N, 1\)"):
        actor_critic_updates(critic, policy, {**replay, "obs": np.zeros((3, 2))}, none, 1)
    with pytest.raises(InputError, match="labels"):
        actor_critic_updates(critic, policy, replay, (np.zeros((2, 1)), np.zeros((3, 1))), 1)
    with pytest.raises(ConfigError, match="target_subset"):
        CriticConfig(ensemble_size=2, target_subset=3)
    with pytest.raises(ConfigError, match="polyak"):
        CriticConfig(polyak=0.0)
    with pytest.raises(ConfigError, match="updates_per_step"):
        ActorCriticFitConfig(updates_per_step=0.0)
    with pytest.raises(ConfigError, match="imitation_weight"):
        ActorCriticFitConfig(imitation_weight=float("nan"))
    with pytest.raises(ConfigError, match="policy"):
        PolicyValue(QEnsemble(2, *UNIT, CriticConfig(device="cpu")), policy)


def test_the_planners_terminal_value_is_the_critic_at_the_last_state_and_the_policys_action() -> None:
    """``x' = x + u`` from 0 with zero reward, terminating once ``x > 1.5``: a candidate alive
    after H steps scores ``gamma^H mean_e Q_e(x_H, pi(x_H))``, one that terminated scores 0."""
    policy, critic = (
        small_policy(),
        QEnsemble(1, *UNIT, CriticConfig(ensemble_size=3, discount=0.9, device="cpu")),
    )
    value = PolicyValue(critic, policy)

    def zero(obs, action, next_obs):
        return torch.zeros(obs.shape[:-1], dtype=obs.dtype)

    def beyond(obs, action, next_obs):
        return next_obs[..., 0] > 1.5

    model = LinearDynamics(LinearModel(np.eye(1), np.eye(1), np.eye(1)), device="cpu")
    scorer = TrajectoryScorer(model, Task("line", zero, beyond), value=value)
    candidates = torch.tensor([[[0.2]] * 4, [[-0.3]] * 4, [[1.0]] * 4], dtype=torch.float64)
    scores = scorer.score(torch.zeros(1, dtype=torch.float64), candidates)
    assert scores is not None
    for row, step in enumerate([0.2, -0.3]):
        final = torch.tensor([[4 * step]])
        action, _ = policy(final)
        expected = 0.9**4 * float(critic.q_values(final, action).mean().detach())
        assert float(scores.returns[row].detach()) == pytest.approx(expected, rel=1e-5)
    assert float(scores.returns[2].detach()) == 0.0  # terminated at step 2: no value added


def test_the_policy_value_is_differentiable_and_shaped_as_a_value() -> None:
    policy, critic = small_policy(), small_critic()
    value = PolicyValue(critic, policy)
    obs = torch.randn(4, 2, 1, dtype=torch.float64, requires_grad=True)
    members = value.values(obs)
    assert members.shape == (3, 4, 2)
    (gradient,) = torch.autograd.grad(members.sum(), obs)
    assert gradient.shape == obs.shape and bool(torch.isfinite(gradient).all())
    with pytest.raises(InputError):
        value.values(torch.zeros(3, 2))


def test_the_qp_planner_quadratises_the_policy_value_and_moves_towards_where_it_is_higher() -> None:
    """``x' = x + u`` with zero reward and a critic whose ``Q(s, a)`` grows with ``s`` (fitted to
    a reward of ``s`` in one step): the QP plan, which sees only ``gamma^H Q(x_H, pi(x_H))``,
    pushes ``x`` up, and its expected return is the scorer's for its own actions."""
    from hybrid.planners import QPPlanner, QPPlannerConfig
    from tests.test_value_planning import ACTIONS, integrator, zero_reward

    policy, critic = small_policy(), small_critic()
    obs = np.linspace(-3, 3, 400, dtype=np.float32)[:, None]
    replay = {
        "obs": obs,
        "action": np.zeros((400, 1), np.float32),
        "next_obs": obs,
        "reward": obs[:, 0].copy(),
        "terminated": np.ones(400, bool),
    }
    fit = ActorCriticFitConfig(batch_size=64, critic_weight=0.0, critic_learning_rate=3e-3)
    actor_critic_updates(critic, policy, replay, (np.zeros((0, 1)), np.zeros((0, 1))), 800, fit)
    value = PolicyValue(critic, policy)
    planner = QPPlanner(integrator(), zero_reward(), ACTIONS, QPPlannerConfig(horizon=3), value)
    plan = planner.plan(torch.zeros(1))
    assert plan.ok and float(plan.actions.sum()) > 1.0
    scored = planner.scorer.score(torch.zeros(1, dtype=torch.float64), plan.actions[None].double())
    assert scored is not None
    assert plan.expected_return == pytest.approx(float(scored.returns[0].detach()), rel=1e-4)
