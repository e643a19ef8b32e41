"""What online adaptation costs per step, as a share of one plan on the same model.

    python -m hybrid.eval.benchmarks.adaptation [--run DIR] [--steps 200] [--out FILE.json]
    python -m hybrid.eval.benchmarks.adaptation --render FILE.json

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
import json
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
from hybrid.errors import ConfigError
from hybrid.models.device import set_threads
from hybrid.outputs import write_atomic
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


def measure(run: str, steps: int) -> dict[str, Any]:
    """The benchmark's document: the trained model's median plan and, per kind, the mean
    adaptation per step, the median plan on the adapted model and the mean correction per step
    of the policy alone (``compensate``), in ms."""
    env_id, env_kwargs = stored_env(run)
    trained = HybridAgent.from_checkpoint(run, gate="always")
    baseline, _, _ = play(trained, gym.make(env_id, **env_kwargs), steps)
    kinds: dict[str, dict[str, float]] = {}
    for kind in KINDS:
        agent = HybridAgent.from_checkpoint(run, gate="always", adaptation=AdaptationConfig(kind))
        plans, adaptations, _ = play(agent, gym.make(env_id, **env_kwargs), steps)
        corrected = HybridAgent.from_checkpoint(
            run, gate="never", adaptation=AdaptationConfig(kind, compensate=True)
        )
        _, _, compensations = play(corrected, gym.make(env_id, **env_kwargs), steps)
        kinds[kind] = {
            "adapt_ms": float(np.mean(adaptations)),
            "plan_ms": float(np.median(plans)),
            "compensate_ms": float(np.mean(compensations)),
        }
    return {
        "env": env_id,
        "steps": steps,
        "torch": torch.__version__,
        "trained_plan_ms": float(np.median(baseline)),
        "kinds": kinds,
    }


def render(document: dict[str, Any]) -> str:
    """The printed tables of a :func:`measure` document: adaptation and correction against the
    plan on the same model (ratios of the same run)."""
    steps, trained = document["steps"], document["trained_plan_ms"]
    lines = [
        f"{document['env']}, {steps} steps planning every step; trained model: plan {trained:.2f} ms",
        f"{'kind':<8} {'adapt ms/step':>14} {'plan ms':>8} {'adapt / plan':>13} {'plan / trained plan':>20}",
    ]
    for kind, row in document["kinds"].items():
        adapt, plan = row["adapt_ms"], row["plan_ms"]
        lines.append(f"{kind:<8} {adapt:>14.3f} {plan:>8.2f} {adapt / plan:>13.3f} {plan / trained:>20.2f}")
    lines += ["", f"policy alone, compensated ({steps} steps); against the plan above"]
    lines.append(f"{'kind':<8} {'compensate ms/step':>19} {'compensate / plan':>18}")
    for kind, row in document["kinds"].items():
        compensate = row["compensate_ms"]
        lines.append(f"{kind:<8} {compensate:>19.3f} {compensate / row['plan_ms']:>18.3f}")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--run", default=str(FIXTURE), help="a run or saved agent (default: the test fixture)"
    )
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--out", default=None, help="also write the measurement to this JSON")
    parser.add_argument("--render", default=None, help="print the tables of an --out file, measure nothing")
    args = parser.parse_args(argv)
    if args.render:
        document = json.loads(Path(args.render).read_text())
        try:
            print(render(document))
        except (KeyError, TypeError, ValueError, ZeroDivisionError) as error:  # not this benchmark's file
            raise ConfigError(f"{args.render}: not a file of this benchmark ({error!r})") from error
        return
    set_threads(1)
    document = measure(args.run, args.steps)
    print(render(document))
    if args.out:
        write_atomic(Path(args.out), json.dumps(document, indent=1))


if __name__ == "__main__":
    torch.set_num_threads(1)
    main()
