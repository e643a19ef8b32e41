"""The episode runner: an agent on fixed, seeded start states under the env-fault rule, many envs
in lockstep; returns, planner share, fallbacks, time per step. Training (its final table), the
sweep, the perturbation study and the benchmarks all run episodes through :func:`evaluate`.

Why not ``gymnasium.vector``: its autoreset draws the next start state from the env's own
generator, not from ``seed + j`` (the paired start states every comparison here rests on), and a
sub-env that raises takes the whole vector env down, where the fault rule ends only that env's
episode. The runner steps a list of envs itself; the agent's batched ``act`` and ``reset(mask)``
also work in a ``gymnasium.vector`` loop (tests/test_batched_agent.py)."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from hybrid.adaptation import AdaptiveDynamics
from hybrid.agent import HybridAgent
from hybrid.constraints import Constraints
from hybrid.core import Actor, TransitionFunction
from hybrid.env_faults import EnvFaults
from hybrid.errors import ConfigError, EnvFailureError
from hybrid.gates import signal_scorer


@dataclass(frozen=True)
class EvalReport:
    """One agent over the same seeded episodes."""

    returns: np.ndarray
    """``(episodes - faults,)`` undiscounted returns of the episodes the env did not fault in."""
    planner_share: float
    """Share of steps whose action came from System 2 (``"planner"`` or ``"fallback"``)."""
    fallback_share: float
    """Share of steps that used the fallback chain (the planner failed or raised)."""
    ms_per_step: float
    """Mean wall time of one ``choose`` (or ``act``)."""
    ms_p95: float
    """95th percentile of that time."""
    steps: int
    """Env steps taken."""
    model_rows_per_step: float = 0.0
    """Mean dynamics-model row evaluations per step (:attr:`hybrid.agent.Choice.model_rows`:
    imagination, surprise and plans): the cost in a number no machine changes."""
    faults: int = 0
    """Episodes that ended in an env fault (a raising step, a NaN or inf observation or
    reward): their returns are left out of :attr:`returns`, never averaged into a table."""
    violations: np.ndarray | None = None
    """With ``evaluate(..., constraints=...)``: ``(episodes - faults,)`` per episode, as
    :attr:`returns`, the steps whose transition broke a bound (``Constraints.violation`` of the
    next observation and the action taken above the set's ``tolerance``); ``None`` without
    constraints."""
    largest_violation: np.ndarray | None = None
    """``(episodes - faults,)`` each episode's largest violation of one step (0: none)."""
    trace: dict[str, np.ndarray] | None = None
    """With ``evaluate(..., trace=True)``: one entry per step, ``(steps,)`` arrays ``episode``,
    ``step`` (within its episode), ``reward``, ``score`` (the gate's), ``system2`` (the action
    came from the planner or its fallback), ``terminated`` (the step ended its episode by
    termination, not by the time limit), ``violation`` (with constraints, else 0) and
    ``score_<signal>`` for each of ``signals``."""

    def metrics(self, prefix: str = "eval") -> dict[str, float]:
        """``{prefix}/return_mean`` and friends, for TensorBoard; the bare names
        (``return_mean``, ...) with ``prefix=""``, as ``evaluation.json`` holds them. Under
        constraints also ``violating_steps_mean`` (per episode), ``violating_episodes`` (their
        share) and ``largest_violation`` (of one step)."""
        lead = f"{prefix}/" if prefix else ""
        metrics = {
            f"{lead}return_mean": float(self.returns.mean()),
            f"{lead}return_std": float(self.returns.std()),
            f"{lead}planner_share": self.planner_share,
            f"{lead}fallback_share": self.fallback_share,
            f"{lead}ms_per_step": self.ms_per_step,
            f"{lead}ms_p95": self.ms_p95,
            f"{lead}model_rows_per_step": self.model_rows_per_step,
            f"{lead}faults": float(self.faults),
        }
        if self.violations is not None and self.largest_violation is not None and len(self.violations):
            metrics[f"{lead}violating_steps_mean"] = float(self.violations.mean())
            metrics[f"{lead}violating_episodes"] = float((self.violations > 0).mean())
            metrics[f"{lead}largest_violation"] = float(self.largest_violation.max())
        return metrics


def evaluate(
    agent: HybridAgent | Actor,
    env_id: str,
    episodes: int,
    seed: int,
    env_kwargs: dict[str, Any] | None = None,
    trace: bool = False,
    signals: Sequence[str] = (),
    max_env_failures: int = 3,
    lockstep: int | None = None,
    env_factory: Callable[[], gym.Env] | None = None,
    max_steps: int | None = None,
    replace_faults: bool = False,
    constraints: Constraints | None = None,
    reward: TransitionFunction | None = None,
) -> EvalReport:
    """Run ``episodes`` episodes, episode ``j`` reset with seed ``seed + j``: the same start
    states for every agent evaluated with the same ``seed``. A plain :class:`Actor` counts as
    never planning (scores NaN in the trace). With ``trace``, every step is recorded, with the
    score each gate signal of ``signals`` (names of :func:`hybrid.gates.make_gate`) gives it,
    whatever gate acts.

    ``lockstep`` envs play at once, one :meth:`HybridAgent.choose_batch` call per step for all
    of them (the policy, model and planner each see every playing env in one call); an env
    whose episode ends starts the next unplayed one. The default is every episode at once (at
    most 64 envs) for a :class:`HybridAgent` whose planner has ``plan_batch`` (or none), else 1
    (one episode after another, one ``act`` per step, ``reset()`` between episodes). Each env
    keeps its own warm start and random stream, so returns match a sequential run's within
    noise, not bit for bit. :attr:`EvalReport.ms_per_step` is then a batched call's time shared
    among its envs. (An ``Actor`` policy inside a ``HybridAgent`` serves every env; its own
    state, if any, is reset only when every env's is.)

    Env faults follow training's rule (:class:`~hybrid.env_faults.EnvFaults`), per env: a step
    that raises or returns a non-finite observation or reward ends its episode, which counts in
    :attr:`EvalReport.faults` and not in the returns; ``max_env_failures`` raising steps in a
    row, or every episode faulting, raise :class:`~hybrid.errors.EnvFailureError`.

    ``env_factory`` makes each env instead of ``gym.make(env_id, **env_kwargs)`` (``env_id``
    then only names the env in messages). ``max_steps`` ends each episode after at most that
    many steps, as a time limit would (its return so far counts). With ``replace_faults`` (for
    calibration, which wants ``episodes`` clean episodes), a faulted episode is replaced by one
    more from the next seed, and ``max_env_failures`` faulted episodes with no clean one between
    them raise :class:`~hybrid.errors.EnvFailureError`. With ``constraints``, every step's
    violation is measured on the real transition (:attr:`EvalReport.violations`). With
    ``reward`` (a task's, ``(obs, action, next_obs) -> (...)`` in torch), every real transition
    is scored by it instead of the env's reward (a task given at run time; the episodes still
    end as the env ends them)."""
    if max_steps is not None and max_steps < 1:
        raise ConfigError(f"max_steps must be >= 1 or None, got {max_steps}")
    if lockstep is None:
        lockstep = max(1, min(episodes, 64)) if _can_batch(agent) else 1
    if lockstep < 1 or (lockstep > 1 and not _can_batch(agent)):
        raise ConfigError(
            f"lockstep={lockstep}: needs >= 1, and > 1 needs a HybridAgent whose planner has plan_batch"
        )

    def make() -> gym.Env:
        return env_factory() if env_factory is not None else gym.make(env_id, **(env_kwargs or {}))

    runner = _Lockstep(
        agent, env_id, make, episodes, seed, signals, max_env_failures, lockstep, max_steps, replace_faults
    )
    runner.constraints, runner.reward = constraints, reward
    try:
        runner.run()
    finally:
        runner.close()
    if runner.episodes and runner.faulted == runner.episodes:  # replacements count as episodes
        raise EnvFailureError(
            f"{env_id} faulted in all {runner.episodes} evaluation episodes (NaN or inf, or raising steps)"
        )
    return runner.report(trace)


def _can_batch(agent: HybridAgent | Actor) -> bool:
    """Whether ``agent`` acts on a batch: a :class:`HybridAgent` whose planner plans one and
    whose model does not adapt to one env's transitions."""
    return (
        isinstance(agent, HybridAgent)
        and (agent.planner is None or hasattr(agent.planner, "plan_batch"))
        and not isinstance(agent.model, AdaptiveDynamics)  # it adapts to one env
    )


class _Lockstep:
    """The state of :func:`evaluate`: ``width`` envs, each playing its next episode."""

    def __init__(
        self,
        agent: HybridAgent | Actor,
        env_id: str,
        make: Callable[[], gym.Env],
        episodes: int,
        seed: int,
        signals: Sequence[str],
        max_env_failures: int,
        width: int,
        max_steps: int | None,
        replace_faults: bool,
    ) -> None:
        self.agent, self.episodes, self.seed, self.max_steps = agent, episodes, seed, max_steps
        self.env_id, self.max_env_failures, self.replace_faults = env_id, max_env_failures, replace_faults
        self.faulted_in_a_row = 0
        width = max(1, min(width, episodes))
        self.envs: list[gym.Env] = []
        for _ in range(width):
            self.envs.append(make())
        self.faults = [EnvFaults(env_id, max_env_failures, "; the evaluation stopped") for _ in range(width)]
        self.scorers = {name: signal_scorer(name, getattr(agent, "gate_fit", None)) for name in signals}
        self.obs: list[np.ndarray | None] = [None] * width
        self.episode: list[int | None] = [None] * width
        self.total = [0.0] * width
        self.step_in_episode = [0] * width
        self.previous_action: list[np.ndarray | None] = [None] * width
        """Per env the action of its episode's previous step (rate bounds count from it)."""
        self.next_episode, self.faulted = 0, 0
        self.returns: dict[int, float] = {}
        self.constraints: Constraints | None = None
        self.reward: TransitionFunction | None = None
        self.violations: dict[int, list[float]] = {}
        """Per episode, the violation of each of its steps (with constraints)."""
        self.sources: list[str] = []
        self.milliseconds: list[float] = []
        self.model_rows: list[int] = []
        self.rows: list[tuple] = []

    def close(self) -> None:
        for env in self.envs:
            env.close()

    def _start(self, slot: int) -> None:
        """Env ``slot`` starts the next unplayed episode (or stops when none is left)."""
        if self.next_episode >= self.episodes:
            self.episode[slot] = None
            return
        episode = self.next_episode
        self.next_episode += 1
        self.obs[slot] = self.envs[slot].reset(seed=self.seed + episode)[0]
        self.episode[slot], self.total[slot], self.step_in_episode[slot] = episode, 0.0, 0
        self.previous_action[slot] = None

    def run(self) -> None:
        for slot in range(len(self.envs)):
            self._start(slot)
        self.agent.reset()
        while True:
            playing = [slot for slot, episode in enumerate(self.episode) if episode is not None]
            if not playing:
                return
            start = time.perf_counter()
            decided = self._decide(playing)
            share = (time.perf_counter() - start) * 1e3 / len(playing)
            ended = np.zeros(len(self.envs), dtype=bool)
            for slot, (action, source, score, signal_scores, model_rows) in zip(
                playing, decided, strict=True
            ):
                self.milliseconds.append(share)
                self.model_rows.append(model_rows)
                self.sources.append(source)
                if self._step(slot, action, source, score, signal_scores):
                    ended[slot] = True
            if ended.any():
                if isinstance(self.agent, HybridAgent) and len(self.envs) > 1:
                    self.agent.reset(ended)
                else:  # one env: the whole agent starts an episode, as in a plain loop
                    self.agent.reset()
                for index in np.flatnonzero(ended):
                    self._start(int(index))

    def _decide(self, playing: list[int]) -> list[tuple[np.ndarray, str, float, list[float], int]]:
        """Each playing env's ``(action, source, gate score, signal scores, model rows)``."""
        none = [float("nan")] * len(self.scorers)
        observations = [obs for obs in (self.obs[slot] for slot in playing) if obs is not None]
        assert len(observations) == len(playing)  # a playing env has an observation
        if not isinstance(self.agent, HybridAgent):
            return [(self.agent.act(observations[0]), "policy", float("nan"), none, 0)]
        if len(self.envs) == 1:
            choices = [self.agent.choose(observations[0])]
        else:
            choices = self.agent.choose_batch(np.stack(observations), rows=playing)
        return [
            (
                choice.action,
                choice.source,
                choice.score,
                [score(choice.proposal) for score in self.scorers.values()] if choice.proposal else none,
                choice.model_rows,
            )
            for choice in choices
        ]

    def _step(
        self, slot: int, action: np.ndarray, source: str, score: float, signal_scores: list[float]
    ) -> bool:
        """Step env ``slot``; whether its episode ended (cleanly, or in a fault)."""
        episode = self.episode[slot]
        assert episode is not None
        result = self.faults[slot].step(self.envs[slot], action)
        if result is None or not result[4]:  # raised, or NaN/inf: the episode is a fault
            self.faulted += 1
            if self.replace_faults:
                self.faulted_in_a_row += 1
                if self.faulted_in_a_row >= self.max_env_failures:
                    raise EnvFailureError(
                        f"{self.env_id} faulted in {self.faulted_in_a_row} episodes in a row (raising "
                        "steps, or NaN or inf); calibration stopped"
                    )
                self.episodes += 1  # one more episode, from the next seed
            return True
        before = self.obs[slot]
        obs, reward, terminated, truncated, _ = result
        if self.reward is not None:
            reward = self._task_reward(before, action, obs)
        self.total[slot] += reward
        violation = 0.0
        if self.constraints is not None:
            previous = self.previous_action[slot]
            with torch.no_grad():
                violation = float(
                    self.constraints.violation(
                        torch.as_tensor(np.asarray(obs, dtype=np.float64)),
                        torch.as_tensor(np.asarray(action, dtype=np.float64)),
                        None if previous is None else torch.as_tensor(previous, dtype=torch.float64),
                    )
                )
            self.violations.setdefault(episode, []).append(violation)
        self.previous_action[slot] = np.asarray(action, dtype=np.float64).reshape(-1)
        row = (
            episode,
            self.step_in_episode[slot],
            float(reward),
            score,
            source != "policy",
            bool(terminated),
            violation,
        )
        self.rows.append((*row, *signal_scores))
        self.step_in_episode[slot] += 1
        self.obs[slot] = obs
        if terminated or truncated or self.step_in_episode[slot] == self.max_steps:
            self.returns[episode] = self.total[slot]
            self.faulted_in_a_row = 0
            return True
        return False

    def _task_reward(self, before: np.ndarray | None, action: np.ndarray, after: np.ndarray) -> float:
        """:attr:`reward` of one real transition."""
        assert self.reward is not None and before is not None

        def row(values: np.ndarray) -> torch.Tensor:
            return torch.as_tensor(np.asarray(values, dtype=np.float64))[None]

        with torch.no_grad():
            return float(self.reward(row(before), row(action), row(after))[0])

    def report(self, trace: bool) -> EvalReport:
        steps = max(len(self.sources), 1)
        columns = (
            "episode",
            "step",
            "reward",
            "score",
            "system2",
            "terminated",
            "violation",
            *(f"score_{n}" for n in self.scorers),
        )
        rows = sorted(self.rows, key=lambda row: (row[0], row[1]))  # episode by episode
        traced = (
            {name: np.array([row[i] for row in rows]) for i, name in enumerate(columns)} if trace else None
        )
        milliseconds = self.milliseconds
        clean = sorted(self.returns)
        counted = self.constraints is not None
        tolerance = self.constraints.tolerance if self.constraints is not None else 0.0
        per_episode = [np.asarray(self.violations.get(episode, [0.0])) for episode in clean]
        return EvalReport(
            returns=np.array([self.returns[episode] for episode in clean]),
            planner_share=sum(s != "policy" for s in self.sources) / steps,
            fallback_share=sum(s == "fallback" for s in self.sources) / steps,
            ms_per_step=float(np.mean(milliseconds)) if milliseconds else 0.0,
            ms_p95=float(np.percentile(milliseconds, 95)) if milliseconds else 0.0,
            steps=len(self.sources),
            model_rows_per_step=float(np.mean(self.model_rows)) if self.model_rows else 0.0,
            faults=self.faulted,
            violations=np.array([int((v > tolerance).sum()) for v in per_episode]) if counted else None,
            largest_violation=np.array([float(v.max()) for v in per_episode]) if counted else None,
            trace=traced,
        )
