"""``training``: the outer loop, its data, checkpoints and the ``hybrid-train`` entry point."""

from __future__ import annotations

from hybrid.training.config import TrainConfig
from hybrid.training.data import Labels, Transitions
from hybrid.training.evaluation import TrainResult
from hybrid.training.loop import RoundCallback, RoundEnd, Trainer

__all__ = ["Labels", "RoundCallback", "RoundEnd", "TrainConfig", "TrainResult", "Trainer", "Transitions"]
