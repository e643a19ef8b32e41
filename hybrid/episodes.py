"""The episode runner: an agent on fixed, seeded start states under the env-fault rule; returns,
planner share, fallbacks, time per step. Training (its final table), the sweep, the perturbation
study and the benchmarks all run episodes through :func:`evaluate`."""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from hybrid.agent import HybridAgent
from hybrid.core import Actor
from hybrid.env_faults import EnvFaults
from hybrid.errors import EnvFailureError
from hybrid.gates import make_gate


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
    faults: int = 0
    """Episodes that ended in an env fault (a raising step, a NaN or inf observation or
    reward): their returns are left out of :attr:`returns`, never averaged into a table."""
    trace: dict[str, np.ndarray] | None = None
    """With ``evaluate(..., trace=True)``: one entry per step, ``(steps,)`` arrays ``episode``,
    ``step`` (within its episode), ``reward``, ``score`` (the gate's), ``system2`` (the action
    came from the planner or its fallback), ``terminated`` (the step ended its episode by
    termination, not by the time limit), and ``score_<signal>`` for each of ``signals``."""

    def metrics(self, prefix: str = "eval") -> dict[str, float]:
        """``{prefix}/return_mean`` and friends, for TensorBoard and JSON."""
        return {
            f"{prefix}/return_mean": float(self.returns.mean()),
            f"{prefix}/return_std": float(self.returns.std()),
            f"{prefix}/planner_share": self.planner_share,
            f"{prefix}/fallback_share": self.fallback_share,
            f"{prefix}/ms_per_step": self.ms_per_step,
            f"{prefix}/ms_p95": self.ms_p95,
            f"{prefix}/faults": float(self.faults),
        }


def evaluate(
    agent: HybridAgent | Actor,
    env_id: str,
    episodes: int,
    seed: int,
    env_kwargs: dict[str, Any] | None = None,
    trace: bool = False,
    signals: Sequence[str] = (),
    max_env_failures: int = 3,
) -> EvalReport:
    """Run ``episodes`` episodes, episode ``j`` reset with seed ``seed + j``: the same start
    states for every agent evaluated with the same ``seed``. A plain :class:`Actor` counts as
    never planning (scores NaN in the trace). With ``trace``, every step is recorded, with the
    score each gate signal of ``signals`` (names of :func:`hybrid.gates.make_gate`) gives it,
    whatever gate acts.

    Env faults follow training's rule (:class:`~hybrid.env_faults.EnvFaults`): a step that
    raises or returns a non-finite observation or reward ends its episode, which counts in
    :attr:`EvalReport.faults` and not in the returns; ``max_env_failures`` raising steps in a
    row, or every episode faulting, raise :class:`~hybrid.errors.EnvFailureError`."""
    env = gym.make(env_id, **(env_kwargs or {}))
    faults = EnvFaults(env_id, max_env_failures, "; the evaluation stopped")
    faulted = 0
    scorers = {name: make_gate(name, threshold=0.0) for name in signals}
    returns, sources, milliseconds = [], [], []
    rows: list[tuple] = []
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        agent.reset()
        total, done, step = 0.0, False, 0
        while not done:
            start = time.perf_counter()
            signal_scores = [float("nan")] * len(scorers)
            if isinstance(agent, HybridAgent):
                choice = agent.choose(obs)
                action, source, score = choice.action, choice.source, choice.score
                if choice.proposal is not None:
                    signal_scores = [s.decide(choice.proposal).score for s in scorers.values()]
            else:
                action, source, score = agent.act(obs), "policy", float("nan")
            milliseconds.append((time.perf_counter() - start) * 1e3)
            sources.append(source)
            result = faults.step(env, action)
            if result is None or not result[4]:  # raised, or NaN/inf: the episode is a fault
                faulted += 1
                break
            obs, reward, terminated, truncated, _ = result
            total += reward
            done = terminated or truncated
            if trace:
                rows.append(
                    (
                        episode,
                        step,
                        float(reward),
                        score,
                        source != "policy",
                        bool(terminated),
                        *signal_scores,
                    )
                )
            step += 1
        else:
            returns.append(total)
    env.close()
    if episodes and faulted == episodes:
        raise EnvFailureError(
            f"{env_id} faulted in all {episodes} evaluation episodes (NaN or inf, or raising steps)"
        )
    steps = max(len(sources), 1)
    columns = (
        "episode",
        "step",
        "reward",
        "score",
        "system2",
        "terminated",
        *(f"score_{n}" for n in scorers),
    )
    traced = {name: np.array([row[i] for row in rows]) for i, name in enumerate(columns)} if trace else None
    return EvalReport(
        returns=np.array(returns),
        planner_share=sum(s != "policy" for s in sources) / steps,
        fallback_share=sum(s == "fallback" for s in sources) / steps,
        ms_per_step=float(np.mean(milliseconds)) if milliseconds else 0.0,
        ms_p95=float(np.percentile(milliseconds, 95)) if milliseconds else 0.0,
        steps=len(sources),
        faults=faulted,
        trace=traced,
    )
