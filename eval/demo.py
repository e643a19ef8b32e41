"""``hybrid-demo``: the primer's drone flown by ``LinearMPC`` through a reference step.

    hybrid-demo [--horizon 30] [--steps 200] [--out runs/demo] ...

Prints, for each reference segment, the settling time (to within 2% of the step), the
overshoot, the thrust-bound violations (must be 0) and the median and p95 solve time; writes
``drone_mpc.png`` (altitude against the reference, thrust against its bounds) to ``--out``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tyro

from hybrid.envs.drone import DroneAltitudeEnv, DroneConfig
from hybrid.mpc import LinearMPC


@dataclass(frozen=True)
class DemoConfig:
    """Flight plan and controller of the demo."""

    horizon: int = 30
    """MPC horizon N in steps (0.05 s each)."""
    steps: int = 200
    """Length of the flight in steps."""
    start_height: float = 1.0
    """Height at rest at the start, m."""
    first_reference: float = 2.0
    """Reference height for the first half, m."""
    second_reference: float = 4.0
    """Reference height from the middle step on, m."""
    output_weight: float = 1.0
    """Q: weight of the squared height error."""
    change_weight: float = 1e-3
    """S: weight of the squared thrust change between steps."""
    disturbance: float = 0.0
    """Constant external force on the drone in N (known to the model)."""
    out: Path = Path("runs/demo")
    """Folder for the plot."""


@dataclass(frozen=True)
class Flight:
    """What happened on one flight: ``T`` steps."""

    times: np.ndarray
    """``(T + 1,)`` seconds."""
    heights: np.ndarray
    """``(T + 1,)`` true heights."""
    references: np.ndarray
    """``(T + 1,)`` reference heights."""
    thrusts: np.ndarray
    """``(T,)`` thrusts applied."""
    solve_ms: np.ndarray
    """``(T,)`` wall time of each ``LinearMPC.solve``."""
    solved: np.ndarray
    """``(T,)`` whether each solve was verified (``ok``)."""
    max_thrust: float
    change_step: int


def fly(config: DemoConfig) -> Flight:
    """Fly the drone with ``LinearMPC`` from ``start_height`` through both references."""
    change_step = config.steps // 2
    env = DroneAltitudeEnv(
        DroneConfig(
            reference_schedule=((change_step, config.second_reference),), disturbance=config.disturbance
        )
    )
    mpc = LinearMPC(
        env.linear_model(),
        config.horizon,
        Q=np.eye(1) * config.output_weight,
        S=np.eye(1) * config.change_weight,
        u_min=0.0,
        u_max=env.config.max_thrust,
    )
    env.reset(seed=0, options={"height": config.start_height, "reference": config.first_reference})
    thrust = np.array([env.config.hover_thrust])
    heights, references, thrusts, solve_ms, solved = [env.state[0]], [env.reference], [], [], []
    for _ in range(config.steps):
        # As in the primer, the controller holds the current reference over its horizon.
        solution = mpc.solve(env.state, env.reference, thrust)
        thrust = solution.u[0]
        action = thrust.astype(np.float32)
        if not env.action_space.contains(action):
            raise AssertionError(f"LinearMPC returned {action}, outside {env.action_space}")
        env.step(action)
        heights.append(env.state[0])
        references.append(env.reference)
        thrusts.append(float(thrust[0]))
        solve_ms.append(solution.solve_ms)
        solved.append(solution.ok)
    return Flight(
        times=np.arange(config.steps + 1) * env.config.dt,
        heights=np.array(heights),
        references=np.array(references),
        thrusts=np.array(thrusts),
        solve_ms=np.array(solve_ms),
        solved=np.array(solved),
        max_thrust=env.config.max_thrust,
        change_step=change_step,
    )


def step_response(
    times: np.ndarray, heights: np.ndarray, start: float, target: float, band: float = 0.02
) -> tuple[float, float]:
    """Settling time (s after the segment starts) into ``band`` of the step, and overshoot in %."""
    step = target - start
    outside = np.flatnonzero(np.abs(heights - target) > band * abs(step))
    settled_index = 0 if len(outside) == 0 else outside[-1] + 1
    settling = float(times[settled_index] - times[0]) if settled_index < len(times) else float("inf")
    overshoot = max(0.0, float(np.max((heights - target) * np.sign(step)))) / abs(step) * 100
    return settling, overshoot


def report(flight: Flight, config: DemoConfig) -> dict[str, float]:
    """Metrics of both segments and of the solver, as a flat dict."""
    k = flight.change_step
    first = step_response(
        flight.times[: k + 1], flight.heights[: k + 1], config.start_height, config.first_reference
    )
    second = step_response(flight.times[k:], flight.heights[k:], flight.heights[k], config.second_reference)
    violations = int(np.sum((flight.thrusts < 0.0) | (flight.thrusts > flight.max_thrust)))
    return {
        "settling_s_first": first[0],
        "overshoot_pct_first": first[1],
        "settling_s_second": second[0],
        "overshoot_pct_second": second[1],
        "bound_violations": violations,
        "unverified_solves": int(np.sum(~flight.solved)),
        "solve_ms_median": float(np.median(flight.solve_ms)),
        "solve_ms_p95": float(np.percentile(flight.solve_ms, 95)),
        "final_error_m": float(abs(flight.heights[-1] - config.second_reference)),
    }


def plot(flight: Flight, path: Path) -> None:
    """Altitude against the reference, and thrust against its bounds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, (altitude, thrust) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    altitude.plot(flight.times, flight.heights, label="height")
    altitude.step(flight.times, flight.references, where="post", linestyle="--", label="reference")
    altitude.set_ylabel("height (m)")
    altitude.legend(loc="lower right")
    altitude.set_title("Drone altitude hold with LinearMPC (ProxSuite)")
    thrust.step(flight.times[:-1], flight.thrusts, where="post", label="thrust")
    for bound in (0.0, flight.max_thrust):
        thrust.axhline(bound, color="red", linestyle=":", linewidth=1)
    thrust.set_ylabel("thrust (N)")
    thrust.set_xlabel("time (s)")
    thrust.legend(loc="upper right")
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=100)
    plt.close(figure)


def run(config: DemoConfig) -> dict[str, float]:
    """Fly, print the metrics, write the plot; returns the metrics."""
    flight = fly(config)
    metrics = report(flight, config)
    path = config.out / "drone_mpc.png"
    plot(flight, path)
    print(f"drone altitude hold, horizon {config.horizon}, {config.steps} steps of 0.05 s")
    print(f"{'segment':<22} {'settling (s)':>12} {'overshoot (%)':>14}")
    print(
        f"{config.start_height:g} m -> {config.first_reference:g} m{'':<12} "
        f"{metrics['settling_s_first']:>12.2f} {metrics['overshoot_pct_first']:>14.2f}"
    )
    print(
        f"{config.first_reference:g} m -> {config.second_reference:g} m{'':<12} "
        f"{metrics['settling_s_second']:>12.2f} {metrics['overshoot_pct_second']:>14.2f}"
    )
    print(f"thrust bound violations: {metrics['bound_violations']}")
    print(f"unverified solves (fallbacks): {metrics['unverified_solves']}")
    print(f"solve time: median {metrics['solve_ms_median']:.3f} ms, p95 {metrics['solve_ms_p95']:.3f} ms")
    print(f"plot: {path}")
    return metrics


def main(argv: Sequence[str] | None = None) -> None:
    run(tyro.cli(DemoConfig, args=argv, description=__doc__.splitlines()[0]))


if __name__ == "__main__":
    main()
