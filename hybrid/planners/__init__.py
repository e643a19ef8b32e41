"""System 2: planners on a dynamics model (CEM / MPPI / random shooting, and a sequential QP)."""

from __future__ import annotations

from hybrid.planners.cem import CEMPlanner, SamplingConfig
from hybrid.planners.qp import QPPlanner, QPPlannerConfig
from hybrid.planners.rollout import Scores, TrajectoryScorer

__all__ = ["CEMPlanner", "QPPlanner", "QPPlannerConfig", "SamplingConfig", "Scores", "TrajectoryScorer"]
