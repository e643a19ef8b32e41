"""What online adaptation costs per step, as a share of one plan on the same model.

    python -m hybrid.eval.benchmarks.adaptation [--run DIR] [--steps 200]

A run's agent (default: the test fixture, the drone) plays ``--steps`` steps of its env twice
in the same process, planning on every step: once on the trained model, once on an
:class:`~hybrid.adaptation.AdaptiveDynamics` of each kind. Printed per kind: the mean time of
adaptation per step (``observe``: the window and the fit; a mean, since with ``refit_every``
or a time budget most steps only join the window) and the median time of one plan, their ratio
(the issue's target: at most 0.2), and the plan's time on the adapted model against the
trained one (a residual is added to every model call; the gradient kind's copy costs what the
trained network does). Then the policy alone with ``compensate`` (each kind): the mean time of
the policy's correction per step (``compensate``: two model calls), against the same plan.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

import hybrid
from hybrid.adaptation import KINDS, AdaptationConfig, AdaptiveDynamics
from hybrid.agent import HybridAgent
from hybrid.models.device import set_threads
from hybrid.record import stored_env

FIXTURE = Path(hybrid.__file__).resolve().parent.parent / "tests" / "fixtures" / "run_v1"


def timed(method: Callable[..., Any], times: list[float]) -> Callable[..., Any]:
    """``method``, appending each call's wall time in ms to ``times``."""

    def call(*args: object, **kwargs: object) -> Any:
        start = time.perf_counter()
        try:
            return method(*args, **kwargs)
        finally:
            times.append((time.perf_counter() - start) * 1e3)

    return call


def play(agent: HybridAgent, env: gym.Env, steps: int) -> tuple[list[float], list[float], list[float]]:
    """``(ms per plan, ms per adaptation, ms per compensation)`` over ``steps`` steps (the last
    two: empty when the model does not adapt or compensate)."""
    obs, _ = env.reset(seed=0)
    agent.reset()
    plans: list[float] = []
    adaptations: list[float] = []
    compensations: list[float] = []
    model = agent.model
    if isinstance(model, AdaptiveDynamics):  # time the agent's own calls
        model.observe = timed(model.observe, adaptations)  # type: ignore[method-assign]
        model.compensate = timed(model.compensate, compensations)  # type: ignore[method-assign]
    for _ in range(steps):
        choice = agent.choose(obs)
        plans.append(choice.planner_ms)
        obs, _, terminated, truncated, _ = env.step(choice.action)
        if terminated or truncated:
            obs, _ = env.reset()
            agent.reset()
    return plans, adaptations, compensations


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--run", default=str(FIXTURE), help="a run or saved agent (default: the test fixture)"
    )
    parser.add_argument("--steps", type=int, default=200)
    args = parser.parse_args(argv)
    set_threads(1)
    env_id, env_kwargs = stored_env(args.run)
    trained = HybridAgent.from_checkpoint(args.run, gate="always")
    baseline, _, _ = play(trained, gym.make(env_id, **env_kwargs), args.steps)
    print(
        f"{env_id}, {args.steps} steps planning every step; trained model: plan {np.median(baseline):.2f} ms"
    )
    print(
        f"{'kind':<8} {'adapt ms/step':>14} {'plan ms':>8} {'adapt / plan':>13} {'plan / trained plan':>20}"
    )
    plan_ms: dict[str, float] = {}
    for kind in KINDS:
        agent = HybridAgent.from_checkpoint(args.run, gate="always", adaptation=AdaptationConfig(kind))
        plans, adaptations, _ = play(agent, gym.make(env_id, **env_kwargs), args.steps)
        adapt, plan = float(np.mean(adaptations)), float(np.median(plans))
        plan_ms[kind] = plan
        print(
            f"{kind:<8} {adapt:>14.3f} {plan:>8.2f} {adapt / plan:>13.3f} {plan / np.median(baseline):>20.2f}"
        )
    print(f"\npolicy alone, compensated ({args.steps} steps); against the plan above")
    print(f"{'kind':<8} {'compensate ms/step':>19} {'compensate / plan':>18}")
    for kind in KINDS:
        adaptation = AdaptationConfig(kind, compensate=True)
        agent = HybridAgent.from_checkpoint(args.run, gate="never", adaptation=adaptation)
        _, _, compensations = play(agent, gym.make(env_id, **env_kwargs), args.steps)
        compensate = float(np.mean(compensations))
        print(f"{kind:<8} {compensate:>19.3f} {compensate / plan_ms[kind]:>18.3f}")


if __name__ == "__main__":
    torch.set_num_threads(1)
    main()
