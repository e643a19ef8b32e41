"""What batching buys: B states planned in one call against one state's plan, and episodes in
lockstep against one after another, each ratio against a baseline measured in the same run.

    python -m hybrid.eval.benchmarks.batched [--batches 1 8 32] [--repeats 3]
    python -m hybrid.eval.benchmarks.batched --run DIR [--episodes 20]

Part 1 (the Pendulum-v1 sizes of ``hybrid.eval.benchmarks.planners``: a 5-member 3x200 ensemble,
untrained weights, which cost what trained ones cost): CEM with the default settings and the
QP planner at H = 10 plan for B states of a rollout, cold (no warm start), in one
``plan_batch`` call. Printed: ms per call, its ratio to one state's plan (B sequential plans
would be B x), and for CEM the model's GFLOP/s as a share of (a) a 2048^3 matmul and (b) a
batched matmul of the ensemble layer at the batch's row count. Targets: CEM <= 16x and the QP
planner <= 6x at B = 32; model evaluation >= 50% of (a).

Part 2 (``--run DIR``, a trained run): the run's agent (its planner, its gate) and the same
agent with the planner on every step play ``--episodes`` episodes on the same start states,
in lockstep (``evaluate``'s default) and one after another (``lockstep=1``). Printed: wall
time of each and their ratio, and the paired per-episode return difference (mean, largest,
n printed).
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from hybrid.agent import HybridAgent
from hybrid.episodes import evaluate
from hybrid.eval.benchmarks import write_results
from hybrid.eval.benchmarks.planners import TimedModel, matmul_gflops
from hybrid.gates import AlwaysPlan
from hybrid.models import EnsembleConfig, EnsembleDynamics
from hybrid.planners import CEMPlanner, QPPlanner, QPPlannerConfig, SamplingConfig
from hybrid.record import stored_env
from hybrid.tasks import task_for


def rollout_states(count: int) -> torch.Tensor:
    """``(count, 3)`` Pendulum-v1 states: resets with seeds 0, 1, ... advanced 10 random steps."""
    env = gym.make("Pendulum-v1")
    env.action_space.seed(0)
    states = []
    for seed in range(count):
        obs, _ = env.reset(seed=seed)
        for _ in range(10):
            obs, *_ = env.step(env.action_space.sample())
        states.append(obs)
    return torch.as_tensor(np.stack(states))


def time_batches(
    planner: CEMPlanner | QPPlanner, model: TimedModel, batches: Sequence[int], repeats: int
) -> list[tuple[int, float, float]]:
    """``(B, best ms per plan_batch call, model GFLOP/s)`` for each ``B``, cold starts."""
    states = rollout_states(max(batches))
    results = []
    for batch in batches:
        planner.reset()
        planner.plan_batch(states[:batch])  # warm-up
        best, gflops = float("inf"), 0.0
        for _ in range(repeats):
            planner.reset()
            model.clear()
            start = time.perf_counter()
            planner.plan_batch(states[:batch])
            seconds = time.perf_counter() - start
            if seconds < best:
                best, gflops = seconds, model.flops / max(model.seconds, 1e-12) / 1e9
        results.append((batch, best * 1e3, gflops))
    return results


def planning_results(batches: Sequence[int], repeats: int) -> dict[str, Any]:
    """Part 1's measurements (the results file's content): per planner and ``B``, the best ms
    per call and the model's GFLOP/s, with the matmul rates to compare them to (for CEM, the
    ensemble layer's batched matmul at the batch's rows, measured beside it)."""
    env = gym.make("Pendulum-v1")
    torch.manual_seed(0)
    ensemble = EnsembleDynamics(
        3, 1, EnsembleConfig(ensemble_size=5, hidden_size=200, hidden_layers=3, device="cpu")
    )
    model = TimedModel(ensemble)
    task = task_for(env)
    square = matmul_gflops((2048, 2048, 2048), repeats=5)
    planners: dict[str, CEMPlanner | QPPlanner] = {
        "iCEM default (P48 E6 I4 H15)": CEMPlanner(model, task, env.action_space, SamplingConfig()),
        "QP planner H10": QPPlanner(model, task, env.action_space, QPPlannerConfig(horizon=10)),
    }
    rows = []
    with torch.no_grad():
        for name, planner in planners.items():
            for batch, ms, gflops in time_batches(planner, model, batches, repeats):
                sampled = isinstance(planner, CEMPlanner)
                layer = matmul_gflops((5, batch * 80, 200, 200), repeats=5) if sampled else None
                rows.append(
                    {"planner": name, "batch": batch, "ms": ms, "gflops": gflops, "layer_gflops": layer}
                )
    return {
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "square_gflops": square,
        "rows": rows,
    }


def planning_table(results: dict[str, Any]) -> list[str]:
    """Part 1's lines from :func:`planning_results`' content: every ratio against the same
    planner's ``B = 1`` call, every share against the rates measured in the same run."""
    square = results["square_gflops"]
    lines = [
        f"torch {results['torch']}, {results['threads']} thread(s); matmul (a) 2048^3 fp32: "
        f"{square:.1f} GFLOP/s",
        f"{'planner':<28} {'B':>3} {'ms/call':>9} {'x one plan':>10} {'model GFLOP/s':>14} {'of (a)':>7} "
        f"{'of (b)':>7}",
    ]
    single: dict[str, float] = {}
    for row in results["rows"]:
        name, batch, ms, gflops, layer = (
            row["planner"],
            row["batch"],
            row["ms"],
            row["gflops"],
            row["layer_gflops"],
        )
        one = single.setdefault(name, ms if batch == 1 else float("nan"))
        shares = f"{gflops / square:>6.0%} {gflops / layer:>6.0%}" if layer else f"{'':>6} {'':>6}"
        lines.append(f"{name:<28} {batch:>3} {ms:>9.1f} {ms / one:>9.1f}x {gflops:>14.1f} {shares}")
    return lines


def lockstep_table(run: str, episodes: int) -> list[str]:
    """Part 2's lines."""
    env_id, env_kwargs = stored_env(run)
    lines = [
        f"{env_id}, {run}: {episodes} episodes (n = {episodes}, the same start states)",
        f"{'agent':<16} {'lockstep s':>10} {'one by one s':>12} {'ratio':>6} {'mean diff':>10} "
        f"{'max |diff|':>10} {'mean return':>11}",
    ]
    for name in ("as trained", "planner always"):
        agent = HybridAgent.from_checkpoint(run, gate=AlwaysPlan() if name == "planner always" else None)
        timed = []
        for lockstep in (None, 1):
            start = time.perf_counter()
            report = evaluate(agent, env_id, episodes, 20_000, env_kwargs, lockstep=lockstep)
            timed.append((time.perf_counter() - start, report.returns))
        (batched_s, batched), (sequential_s, sequential) = timed
        difference = batched - sequential if len(batched) == len(sequential) else np.array([np.nan])
        lines.append(
            f"{name:<16} {batched_s:>10.1f} {sequential_s:>12.1f} {batched_s / sequential_s:>5.2f}x "
            f"{difference.mean():>10.2f} {np.abs(difference).max():>10.2f} {sequential.mean():>11.1f}"
        )
    return lines


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 8, 32], help="states per call")
    parser.add_argument("--repeats", type=int, default=3, help="timed calls per batch size (best kept)")
    parser.add_argument("--run", default=None, help="a trained run: lockstep against sequential episodes")
    parser.add_argument("--episodes", type=int, default=20, help="episodes per agent (with --run)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--out", default=None, help="write part 1's measurements here (JSON)")
    parser.add_argument("--render", default=None, help="print part 1's table from a file written by --out")
    args = parser.parse_args(argv)
    if args.render is not None:
        print("\n".join(planning_table(json.loads(Path(args.render).read_text()))))
        return
    torch.set_num_threads(args.threads)
    if args.run is not None:
        print("\n".join(lockstep_table(args.run, args.episodes)))
        return
    if args.batches[0] != 1:
        raise SystemExit("--batches must start with 1 (the baseline every ratio is against)")
    results = planning_results(args.batches, args.repeats)
    print("\n".join(planning_table(results)))
    if args.out is not None:
        write_results(args.out, results)


if __name__ == "__main__":
    main()
