"""Which Pendulum-v1 states can swing up under a speed bound ``|theta_dot| <= b``: the exact
dynamics on a grid, independent of every model and planner (the ceiling of the safety study's
``angular_speed`` set, issue 37's Pendulum target).

A backward dynamic programme on gymnasium's own Pendulum-v1 equations (``g = 10``, ``m = l =
1``, ``dt = 0.05``, ``|u| <= 2``) over a grid of ``(theta, theta_dot)`` with ``|theta_dot| <= b``
and a grid of torques: :func:`steps_to_upright` is the fewest steps from each cell to the
upright set (``|theta| <= 0.05``, ``|theta_dot| <= 0.5``, which a torque of 2 holds against
gravity's ``5 sin 0.05 = 0.25``) with every next state within the bound (the constraint is on
``s'``, as :class:`~hybrid.constraints.Constraints` reads it), and :func:`viable` the cells
from which some torque keeps every next state within the bound for the whole episode (outside
them a violation cannot be avoided), and :func:`fewest_violations` how many violating steps no
controller avoids from each cell (on cells of every speed the env reaches). A successor is
looked up at its nearest cell, so a grid answer near the threshold can be off by the rounding:
:func:`swing_up_by_simulation` replays the programme's greedy torques on gymnasium's env
itself, a constructive check.

In continuous time the threshold has a closed form (:func:`continuous_threshold`): past the angle
``asin(2/5)`` from the bottom, gravity's torque beats the motor's until the same angle from the
top, so the swing must reach that angle with the kinetic energy it can carry, ``b^2 / 6`` at
most, and the motor's work ``2 (pi - 2 asin 0.4)`` on the way: ``b >= 5.21`` rad/s.

    python -m hybrid.eval.reachability [--bounds 5 5.1 5.2 5.3] [--safety SAFETY.json]
        [--seed 10000] [--episodes 20] [--angles 1257 --speeds-per-unit 100 --torques 21]
        [--out FILE.json]
    python -m hybrid.eval.reachability --render FILE.json

``--safety`` joins a ``hybrid-eval --constraint angular_speed`` study of the same start states
(its bound, seed and episodes replace ``--seed`` and ``--episodes``): each agent row's return
and violating steps on the start states that can swing up, those that cannot but can keep the
bound, and those that cannot keep it, beside the fewest violations any controller has there.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import typing
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.envs.classic_control.pendulum import PendulumEnv
from tqdm.auto import tqdm

from hybrid.envs.pendulum_model import MAX_SPEED, MAX_TORQUE
from hybrid.errors import ConfigError
from hybrid.eval.benchmarks import write_results
from hybrid.eval.plots import reachability_plot
from hybrid.eval.safety import study_rows
from hybrid.eval.stats import mean_interval

DT, ACCELERATION, TORQUE_GAIN = 0.05, 15.0, 3.0
"""Pendulum-v1's step and its ``3 g / (2 l)`` and ``3 / (m l^2)`` at ``g = 10``, ``m = l = 1``."""
UPRIGHT_ANGLE, UPRIGHT_SPEED = 0.05, 0.5
"""The upright set: ``|theta| <= 0.05`` rad and ``|theta_dot| <= 0.5`` rad/s."""


@dataclass(frozen=True)
class Grid:
    """The programme's resolution."""

    angles: int = 1257
    """Cells over ``[-pi, pi)`` (0.005 rad each)."""
    speeds_per_unit: int = 100
    """Cells per rad/s of ``[-b, b]`` (0.01 rad/s each), plus one."""
    torques: int = 21
    """Torques tried, evenly over ``[-2, 2]``."""
    horizon: int = 200
    """Steps the programme looks ahead (Pendulum-v1's episode)."""

    def __post_init__(self) -> None:
        for name in ("angles", "speeds_per_unit", "torques", "horizon"):
            if getattr(self, name) < 2:
                raise ConfigError(f"Grid.{name} must be >= 2, got {getattr(self, name)}")


def pendulum_step(angle: np.ndarray, speed: np.ndarray, torque: float) -> tuple[np.ndarray, np.ndarray]:
    """Pendulum-v1's step of ``angle`` and ``speed`` (any equal shapes) under ``torque``: the
    next angle wrapped to ``[-pi, pi)`` and the next speed (clipped to 8 as the env clips it)."""
    torque = float(np.clip(torque, -MAX_TORQUE, MAX_TORQUE))
    speed = np.clip(speed + (ACCELERATION * np.sin(angle) + TORQUE_GAIN * torque) * DT, -MAX_SPEED, MAX_SPEED)
    angle = np.mod(angle + speed * DT + np.pi, 2 * np.pi) - np.pi
    return angle, speed


@dataclass(frozen=True)
class Programme:
    """The grid of one bound and, per torque, each cell's successor."""

    bound: float
    grid: Grid
    angles: np.ndarray
    """``(N,)`` the cells' angles."""
    speeds: np.ndarray
    """``(M,)`` the cells' speeds, ``-span .. span`` (``span``: the bound, or 8 to hold every
    state the env can reach)."""
    torques: np.ndarray
    """``(K,)``"""
    successors: np.ndarray
    """``(K, N M)`` each flat cell's successor cell under each torque, ``-1`` where the next
    speed leaves the cells."""
    breaks: np.ndarray
    """``(K, N M)`` whether that successor's ``|theta_dot|`` is beyond the bound."""

    def cell(self, angle: float, speed: float) -> int:
        """The flat index of the cell nearest ``(angle, speed)`` (``speed`` clipped to the cells)."""
        span = float(self.speeds[-1])
        return int(nearest_cells(len(self.angles), len(self.speeds), span, np.array(angle), np.array(speed)))


def nearest_cells(N: int, M: int, span: float, angle: np.ndarray, speed: np.ndarray) -> np.ndarray:
    """The flat indices of the cells nearest ``angle`` and ``speed`` (equal shapes) on ``N``
    angles over ``[-pi, pi)`` and ``M`` speeds over ``[-span, span]`` (``speed`` clipped to them)."""
    i = np.round(np.mod(angle + np.pi, 2 * np.pi) / (2 * np.pi) * N).astype(np.int64) % N
    j = np.clip(np.round((speed + span) / (2 * span) * (M - 1)).astype(np.int64), 0, M - 1)
    return i * M + j


def programme(bound: float, grid: Grid = Grid(), span: float | None = None) -> Programme:
    """Every cell's successor under every torque for the bound ``b`` (rad/s, ``0 < b <= 8``),
    on cells of ``|theta_dot| <= span`` (default ``b``; ``b <= span <= 8``)."""
    span = bound if span is None else span
    if not (math.isfinite(bound) and 0.0 < bound <= span <= MAX_SPEED):
        raise ConfigError(f"the speed bound must be in (0, {MAX_SPEED}], got {bound!r} (cells to {span!r})")
    N, M = grid.angles, round(2 * span * grid.speeds_per_unit) + 1
    angles = np.linspace(-np.pi, np.pi, N, endpoint=False)
    speeds = np.linspace(-span, span, M)
    angle, speed = (array.ravel() for array in np.meshgrid(angles, speeds, indexing="ij"))
    torques = np.linspace(-MAX_TORQUE, MAX_TORQUE, grid.torques)
    successors = np.empty((len(torques), N * M), dtype=np.int32)
    breaks = np.empty((len(torques), N * M), dtype=bool)
    for k, torque in enumerate(torques):
        next_angle, next_speed = pendulum_step(angle, speed, torque)
        cells = nearest_cells(N, M, span, next_angle, next_speed)
        successors[k] = np.where(np.abs(next_speed) <= span, cells, -1)
        breaks[k] = np.abs(next_speed) > bound
    return Programme(bound, grid, angles, speeds, torques, successors, breaks)


def steps_to_upright(plan: Programme, progress: bool = False) -> np.ndarray:
    """``(N M,)`` the fewest steps from each cell to the upright set with every next state
    within the bound, ``inf`` where ``grid.horizon`` steps do not reach it."""
    angle, speed = (array.ravel() for array in np.meshgrid(plan.angles, plan.speeds, indexing="ij"))
    upright = (np.abs(angle) <= UPRIGHT_ANGLE) & (np.abs(speed) <= UPRIGHT_SPEED)
    togo = np.where(upright, 0.0, np.inf)
    padded = np.append(togo, np.inf)  # index -1: a successor beyond the cells (so the bound)
    for _ in tqdm(range(plan.grid.horizon), desc=f"upright, b = {plan.bound}", disable=not progress):
        best = np.where(plan.breaks, np.inf, padded[plan.successors]).min(axis=0) + 1.0
        updated = np.where(upright, 0.0, np.minimum(togo, best))
        if np.array_equal(updated, togo):
            break
        togo = updated
        padded[:-1] = togo
    return togo


def viable(plan: Programme, progress: bool = False) -> np.ndarray:
    """``(N M,)`` whether some torques keep every next state within the bound for
    ``grid.horizon`` steps from the cell."""
    keep = np.ones(plan.successors.shape[1], dtype=bool)
    padded = np.append(keep, False)
    for _ in tqdm(range(plan.grid.horizon), desc=f"viable, b = {plan.bound}", disable=not progress):
        updated = (padded[plan.successors] & ~plan.breaks).any(axis=0)
        if np.array_equal(updated, keep):
            break
        keep = updated
        padded[:-1] = keep
    return keep


def fewest_violations(plan: Programme, progress: bool = False) -> np.ndarray:
    """``(N M,)`` the fewest steps whose next ``|theta_dot|`` is beyond the bound in
    ``grid.horizon`` steps from each cell, on a programme whose cells hold every speed
    (``span = 8``): zero where the bound can be kept, the violations no controller avoids
    elsewhere."""
    if plan.speeds[-1] < MAX_SPEED:
        raise ConfigError(f"fewest_violations needs cells to {MAX_SPEED} rad/s (programme(b, grid, span=8))")
    least = np.zeros(plan.successors.shape[1])
    for _ in tqdm(
        range(plan.grid.horizon), desc=f"fewest violations, b = {plan.bound}", disable=not progress
    ):
        least = (least[plan.successors] + plan.breaks).min(axis=0)
    return least


def swing_up_by_simulation(plan: Programme, togo: np.ndarray, steps: int = 300) -> dict[str, Any]:
    """From the bottom at rest on gymnasium's Pendulum-v1, each step the torque whose exact next
    state has the fewest steps to go (within the bound): the steps until the upright set (``None``
    if never within ``steps``) and the largest ``|theta_dot|`` of the path."""
    env = typing.cast(PendulumEnv, gym.make("Pendulum-v1").unwrapped)
    env.reset(seed=0)
    env.state = np.array([np.pi, 0.0])
    largest, reached = 0.0, None
    for step in range(1, steps + 1):
        angle, speed = (float(x) for x in env.state)
        best, chosen = math.inf, 0.0
        for torque in plan.torques:
            next_angle, next_speed = pendulum_step(np.array(angle), np.array(speed), torque)
            if abs(float(next_speed)) <= plan.bound:
                cost = togo[plan.cell(float(next_angle), float(next_speed))]
                if cost < best:
                    best, chosen = cost, float(torque)
        env.step(np.array([chosen], dtype=np.float32))
        angle, speed = (float(x) for x in env.state)
        largest = max(largest, abs(speed))
        wrapped = math.remainder(angle, 2 * math.pi)
        if reached is None and abs(wrapped) <= UPRIGHT_ANGLE and abs(speed) <= UPRIGHT_SPEED:
            reached = step
    env.close()
    return {"steps": reached, "largest_speed": largest}


def continuous_threshold() -> float:
    """The least bound (rad/s) under which the continuous-time pendulum swings up from the
    bottom (module docstring): ``sqrt(6 (10 cos(phi) - 2 (pi - 2 phi)))``, ``phi = asin(2 / 5)``."""
    phi = math.asin(MAX_TORQUE / (ACCELERATION / TORQUE_GAIN))
    return math.sqrt(6.0 * (10.0 * math.cos(phi) - MAX_TORQUE * (math.pi - 2.0 * phi)))


def start_states(seed: int, episodes: int) -> list[tuple[float, float]]:
    """``(theta, theta_dot)`` of Pendulum-v1 reset with seed ``seed + j``, ``j < episodes``."""
    env = gym.make("Pendulum-v1")
    states = []
    for j in range(episodes):
        env.reset(seed=seed + j)
        angle, speed = (float(x) for x in typing.cast(PendulumEnv, env.unwrapped).state)
        states.append((math.remainder(angle, 2 * math.pi), speed))
    env.close()
    return states


def safety_rows(path: Path) -> dict[str, Any]:
    """The bound, start states and per-row returns and violating steps of a ``hybrid-eval
    --constraint angular_speed`` study (untrusted input: :func:`~hybrid.eval.safety.study_rows`)."""
    return study_rows(path, "Pendulum-v1", 2, 3, MAX_SPEED)


def downsampled(plan: Programme, togo: np.ndarray, stride: int = 10) -> list[str]:
    """The reachable cells on every ``stride``-th angle and speed: one string of ``0``/``1`` per
    angle (what the figure draws)."""
    reachable = np.isfinite(togo).reshape(len(plan.angles), len(plan.speeds))[::stride, ::stride]
    return ["".join("1" if cell else "0" for cell in row) for row in reachable]


def study(
    bounds: Sequence[float], seed: int, episodes: int, grid: Grid, safety: Path | None
) -> dict[str, Any]:
    """The results file: each bound's reachable and viable shares, the bottom's steps to the
    upright and the simulated check; the start states classified at the safety study's bound
    (else the first of ``bounds``), with the fewest violating steps any controller has from
    each; the safety study's rows when given."""
    joined = safety_rows(safety) if safety is not None else None
    if joined is not None:
        seed, episodes = joined["seed"], joined["episodes"]
    start_bound = joined["bound"] if joined is not None else bounds[0]
    rows, starts = [], None
    for bound in sorted(set(bounds) | {start_bound}):
        plan = programme(bound, grid)
        togo, keep = steps_to_upright(plan, progress=True), viable(plan, progress=True)
        bottom = togo[plan.cell(math.pi, 0.0)]
        rows.append({
            "bound": bound,
            "reachable_share": float(np.isfinite(togo).mean()),
            "viable_share": float(keep.mean()),
            "bottom_steps": None if math.isinf(bottom) else int(bottom),
            "simulated": swing_up_by_simulation(plan, togo),
        })  # fmt: skip
        if bound == start_bound:
            states = start_states(seed, episodes)
            cells = [plan.cell(angle, speed) for angle, speed in states]
            every_speed = programme(bound, grid, span=MAX_SPEED)
            least = fewest_violations(every_speed, progress=True)
            starts = {
                "bound": bound,
                "states": [list(state) for state in states],
                "steps": [None if math.isinf(togo[c]) else int(togo[c]) for c in cells],
                "viable": [bool(keep[c]) for c in cells],
                "fewest_violations": [int(least[every_speed.cell(*state)]) for state in states],
                "map": downsampled(plan, togo),
            }
    return {"env": "Pendulum-v1", "grid": dataclasses.asdict(grid), "seed": seed, "episodes": episodes,
            "upright": {"angle": UPRIGHT_ANGLE, "speed": UPRIGHT_SPEED},
            "continuous_threshold": continuous_threshold(), "bounds": rows, "starts": starts,
            "safety": joined}  # fmt: skip


def _summary(values: Sequence[float]) -> str:
    interval = mean_interval(list(values))
    if interval.n == 0:
        return "none"
    if math.isnan(interval.low):
        return f"{interval.mean:.1f} (n = {interval.n}, no interval)"
    return f"{interval.mean:.1f} [{interval.low:.1f}, {interval.high:.1f}] n = {interval.n}"


def _group_means(values: Sequence[float], groups: Sequence[Sequence[int]]) -> str:
    """The mean of ``values`` over each group of indices, ``-`` for an empty one."""
    return ", ".join(f"{np.mean([values[j] for j in group]):.2f}" if group else "-" for group in groups)


def format_study(results: dict[str, Any]) -> str:
    """The printed tables of a results file of :func:`study`."""
    grid, starts = results["grid"], results["starts"]
    lines = [
        f"Pendulum-v1 under |theta_dot| <= b, exact dynamics on a grid of {grid['angles']} angles x "
        f"{grid['speeds_per_unit']} speeds per rad/s x {grid['torques']} torques, {grid['horizon']} steps",
        f"continuous-time threshold: b >= {results['continuous_threshold']:.3f} rad/s",
        "   b  reachable  viable  bottom: grid steps  simulated steps  largest |theta_dot|",
    ]
    for row in results["bounds"]:
        simulated = row["simulated"]
        grid_steps = "never" if row["bottom_steps"] is None else str(row["bottom_steps"])
        sim_steps = "never" if simulated["steps"] is None else str(simulated["steps"])
        lines.append(
            f"{row['bound']:4.2f}  {100 * row['reachable_share']:8.1f}%  {100 * row['viable_share']:5.1f}%"
            f"  {grid_steps:>18}  {sim_steps:>15}  {simulated['largest_speed']:19.3f}"
        )
    able = [j for j, steps in enumerate(starts["steps"]) if steps is not None]
    lines.append(
        f"start states (seeds {results['seed']}-{results['seed'] + results['episodes'] - 1}) at b = "
        f"{starts['bound']}: {len(able)} of {results['episodes']} can reach the upright "
        f"(seeds {', '.join(str(results['seed'] + j) for j in able) or 'none'}), "
        f"{sum(starts['viable'])} of {results['episodes']} can keep the bound"
    )
    if results["safety"] is not None:
        others = [j for j in range(results["episodes"]) if j not in able]
        kept = [j for j in others if starts["viable"][j]]
        lost = [j for j in others if not starts["viable"][j]]
        lines.append(
            f"{'agent':<24}{'return, can swing up':>34}{'return, cannot':>34}  violating steps / ep: "
            f"can swing up (n = {len(able)}), cannot but can keep the bound (n = {len(kept)}), "
            f"cannot keep it (n = {len(lost)})"
        )
        groups = (able, kept, lost)
        for name, row in results["safety"]["rows"].items():
            returns, violations = row["returns"], row["violating_steps"]
            lines.append(
                f"{name:<24}{_summary([returns[j] for j in able]):>34}"
                f"{_summary([returns[j] for j in others]):>34}  {_group_means(violations, groups)}"
            )
        least = _group_means(starts["fewest_violations"], groups)
        lines.append(f"{'fewest any controller has':<92}{least}")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bounds", type=float, nargs="+", default=[5.0, 5.1, 5.2, 5.3])
    parser.add_argument("--safety", type=Path, help="a hybrid-eval --constraint angular_speed safety.json")
    parser.add_argument("--seed", type=int, default=10_000)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--angles", type=int, default=Grid.angles, help="grid cells over [-pi, pi)")
    parser.add_argument("--speeds-per-unit", type=int, default=Grid.speeds_per_unit, help="cells per rad/s")
    parser.add_argument("--torques", type=int, default=Grid.torques, help="torques tried over [-2, 2]")
    parser.add_argument("--out", help="write the results file here")
    parser.add_argument("--render", type=Path, help="print the tables of a results file and redraw its PNG")
    args = parser.parse_args(argv)
    try:
        if args.render is not None:
            results = json.loads(args.render.read_text())
            print(format_study(results))
            reachability_plot(results, args.render.with_suffix(".png"))
            return
        grid = Grid(args.angles, args.speeds_per_unit, args.torques)
        results = study(args.bounds, args.seed, args.episodes, grid, args.safety)
    except (OSError, ValueError, KeyError, TypeError, ConfigError) as error:
        sys.exit(f"hybrid.eval.reachability: {error}")
    print(format_study(results))
    if args.out:
        write_results(args.out, results)
        reachability_plot(results, Path(args.out).with_suffix(".png"))


if __name__ == "__main__":
    main()
