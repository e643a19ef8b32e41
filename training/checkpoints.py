"""The record stage: a checkpoint of the run after every round (the record, the weights, the
replay data, the labels and the gate's scores), and the state a resume reads back from it."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import torch

from hybrid.checkpoint import write_checkpoint
from hybrid.configs import to_dict
from hybrid.models.value import ValueEnsemble
from hybrid.record import (
    Counters,
    PlannerRecord,
    RunRecord,
    constraints_record,
    fit_record,
    gate_tensors,
    package_versions,
)
from hybrid.training.parts import RunParts
from hybrid.training.presets import preset_row
from hybrid.training.run_state import RunState, resumed_state


def run_record(parts: RunParts, state: RunState) -> RunRecord:
    """The record of the run as it stands: what loading the agent and resuming the run read."""
    config = parts.config
    gate_record = dataclasses.replace(
        fit_record(state.gate_fit),
        name=config.gate if state.threshold is not None or config.gate == "random" else "always",
        threshold=state.threshold,
        rate=config.target_plan_rate if config.gate == "random" else None,
        seed=config.seed,
        target_rate=config.target_plan_rate,
        budget=parts.budget(state) if state.threshold is not None else None,
    )
    return RunRecord(
        kind="run",
        env_id=config.env,
        env_kwargs=parts.env_kwargs,
        spaces=parts.spaces,
        dynamics=parts.dynamics_config,
        policy=config.policy,
        planner=PlannerRecord(config.planner, parts.sampling(state.iteration), config.qp),
        gate=gate_record,
        agent=config.agent,
        value=config.value if isinstance(parts.value, ValueEnsemble) else None,
        critic=config.critic if parts.critic is not None else None,
        calibration_scores=tuple(float(s) for s in state.scores),
        threads=torch.get_num_threads(),
        versions=package_versions(),
        train=to_dict(config),
        counters=Counters(state.iteration, state.episodes, state.calibration_steps, state.env_steps),
        preset={"name": config.preset, "overrides": preset_row(config.preset)},
        changes=tuple(state.changes),
        constraints=constraints_record(parts.constraints, "planner"),
    )


def modules(parts: RunParts) -> dict[str, torch.nn.Module]:
    """The run's trained modules by checkpoint name (the learned gate's is the state's)."""
    named: dict[str, torch.nn.Module] = {"dynamics": parts.model, "policy": parts.policy}
    if isinstance(parts.value, ValueEnsemble):
        named["value"] = parts.value
    if parts.critic is not None:
        named["critic"] = parts.critic
    return named


def save(parts: RunParts, state: RunState, suffix: str = "") -> Path:
    """Checkpoint ``iteration_NNNN{suffix}`` (keeping the newest ``keep_checkpoints``); its folder."""
    return write_checkpoint(
        parts.run,
        f"iteration_{state.iteration:04d}{suffix}",
        run_record(parts, state).to_json(),
        {
            **{name: module.state_dict() for name, module in modules(parts).items()},
            **gate_tensors(state.gate_fit),
        },
        {
            "buffer": state.buffer.arrays(),
            "labels": {"obs": state.labels.obs, "action": state.labels.action},
            "scores": {"scores": state.scores},
        },
        keep=parts.config.keep_checkpoints,
    )


def resume(parts: RunParts) -> RunState:
    """The state of the newest checkpoint of the run being resumed, its weights loaded into
    the parts (:func:`~hybrid.training.run_state.resumed_state`)."""
    return resumed_state(parts.run, parts.config, parts.spaces, modules(parts), parts.dynamics_config.device)
