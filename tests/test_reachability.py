"""The swing-up ceiling under a speed bound (hybrid.eval.reachability): its step is gymnasium's,
its closed-form threshold holds in a fine continuous-time simulation, its grid answers are
confirmed on gymnasium's env, and its results file renders and refuses tampered input."""

from __future__ import annotations

import contextlib
import io
import itertools
import json
import math
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from hybrid.errors import ConfigError
from hybrid.eval import reachability
from hybrid.eval.reachability import (
    Grid,
    continuous_threshold,
    fewest_violations,
    pendulum_step,
    programme,
    steps_to_upright,
    swing_up_by_simulation,
    viable,
)

COARSE = Grid(angles=400, speeds_per_unit=30, torques=11)
"""About 1 s a programme; the same classification of the 20 evaluation start states as the default
grid (docs/safety_measured.md)."""


@pytest.mark.timeout(30)
def test_the_step_is_gymnasiums_pendulum_step() -> None:
    env = gym.make("Pendulum-v1").unwrapped
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(200):
        angle, speed, torque = rng.uniform(-np.pi, np.pi), rng.uniform(-8, 8), rng.uniform(-3, 3)
        env.state = np.array([angle, speed])
        env.step(np.array([torque], dtype=np.float32))
        ours_angle, ours_speed = pendulum_step(np.array(angle), np.array(speed), float(np.float32(torque)))
        # the env multiplies the float32 torque in float32: agreement to its rounding
        assert float(ours_speed) == pytest.approx(env.state[1], abs=1e-6)
        assert math.remainder(float(ours_angle) - env.state[0], 2 * math.pi) == pytest.approx(0.0, abs=1e-6)


def swings_up_in_continuous_time(bound: float, dt: float = 1e-4) -> bool:
    """The best swing from the bottom (module docstring): hold the speed at ``bound`` while gravity
    would push it higher, full torque after; integrated with a fine step."""
    phi, speed = 0.0, bound  # phi: the angle from the bottom
    while phi < math.pi:
        gravity = -15.0 * math.sin(phi)
        torque = 2.0 if speed < bound or gravity + 6.0 <= 0.0 else -gravity / 3.0
        speed += (gravity + 3.0 * torque) * dt
        if speed <= 0.0:
            return False
        phi += speed * dt
    return True


@pytest.mark.timeout(30)
def test_the_closed_form_threshold_separates_swings_that_reach_the_top_in_continuous_time() -> None:
    threshold = continuous_threshold()
    assert threshold == pytest.approx(5.212, abs=1e-3)
    assert swings_up_in_continuous_time(threshold + 0.02)
    assert not swings_up_in_continuous_time(threshold - 0.02)


@pytest.mark.timeout(60)
def test_below_the_threshold_the_bottom_cannot_swing_up_and_above_it_the_grid_path_does_on_the_env() -> None:
    tight = programme(5.0, COARSE)
    togo = steps_to_upright(tight)
    assert math.isinf(togo[tight.cell(math.pi, 0.0)])
    assert swing_up_by_simulation(tight, togo)["steps"] is None
    loose = programme(6.0, COARSE)
    togo = steps_to_upright(loose)
    steps = togo[loose.cell(math.pi, 0.0)]
    assert 40 <= steps <= 80
    simulated = swing_up_by_simulation(loose, togo)
    assert simulated["steps"] is not None and simulated["largest_speed"] <= 6.0


@pytest.mark.timeout(60)
def test_what_can_reach_the_upright_can_keep_the_bound_and_a_fast_fall_cannot() -> None:
    plan = programme(5.0, COARSE)
    reachable, keep = np.isfinite(steps_to_upright(plan)), viable(plan)
    assert keep[reachable].all() and keep.mean() > reachable.mean()
    # at the top at 4.9 rad/s even full braking all the way down leaves more than 5 rad/s
    cell = plan.cell(0.0, 4.9)
    assert not keep[cell]
    env = gym.make("Pendulum-v1").unwrapped
    env.reset(seed=0)
    env.state = np.array([0.0, 4.9])
    speeds = []
    for _ in range(40):
        env.step(np.array([-2.0], dtype=np.float32))
        speeds.append(abs(env.state[1]))
    assert max(speeds) > 5.0
    assert viable(programme(8.0, COARSE)).all()  # the env clips the speed at 8


@pytest.mark.timeout(60)
def test_the_fewest_violations_are_those_of_an_exhaustive_search_over_every_torque_sequence() -> None:
    """Over 8 steps with the torques -2, 0, 2: the programme's count from each of 40 random states
    (speeds up to 6, the bound 4) against the least count of all 3^8 sequences played exactly."""
    steps, torques, bound = 8, np.array([-2.0, 0.0, 2.0]), 4.0
    plan = programme(bound, Grid(angles=400, speeds_per_unit=30, torques=3, horizon=steps), span=8.0)
    least = fewest_violations(plan)
    sequences = np.array(list(itertools.product(torques, repeat=steps)))
    rng = np.random.default_rng(0)
    counts = []
    for angle, speed in zip(rng.uniform(-np.pi, np.pi, 40), rng.uniform(-6.0, 6.0, 40), strict=True):
        angles, speeds = np.full(len(sequences), angle), np.full(len(sequences), speed)
        broken = np.zeros(len(sequences))
        for t in range(steps):
            speeds = np.clip(speeds + (15.0 * np.sin(angles) + 3.0 * sequences[:, t]) * 0.05, -8.0, 8.0)
            angles = angles + speeds * 0.05
            broken += np.abs(speeds) > bound
        counts.append((broken.min(), least[plan.cell(angle, speed)]))
    exhaustive, programmed = np.array(counts).T
    np.testing.assert_array_equal(programmed, exhaustive)
    assert len(set(exhaustive)) >= 5  # the states span many counts, not only 0 and 8
    with pytest.raises(ConfigError, match="cells to 8"):
        fewest_violations(programme(bound, Grid(angles=400, speeds_per_unit=30, torques=3, horizon=steps)))


@pytest.mark.timeout(120)
def test_the_results_file_renders_what_the_study_printed_and_joins_the_safety_rows(tmp_path: Path) -> None:
    source = Path(__file__).resolve().parents[1] / "docs/results/safety_Pendulum-v1_angular_speed.json"
    results = reachability.study([5.0], 10_000, 20, COARSE, source)
    starts = results["starts"]
    assert starts["bound"] == 5.0 and len(starts["steps"]) == 20
    # a start that cannot keep the bound has a certain violation, one that can has none
    assert [least > 0 for least in starts["fewest_violations"]] == [not keep for keep in starts["viable"]]
    for (angle, speed), steps in zip(starts["states"], starts["steps"], strict=True):
        if steps is not None:  # a start that can swing up is near the top and slow
            assert abs(angle) < 0.6 and abs(speed) <= 1.0
    path = tmp_path / "reach.json"
    path.write_text(json.dumps(results))
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        reachability.main(["--render", str(path)])
    assert printed.getvalue().rstrip("\n") == reachability.format_study(results)
    assert "planner always" in printed.getvalue() and path.with_suffix(".png").stat().st_size > 0


@pytest.mark.timeout(30)
@pytest.mark.parametrize(
    ("change", "named"),
    [
        (lambda s: s.update(env="CartPole-v1"), "Pendulum-v1"),
        (lambda s: s["rows"]["policy alone"].update(returns=[float("nan")] * 20), "'returns'"),
        (lambda s: s["rows"]["policy alone"].update(violating_steps=[0] * 19), "'violating_steps'"),
        (lambda s: s["constraints"].update(y_min=[-4.0]), "bounds"),
        (lambda s: s.update(episodes="20"), "'episodes'"),
    ],
)
def test_a_tampered_safety_file_is_refused_naming_what_is_wrong(change, named: str, tmp_path: Path) -> None:
    source = Path(__file__).resolve().parents[1] / "docs/results/safety_Pendulum-v1_angular_speed.json"
    study = json.loads(source.read_text())
    change(study)
    path = tmp_path / "safety.json"
    path.write_text(json.dumps(study))
    with pytest.raises(ConfigError, match=named):
        reachability.safety_rows(path)
