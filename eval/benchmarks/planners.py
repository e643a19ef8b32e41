"""Milliseconds per planning step of CEM and the QP planner on a 5-member 3x200 ensemble,
against torch's matmul throughput measured in the same run.

    python -m eval.benchmarks.planners [--plans 5] [--threads N]

The ensemble (Pendulum-v1 sizes: 3 observations, 1 action; untrained weights, which cost the
same as trained ones) is wrapped so that every ``predict`` call is timed and its FLOPs counted
(``2 * rows * sum(in * out)`` over the layers). Printed per configuration: ms per plan, the
time inside the model, the model's achieved GFLOP/s and its share of (a) a large square
matmul and (b) a batched matmul of the ensemble's own layer shape, and the share of the plan
spent outside the model (sampling, ranking, updates, bookkeeping; for the QP planner also
ProxSuite and the condensing). Targets: model evaluation >= 50% of the measured matmul
throughput; everything in CEM that is not the model forward < 20% of its time.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence
from dataclasses import dataclass

import gymnasium as gym
import torch
from torch import Tensor

from hybrid.core import DynamicsModel, Prediction
from hybrid.planners import CEMPlanner, QPPlanner, QPPlannerConfig, SamplingConfig
from hybrid.tasks import task_for
from models import EnsembleConfig, EnsembleDynamics


class TimedModel:
    """A :class:`DynamicsModel` that times its inner model's ``predict`` and counts its FLOPs."""

    def __init__(self, model: EnsembleDynamics) -> None:
        self.model = model
        self.observation_size, self.action_size = model.observation_size, model.action_size
        self.ensemble_size = model.ensemble_size
        sizes = [layer.weight.shape[1:] for layer in (*model.hidden, model.head)]
        self.flops_per_row = 2 * sum(int(a) * int(b) for a, b in sizes)
        self.seconds, self.flops = 0.0, 0

    @property
    def device(self) -> torch.device:
        return self.model.device

    @property
    def dtype(self) -> torch.dtype:
        return self.model.dtype

    def predict(self, obs: Tensor, action: Tensor) -> Prediction:
        start = time.perf_counter()
        prediction = self.model.predict(obs, action)
        self.seconds += time.perf_counter() - start
        self.flops += self.flops_per_row * prediction.mean.shape[0] * prediction.mean.shape[1]
        return prediction

    def clear(self) -> None:
        self.seconds, self.flops = 0.0, 0


def matmul_gflops(shape: tuple[int, ...], repeats: int = 20) -> float:
    """Best GFLOP/s of ``torch.matmul`` on float32 operands ``(..., m, k) @ (..., k, n)``."""
    *batch, m, k, n = shape
    left, right = torch.randn(*batch, m, k), torch.randn(*batch, k, n)
    torch.matmul(left, right)
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        torch.matmul(left, right)
        best = min(best, time.perf_counter() - start)
    count = 1
    for size in batch:
        count *= size
    return 2 * count * m * k * n / best / 1e9


@dataclass(frozen=True)
class Timing:
    """One configuration's figures, per plan."""

    name: str
    plan_ms: float
    model_ms: float
    model_gflops: float
    details: str


def time_planner(name: str, planner: CEMPlanner | QPPlanner, model: TimedModel, plans: int) -> Timing:
    """Means over ``plans`` plans from the states of a short rollout, after one warm-up plan."""
    env = gym.make("Pendulum-v1")
    obs, _ = env.reset(seed=0)
    planner.plan(torch.as_tensor(obs))
    model.clear()
    extra: dict[str, float] = {}
    start = time.perf_counter()
    for _ in range(plans):
        plan = planner.plan(torch.as_tensor(obs))
        for key, value in plan.stats.items():
            extra[key] = extra.get(key, 0.0) + value / plans
        obs, *_ = env.step(plan.actions[0].float().numpy())
    total = (time.perf_counter() - start) / plans
    details = ""
    if "planner/qp_ms" in extra:
        qp_ms, iterations = extra["planner/qp_ms"], extra["planner/sqp_iterations"]
        details = f"ProxSuite+condensing {qp_ms:.1f} ms, {iterations:.1f} SQP iterations"
    return Timing(
        name, total * 1e3, model.seconds / plans * 1e3, model.flops / max(model.seconds, 1e-12) / 1e9, details
    )


def run(plans: int) -> tuple[float, float, list[Timing]]:
    env = gym.make("Pendulum-v1")
    task = task_for(env)
    torch.manual_seed(0)
    ensemble = EnsembleDynamics(
        3, 1, EnsembleConfig(ensemble_size=5, hidden_size=200, hidden_layers=3, device="cpu")
    )
    model: DynamicsModel = TimedModel(ensemble)
    square = matmul_gflops((2048, 2048, 2048), repeats=5)
    layer = matmul_gflops((5, 80, 200, 200))
    configs = [
        ("CEM default (P400 E40 I5 H15)", CEMPlanner(model, task, env.action_space, SamplingConfig())),
        (
            "CEM PETS-like (P500 E50 I5 H30)",
            CEMPlanner(
                model,
                task,
                env.action_space,
                SamplingConfig(population=500, elites=50, iterations=5, horizon=30),
            ),
        ),
        ("QP planner H10", QPPlanner(model, task, env.action_space, QPPlannerConfig(horizon=10))),
        ("QP planner H30", QPPlanner(model, task, env.action_space, QPPlannerConfig(horizon=30))),
    ]
    with torch.no_grad():
        timings = [time_planner(name, planner, model, plans) for name, planner in configs]
    return square, layer, timings


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plans", type=int, default=5, help="plans timed per configuration")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    args = parser.parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    square, layer, timings = run(args.plans)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    print(
        f"matmul throughput: (a) 2048^3 fp32 {square:.1f} GFLOP/s; (b) ensemble layer bmm 5x(80x200x200) "
        f"{layer:.1f} GFLOP/s"
    )
    print(
        f"{'configuration':<32} {'ms/plan':>8} {'model ms':>9} {'GFLOP/s':>8} {'of (a)':>7} {'of (b)':>7} "
        f"{'outside model':>13}"
    )
    for t in timings:
        outside = 1 - t.model_ms / t.plan_ms
        print(
            f"{t.name:<32} {t.plan_ms:>8.1f} {t.model_ms:>9.1f} {t.model_gflops:>8.1f} "
            f"{t.model_gflops / square:>6.0%} {t.model_gflops / layer:>6.0%} {outside:>12.0%}  {t.details}"
        )
    cem = timings[0]
    print(
        f"targets: CEM model evaluation at {cem.model_gflops / square:.0%} of (a) (>= 50%), "
        f"{1 - cem.model_ms / cem.plan_ms:.0%} of CEM outside the model (< 20%)"
    )


if __name__ == "__main__":
    main()
