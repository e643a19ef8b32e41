"""The oracle: where does thinking actually help, and do the gate signals know?

At sampled states of real policy-driven episodes the env is cloned twice; one copy takes the
policy's action, the other the planner's, then both continue with the policy for ``horizon - 1``
steps in the *true* env. The difference of the two returns is the true benefit of thinking at
that state. For each gate signal we report the AUROC of its score against "thinking helped"
(a benefit above ``helped_margin`` of the policy's typical return over the horizon, the mean
``|return|`` over the sampled states: rounding-level gains where both actions do the same are
not "helped"; 0.5 is chance) and, at each planner share, the regret of planning on the
highest-scored states instead of on the states where thinking helps most (the oracle).

Cloning (:func:`clone`) is ``copy.deepcopy`` of the env (its wrappers, counters and random
generators), and for a MuJoCo env also its physics: a deep copy of an ``MjModel`` loses what a
wrapper changed (a heavier pole's mass and inertia) and of an ``MjData`` the state, so the
model's arrays and options are copied over and the full integration state goes through
``mj_getState`` / ``mj_setState``. :func:`check_cloneable` first checks, on a throwaway
instance cloned at several steps (before and after a changed world's change), that a clone steps
bit for bit like its original over 200 random actions, resets included; an env that does not
is refused with a ``ConfigError`` rather than report wrong benefits.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from hybrid.agent import HybridAgent
from hybrid.errors import ConfigError
from hybrid.eval.stats import auroc, rank_correlation
from hybrid.gates import AlwaysPlan, NeverPlan, scorable_signals, signal_scorer
from hybrid.models.policy import Policy

ORACLE_SEED_BASE = 700_000
"""Oracle episodes reset with seeds from here."""


@dataclass(frozen=True)
class OracleConfig:
    """What the oracle samples."""

    episodes: int = 3
    """Policy-driven episodes states are sampled from."""
    states_per_episode: int = 20
    """States sampled per episode, evenly spaced."""
    horizon: int = 20
    """Steps of true-env return compared after the first action (policy after it)."""
    rates: tuple[float, ...] = (0.05, 0.1, 0.2, 0.3, 0.5)
    """Planner shares at which the regret is reported."""
    helped_margin: float = 0.01
    """Thinking helped at a state when the benefit exceeds this share of the policy's mean
    ``|return|`` over the sampled states (0: any gain, however small; on a default Pendulum run
    84% of the states gained between 0 and 0.002, near the upright where a 20-step return is
    nearly 0)."""

    def __post_init__(self) -> None:
        for name in ("episodes", "states_per_episode", "horizon"):
            if getattr(self, name) < 1:
                raise ConfigError(f"OracleConfig.{name} must be >= 1, got {getattr(self, name)}")
        if not (math.isfinite(self.helped_margin) and self.helped_margin >= 0.0):
            raise ConfigError(f"OracleConfig.helped_margin must be finite and >= 0, got {self.helped_margin}")


@dataclass(frozen=True)
class OracleReport:
    """Benefits and scores at the sampled states, and what they say about each signal."""

    benefit: np.ndarray
    """``(n,)`` true return with the planner's first action minus with the policy's."""
    helped: np.ndarray
    """``(n,)`` bool: the benefit exceeds ``helped_margin`` of the policy's mean ``|return|``."""
    policy_return: np.ndarray
    """``(n,)`` the true return with the policy's own action (the benefit's baseline)."""
    scores: dict[str, np.ndarray]
    """Signal name -> ``(n,)`` gate scores at the same states."""
    auroc: dict[str, float]
    """Signal name -> AUROC of its score against :attr:`helped` (NaN if one class is empty)."""
    rank_correlation: dict[str, float]
    """Signal name -> Spearman's correlation of its score with ``benefit`` (every state)."""
    regret: dict[str, dict[float, float]]
    """Signal name -> planner share -> mean benefit per state that the oracle's choice gains
    over the signal's (0 is perfect)."""


def clone(env: gym.Env) -> gym.Env:
    """A copy of ``env`` that steps like it (module docstring), else :class:`ConfigError`."""
    try:
        copied = copy.deepcopy(env)
    except Exception as error:
        raise ConfigError(f"the oracle cannot clone {env.spec.id if env.spec else env}: {error}") from error
    source, target = env.unwrapped, copied.unwrapped
    if _is_mujoco(source):
        _copy_physics(source, target)
    return copied


def _is_mujoco(env: gym.Env) -> bool:
    """Whether ``env`` simulates with MuJoCo (an ``MjModel`` and ``MjData``)."""
    model = getattr(env, "model", None)
    return type(model).__name__ == "MjModel" and type(model).__module__.startswith("mujoco")


def _copy_physics(source: Any, target: Any) -> None:
    """Make ``target``'s MuJoCo model and state those of ``source`` (same model structure)."""
    import mujoco

    for part in ("model", "model.opt"):
        origin, destination = source, target
        for name in part.split("."):
            origin, destination = getattr(origin, name), getattr(destination, name)
        for name in dir(origin):
            value = getattr(origin, name, None)
            if name.startswith("_"):
                continue
            if isinstance(value, np.ndarray) and getattr(destination, name).shape == value.shape:
                getattr(destination, name)[...] = value
            elif isinstance(value, float | int) and not isinstance(value, bool) and part == "model.opt":
                setattr(destination, name, value)
    kind = mujoco.mjtState.mjSTATE_INTEGRATION
    state = np.empty(mujoco.mj_stateSize(source.model, kind))
    mujoco.mj_getState(source.model, source.data, state, kind)
    mujoco.mj_setState(target.model, target.data, state, kind)
    mujoco.mj_forward(target.model, target.data)


CLONE_CHECK_STEPS = 200
"""Random actions a clone must follow bit for bit before the oracle trusts clones of an env."""


def check_cloneable(env_id: str, seed: int = 0, env_kwargs: dict[str, Any] | None = None) -> None:
    """Raise :class:`ConfigError` unless clones of ``env_id``, taken after 0, 5 and 25 random
    steps, step exactly like their original over :data:`CLONE_CHECK_STEPS` random actions
    (observations, rewards, flags, and the next episode's reset)."""
    for warm_up in (0, 5, 25):
        env = gym.make(env_id, **(env_kwargs or {}))
        env.reset(seed=seed)
        env.action_space.seed(seed)
        for _ in range(warm_up):
            if any(env.step(env.action_space.sample())[2:4]):
                env.reset(seed=seed + 1)
        copied = clone(env)
        for step in range(CLONE_CHECK_STEPS):
            action = env.action_space.sample()
            original, copy_ = env.step(action), copied.step(action)
            same = np.array_equal(original[0], copy_[0]) and original[1:4] == copy_[1:4]
            if original[2] or original[3]:
                same = same and np.array_equal(
                    env.reset(seed=seed + step)[0], copied.reset(seed=seed + step)[0]
                )
            if not same:
                raise ConfigError(
                    f"the oracle needs exact env clones, but a clone of {env_id} taken after {warm_up} "
                    f"steps stepped differently from the original at step {step}: the oracle cannot "
                    "be computed for it"
                )
        env.close()


def continued_return(env: gym.Env, first_action: np.ndarray, policy: HybridAgent, horizon: int) -> float:
    """Return of ``first_action`` then ``horizon - 1`` policy steps on ``env`` (mutated)."""
    total, action = 0.0, first_action
    for step in range(horizon):
        obs, reward, terminated, truncated, _ = env.step(action)
        total += float(reward)
        if terminated or truncated:
            break
        if step < horizon - 1:
            action = policy.act(obs)
    return total


def regret(scores: np.ndarray, benefit: np.ndarray, rate: float) -> float:
    """Mean benefit per state the oracle gains over planning on the top-``rate`` scores."""
    count = math.floor(rate * len(benefit))
    if count == 0:
        return 0.0
    best = np.sort(benefit)[::-1][:count].sum()
    chosen = benefit[np.argsort(-scores, kind="mergesort")[:count]].sum()
    return float((best - chosen) / len(benefit))


def oracle(
    agent: HybridAgent,
    env_id: str,
    config: OracleConfig,
    signals: Sequence[str] | None = None,
    env_kwargs: dict[str, Any] | None = None,
) -> OracleReport:
    """Sample states along policy-driven episodes of ``env_id`` and measure the benefit of
    thinking at each (see the module docstring). ``agent`` provides the policy, the model, the
    value and the planner; its own gate is not used. ``signals`` defaults to every signal the
    agent can score (:func:`~hybrid.gates.scorable_signals`)."""
    if signals is None:
        heads = isinstance(agent.policy, Policy) and agent.policy.config.heads > 1
        signals = scorable_signals(heads, agent.value is not None, agent.gate_fit)
    check_cloneable(env_id, env_kwargs=env_kwargs)
    parts = (agent.action_space, agent.config, agent.value)
    policy = HybridAgent(agent.policy, agent.model, None, NeverPlan(), *parts)
    # plays the cloned continuations, so that ``policy`` only ever sees consecutive real steps
    continuer = HybridAgent(agent.policy, agent.model, None, NeverPlan(), *parts)
    thinker = HybridAgent(agent.policy, agent.model, agent.planner, AlwaysPlan(), *parts)
    scorers = {name: signal_scorer(name, agent.gate_fit) for name in signals}
    env = gym.make(env_id, **(env_kwargs or {}))
    benefits: list[float] = []
    baselines: list[float] = []
    scores: dict[str, list[float]] = {name: [] for name in signals}
    limit = env.spec.max_episode_steps if env.spec and env.spec.max_episode_steps else 200
    spacing = max(1, limit // config.states_per_episode)
    for episode in range(config.episodes):
        obs, _ = env.reset(seed=ORACLE_SEED_BASE + episode)
        policy.reset()
        for step in range(limit):
            choice = policy.choose(obs)
            if step % spacing == 0:
                assert choice.proposal is not None
                for name, scorer in scorers.items():
                    scores[name].append(scorer(choice.proposal))
                thinker.reset()
                planned = thinker.choose(obs).action
                with_plan = continued_return(clone(env), planned, continuer, config.horizon)
                without = continued_return(clone(env), choice.action, continuer, config.horizon)
                benefits.append(with_plan - without)
                baselines.append(without)
            obs, _, terminated, truncated, _ = env.step(choice.action)
            if terminated or truncated:
                break
    benefit = np.array(benefits)
    baseline = np.array(baselines)
    typical = float(np.abs(baseline).mean()) if len(baseline) else 0.0
    helped = benefit > config.helped_margin * typical
    score_arrays = {name: np.array(values) for name, values in scores.items()}
    return OracleReport(
        benefit=benefit,
        helped=helped,
        policy_return=baseline,
        scores=score_arrays,
        auroc={name: auroc(values, helped) for name, values in score_arrays.items()},
        rank_correlation={name: rank_correlation(values, benefit) for name, values in score_arrays.items()},
        regret={
            name: {r: regret(values, benefit, r) for r in config.rates}
            for name, values in score_arrays.items()
        },
    )
