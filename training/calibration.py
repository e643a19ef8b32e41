"""The calibrate stage: the final gate threshold, a quantile of the gate's scores along
policy-only episodes, then (``hybrid_calibration_rounds``) bisected on the hybrid's own episodes."""

from __future__ import annotations

import math

import numpy as np

from hybrid.gates import NeverPlan, calibrate, make_gate
from hybrid.training.parts import RUN_SEED_STRIDE, Logger, RunParts
from hybrid.training.run_state import RunState


def calibrate_threshold(parts: RunParts, state: RunState, log: Logger) -> None:
    """Set ``state.threshold`` (and ``scores``) from :meth:`RunParts.calibration_episodes` policy-only
    episodes, in lockstep, under the env-fault rule of :func:`~hybrid.episodes.evaluate`; their
    steps count in ``state.calibration_steps``."""
    config = parts.config
    signal = config.gate
    agent = parts.agent(NeverPlan(), state)
    seed = config.seed * RUN_SEED_STRIDE + 500_000
    report = parts.episodes(agent, parts.calibration_episodes(), seed, signals=(signal,), calibrating=True)
    assert report.trace is not None
    state.calibration_steps += report.steps
    state.scores = np.asarray(report.trace[f"score_{signal}"], dtype=np.float64)
    state.threshold = calibrate(state.scores, config.target_plan_rate)
    if config.hybrid_calibration_rounds:
        calibrate_on_the_hybrid(parts, state, log)
    log({"gate/threshold": state.threshold}, state.env_steps)


def calibrate_on_the_hybrid(parts: RunParts, state: RunState, log: Logger) -> None:
    """Bisect the threshold on the hybrid's own episodes (``hybrid_calibration_rounds``):
    the final threshold is the lowest tried at which the hybrid planned on at most
    ``target_plan_rate`` of its steps (else the highest tried, doubled). The gate plans
    without the budget here: the bisection measures the threshold alone."""
    config = parts.config
    assert state.threshold is not None
    threshold, too_low, enough = state.threshold, 0.0, None
    seed = config.seed * RUN_SEED_STRIDE + 600_000
    for round_ in range(config.hybrid_calibration_rounds):
        agent = parts.agent(make_gate(config.gate, threshold=threshold, fit=state.gate_fit), state)
        report = parts.episodes(
            agent, 1, seed + round_, max_steps=config.hybrid_calibration_steps, calibrating=True
        )
        state.calibration_steps += report.steps
        share = report.planner_share
        log(
            {"gate/hybrid_calibration_share": share, "gate/hybrid_calibration_threshold": threshold},
            state.env_steps,
        )
        if share <= config.target_plan_rate:
            enough = threshold if enough is None else min(enough, threshold)
        else:
            too_low = max(too_low, threshold)
        if enough is None:
            threshold = 2.0 * max(threshold, 1e-12)
        else:
            threshold = math.sqrt(too_low * enough) if too_low > 0.0 else enough / 2.0
    state.threshold = enough if enough is not None else threshold
