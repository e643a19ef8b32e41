"""What a run hands from round to round (:class:`RunState`), and how a resume reads it back
from the newest checkpoint: every check first (the settings that must not change, the spaces,
the gate's inputs, the weights' names, shapes and dtypes), nothing written."""

from __future__ import annotations

import dataclasses
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from hybrid.checkpoint import check_weights_fit, read_checkpoint
from hybrid.configs import from_dict
from hybrid.errors import CheckpointCorruptError, CheckpointIncompatibleError, ConfigError
from hybrid.gates import GateFit
from hybrid.record import RunRecord, Spaces, benefit_builder, checked_env_id, read_record
from hybrid.training.config import HARMLESS_CHANGES, TrainConfig, config_changes
from hybrid.training.data import Labels, Transitions

COMPARED = ("env", "seed", "seed_steps", "steps_per_iteration", "planner", "gate", "use_value")
"""Settings a resume never changes, even with ``allow_changes``: what the run's data is."""


@dataclass
class RunState:
    """What one iteration hands the next (and a checkpoint stores); the stages of the loop read
    and update it."""

    buffer: Transitions
    labels: Labels
    scores: np.ndarray
    """Gate scores at the states of the last round (computed before the model saw them)."""
    threshold: float | None
    iteration: int = 0
    episodes: int = 0
    calibration_steps: int = 0
    """Env steps of the final calibration rollouts (0 until they ran)."""
    gate_fit: GateFit | None = None
    """The combined and learned gates' fit of the last round (``fitting.fit_gate``)."""
    changes: list[dict[str, Any]] = dataclasses.field(default_factory=list)
    """Settings changed by resumes: ``{"iteration", "field", "from", "to"}``, oldest first."""

    @property
    def env_steps(self) -> int:
        """Every env step taken: training data plus calibration rollouts."""
        return len(self.buffer) + self.calibration_steps


def stored_config(run: str | Path, trust_env_module: bool = False) -> TrainConfig:
    """The :class:`TrainConfig` of the newest checkpoint of ``run`` (what ``--resume`` starts
    from), with ``resume`` set to ``run``. Its env id is checked like any id read from a file
    (:func:`~hybrid.record.checked_env_id`: no ``module:`` import unless ``trust_env_module``)."""
    checkpoint = read_checkpoint(run, parts=())
    where = f"checkpoint {checkpoint.directory}"
    config = train_config(read_record(checkpoint), where)
    checked_env_id(config.env, where, trust_env_module)
    return dataclasses.replace(config, resume=str(run))


def train_config(record: RunRecord, where: str) -> TrainConfig:
    """The run's :class:`TrainConfig` of ``record``, checked."""
    try:
        return from_dict(TrainConfig, record.train)
    except ConfigError as error:
        raise CheckpointCorruptError(f"{where}/record.json: train: {error}") from error


def accepted_changes(
    run: Path, before: TrainConfig, config: TrainConfig, record: RunRecord
) -> list[dict[str, Any]]:
    """The record's changes, then every difference of ``config`` from the checkpoint's settings
    ``before`` recorded at this iteration; refuses the differences that change the remaining
    rounds (unless ``allow_changes``)."""
    changes = config_changes(before, config)
    breaking = sorted(key for key in changes if key not in HARMLESS_CHANGES)
    if breaking and not config.allow_changes:
        listed = "; ".join(f"{key}: {changes[key][0]!r} -> {changes[key][1]!r}" for key in breaking)
        raise CheckpointIncompatibleError(
            f"resuming {run} with settings that differ from its checkpoint ({listed}): the "
            "remaining rounds would not be those of the run. Drop those flags, or pass "
            "--allow-changes to accept them (recorded in the record's changes)"
        )
    if "threads" in changes:
        warnings.warn(
            f"resuming {run} on {config.threads} torch thread(s), the run used "
            f"{changes['threads'][0]}: results will differ from an uninterrupted run",
            stacklevel=4,
        )
    iteration = record.counters.iteration if record.counters is not None else 0
    return [
        *record.changes,
        *(
            {"iteration": iteration, "field": key, "from": old, "to": new}
            for key, (old, new) in changes.items()
        ),
    ]


def resumed_state(
    run: Path, config: TrainConfig, spaces: Spaces, modules: dict[str, torch.nn.Module], device: str
) -> RunState:
    """The state of the newest checkpoint of ``run``, its weights loaded into ``modules``
    (``{"dynamics": ..., "policy": ..., "value": ...}``, built as the run builds them; the
    learned gate is built here, on ``device``), with the run's changes and its fitted gates."""
    checkpoint = read_checkpoint(run)
    where = f"checkpoint {checkpoint.directory}"
    record = read_record(checkpoint)
    if record.kind != "run" or record.counters is None:
        raise CheckpointCorruptError(
            f"{where}/record.json: an agent saved alone, not a run: nothing to resume"
        )
    before = train_config(record, where)
    differences = [
        f"train.{name}: checkpoint has {getattr(before, name)!r}, expected {getattr(config, name)!r}"
        for name in COMPARED
        if getattr(before, name) != getattr(config, name)
    ]
    if record.spaces != spaces:
        differences.append(f"spaces: checkpoint has {record.spaces}, expected {spaces}")
    if differences:
        raise CheckpointIncompatibleError(
            f"{where} (resuming {run}) is incompatible: " + "; ".join(differences)
        )
    record.check_gate_inputs(where)
    changes = accepted_changes(run, before, config, record)
    build_benefit = benefit_builder(record.gate)
    benefit = build_benefit(device) if build_benefit is not None else None
    loaded = {**modules, **({"gate": benefit} if benefit is not None else {})}
    for key, module in loaded.items():
        if key not in checkpoint.tensors:
            raise CheckpointCorruptError(f"{checkpoint.directory}: no {key}.safetensors")
        weights = f"{checkpoint.directory / key}.safetensors"
        check_weights_fit(module.state_dict(), checkpoint.tensors[key], weights)
        module.load_state_dict(checkpoint.tensors[key])
    signals = record.gate.benefit.signals if record.gate.benefit is not None else ()
    gate_fit = GateFit(record.gate.scales, benefit.eval() if benefit else None, signals)
    try:
        labels = checkpoint.arrays["labels"]
        state = RunState(
            Transitions.from_arrays(checkpoint.arrays["buffer"]),
            Labels(labels["obs"], labels["action"]),
            checkpoint.arrays["scores"]["scores"],
            record.gate.threshold,
            record.counters.iteration,
            record.counters.episodes,
            record.counters.calibration_steps,
            gate_fit,
            changes,
        )
    except (KeyError, TypeError, ValueError, AttributeError) as error:
        raise CheckpointCorruptError(
            f"{checkpoint.directory}: the arrays lack what a resume needs ({error!r})"
        ) from error
    return state
