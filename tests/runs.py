"""A small training configuration that trains the drone in a few seconds."""

from __future__ import annotations

from hybrid.planners import SamplingConfig
from models.dynamics import EnsembleConfig
from models.fitting import FitConfig, FitSchedule
from models.policy import PolicyConfig
from training.loop import TrainConfig

TINY = TrainConfig(
    env="hybrid/DroneAltitude-v0",
    seed_steps=200,
    iterations=2,
    steps_per_iteration=100,
    always_plan_iterations=1,
    eval_episodes=0,
    calibration_episodes=1,
    progress=False,
    dynamics=EnsembleConfig(ensemble_size=3, hidden_size=64, hidden_layers=2),
    dynamics_fit=FitConfig(max_epochs=40),
    policy=PolicyConfig(heads=3, hidden_size=64),
    policy_fit=FitSchedule(max_epochs=40),
    sampling=SamplingConfig(population=100, elites=10, iterations=3),
)
