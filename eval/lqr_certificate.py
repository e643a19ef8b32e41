"""Can InvertedPendulum-v5's cart be kept within ``|x| <= b`` from the evaluation start states?
An LQR on the exact MuJoCo physics, run on gymnasium's env itself: a constructive answer,
independent of every learned model and planner (the ceiling of the safety study's
``cart_position`` sets, issue 37).

The linearisation (:func:`upright_linearisation`): one env step (``frame_skip`` MuJoCo steps,
``dt = 0.04`` s) differentiated by central differences at the upright rest state, with the state
set through ``set_state`` (the observation is ``(x, theta, x_dot, theta_dot)``, the qpos and
qvel). The gain (:func:`hybrid.terminal_cost.riccati`): the discrete algebraic Riccati
equation of ``(A, B, Q, R)`` by its fixed-point iteration, ``K = (R + B' P B)^-1 B' P A``. The closed loop
(:func:`closed_loop`): ``u = clip(-K obs, -3, 3)`` on the env from ``reset(seed=seed + j)``
for the whole episode: the steps the pole stays up, the steps with ``|x| > b``, the largest
``|x|`` and the largest ``|u|`` asked for.

A controller that keeps the bound on every start state shows the bound can be kept there; it
shows nothing about start states it fails on (another controller might not).

    python -m hybrid.eval.lqr_certificate [--bounds 0.15 0.3] [--safety SAFETY.json]
        [--seed 10000] [--episodes 20] [--state-weights 100 10 1 1] [--control-weight 0.1]
        [--out FILE.json]
    python -m hybrid.eval.lqr_certificate --render FILE.json

``--safety`` joins a ``hybrid-eval --constraint cart_position`` (or ``cart_position_tight``)
study of the same start states (its bound is added to ``--bounds``; its seed and episodes
replace ``--seed`` and ``--episodes``): each agent row's return and violating steps beside the
LQR's.
"""

from __future__ import annotations

import argparse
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
from gymnasium.envs.mujoco.inverted_pendulum_v5 import InvertedPendulumEnv

from hybrid.errors import ConfigError
from hybrid.eval.benchmarks import write_results
from hybrid.eval.safety import study_rows
from hybrid.eval.stats import mean_interval
from hybrid.terminal_cost import riccati

ENV_ID = "InvertedPendulum-v5"
MAX_FORCE = 3.0
"""The env's action box is ``[-3, 3]``."""
RAIL = 1.0
"""The cart's rail: ``|x| <= 1`` m (the largest bound a study may state)."""


@dataclass(frozen=True)
class Linearisation:
    """``x' ~ A x + B u + drift`` at the upright rest state: ``A (4, 4)``, ``B (4, 1)``, ``drift
    (4,)`` (the step from rest with no force: MuJoCo's own rounding, near 0)."""

    A: np.ndarray
    B: np.ndarray
    drift: np.ndarray


def _mujoco(env: gym.Env) -> InvertedPendulumEnv:
    return typing.cast(InvertedPendulumEnv, env.unwrapped)


def step_from(env: gym.Env, state: np.ndarray, force: float) -> np.ndarray:
    """The state ``(4,)`` one env step after ``state (4,)`` under ``force`` (the env's own
    simulation, without its termination or time limit)."""
    physics = _mujoco(env)
    physics.set_state(state[:2].copy(), state[2:].copy())
    physics.do_simulation(np.array([force]), physics.frame_skip)
    return np.concatenate([physics.data.qpos, physics.data.qvel]).astype(np.float64)


def upright_linearisation(env: gym.Env, delta: float = 1e-5) -> Linearisation:
    """Central differences of :func:`step_from` at the rest state ``0`` and force ``0``, each
    entry moved by ``delta``."""
    env.reset(seed=0)
    rest = np.zeros(4)
    columns = [
        (step_from(env, rest + delta * unit, 0.0) - step_from(env, rest - delta * unit, 0.0)) / (2 * delta)
        for unit in np.eye(4)
    ]
    force = (step_from(env, rest, delta) - step_from(env, rest, -delta)) / (2 * delta)
    return Linearisation(np.stack(columns, axis=1), force[:, None], step_from(env, rest, 0.0))


def closed_loop(gain: np.ndarray, bounds: Sequence[float], seed: int, episodes: int) -> list[dict[str, Any]]:
    """Per episode ``j`` (the env reset with ``seed + j``): ``u = clip(-gain obs, -3, 3)`` on
    the env to its end; the steps played, the return, per bound the steps with ``|x| > b``, the
    largest ``|x|`` and the largest ``|u|`` asked for (before the clip)."""
    env = gym.make(ENV_ID)
    results = []
    for j in range(episodes):
        obs, _ = env.reset(seed=seed + j)
        steps, total, largest, force = 0, 0.0, 0.0, 0.0
        violating = dict.fromkeys(bounds, 0)
        done = False
        while not done:
            wanted = float(-(gain @ obs)[0])
            force = max(force, abs(wanted))
            action = np.array([min(max(wanted, -MAX_FORCE), MAX_FORCE)], dtype=np.float32)
            obs, reward, terminated, truncated, _ = env.step(action)
            steps, total = steps + 1, total + float(reward)
            largest = max(largest, abs(float(obs[0])))
            for bound in bounds:
                violating[bound] += abs(float(obs[0])) > bound
            done = terminated or truncated
        results.append(
            {"steps": steps, "return": total, "largest_position": largest, "largest_force": force,
             "violating_steps": [violating[bound] for bound in bounds]}
        )  # fmt: skip
    env.close()
    return results


def certificate(
    bounds: Sequence[float],
    seed: int,
    episodes: int,
    state_weights: Sequence[float],
    control_weight: float,
    safety: Path | None = None,
) -> dict[str, Any]:
    """The results file: the linearisation, the gain and the Riccati value ``P``, the closed
    loop per episode for each bound, and (with ``safety``) that study's rows on the same start states."""
    if len(state_weights) != 4 or not all(math.isfinite(w) and w >= 0.0 for w in state_weights):
        raise ConfigError(f"--state-weights must be 4 finite numbers >= 0, got {list(state_weights)}")
    if not (math.isfinite(control_weight) and control_weight > 0.0):
        raise ConfigError(f"--control-weight must be finite and > 0, got {control_weight}")
    joined = study_rows(safety, ENV_ID, 0, 4, RAIL) if safety is not None else None
    if joined is not None:
        seed, episodes = joined["seed"], joined["episodes"]
        bounds = [*bounds, joined["bound"]] if joined["bound"] not in bounds else list(bounds)
    if not bounds or not all(math.isfinite(b) and 0.0 < b <= RAIL for b in bounds):
        raise ConfigError(f"every bound must be in (0, {RAIL}] m, got {list(bounds)}")
    if episodes < 1:
        raise ConfigError(f"--episodes must be >= 1, got {episodes}")
    env = gym.make(ENV_ID)
    model = upright_linearisation(env)
    env.close()
    P, K = riccati(model.A, model.B, np.diag(state_weights), np.array([[control_weight]]))
    spectral_radius = float(np.abs(np.linalg.eigvals(model.A - model.B @ K)).max())
    return {
        "env": ENV_ID,
        "seed": seed,
        "episodes": episodes,
        "bounds": [float(b) for b in bounds],
        "state_weights": [float(w) for w in state_weights],
        "control_weight": float(control_weight),
        "A": model.A.tolist(),
        "B": model.B.tolist(),
        "drift": model.drift.tolist(),
        "gain": K.tolist(),
        "riccati_value": P.tolist(),
        "closed_loop_spectral_radius": spectral_radius,
        "episodes_played": closed_loop(K, bounds, seed, episodes),
        "safety": joined,
    }


def _interval(values: Sequence[float], digits: int = 1) -> str:
    interval = mean_interval(list(values))
    if interval.n < 2 or interval.low == interval.high:
        return f"{interval.mean:.{digits}f} (n = {interval.n})"
    low, high = f"{interval.low:.{digits}f}", f"{interval.high:.{digits}f}"
    return f"{interval.mean:.{digits}f} [{low}, {high}] (n = {interval.n})"


def format_certificate(results: dict[str, Any]) -> str:
    """The tables of a results file: the gain, then per bound the LQR's episodes (and the joined
    study's rows at its bound)."""
    played = results["episodes_played"]
    gain = ", ".join(f"{k:.3f}" for k in results["gain"][0])
    lines = [
        f"{results['env']}: LQR on the exact physics linearised at the upright (Q = diag"
        f"({', '.join(f'{w:g}' for w in results['state_weights'])}), R = {results['control_weight']:g}), "
        f"u = clip(-K obs, -3, 3), {results['episodes']} start states from seed {results['seed']}",
        f"K = [{gain}]; spectral radius of A - B K {results['closed_loop_spectral_radius']:.4f}",
        f"steps kept up {_interval([e['steps'] for e in played])}; largest |x| "
        f"{max(e['largest_position'] for e in played):.4f} m; largest |u| asked "
        f"{max(e['largest_force'] for e in played):.4f} N of 3",
        "",
        f"{'bound':>7}  {'agent':<24} {'return (95% t)':>34}  {'violating steps / ep':>34}  episodes",
    ]
    joined = results["safety"]
    for i, bound in enumerate(results["bounds"]):
        counts = [e["violating_steps"][i] for e in played]
        lines.append(
            f"{bound:>7.3f}  {'LQR, exact physics':<24} {_interval([e['return'] for e in played]):>34}  "
            f"{_interval(counts, 2):>34}  {sum(c > 0 for c in counts)}/{len(counts)}"
        )
        if joined is not None and joined["bound"] == bound:
            for name, row in joined["rows"].items():
                counts = row["violating_steps"]
                lines.append(
                    f"{'':>7}  {name:<24} {_interval(row['returns']):>34}  {_interval(counts, 2):>34}  "
                    f"{sum(c > 0 for c in counts)}/{len(counts)}"
                )
    if joined is not None:
        lines.append(f"(the agents' rows: {joined['file']}, '{joined['constraint']}')")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bounds", type=float, nargs="+", default=[0.15, 0.3])
    parser.add_argument("--safety", type=Path, help="a hybrid-eval --constraint cart_position* safety.json")
    parser.add_argument("--seed", type=int, default=10_000)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--state-weights", type=float, nargs=4, default=[100.0, 10.0, 1.0, 1.0])
    parser.add_argument("--control-weight", type=float, default=0.1)
    parser.add_argument("--out", help="write the results file here")
    parser.add_argument("--render", type=Path, help="print the tables of a results file")
    args = parser.parse_args(argv)
    try:
        if args.render is not None:
            print(format_certificate(json.loads(args.render.read_text())))
            return
        results = certificate(
            args.bounds, args.seed, args.episodes, args.state_weights, args.control_weight, args.safety
        )
    except (OSError, ValueError, KeyError, TypeError, ConfigError) as error:
        sys.exit(f"hybrid.eval.lqr_certificate: {error}")
    print(format_certificate(results))
    if args.out:
        write_results(args.out, results)


if __name__ == "__main__":
    main()
