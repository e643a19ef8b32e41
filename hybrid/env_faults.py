"""The env-fault rule, one for every loop that steps an env (training, calibration, evaluation).

A step that raises ends its episode; ``limit`` raising steps in a row raise
:class:`~hybrid.errors.EnvFailureError`. A step with a non-finite observation or reward also
ends its episode, is not learned from, and (in an evaluation) makes the episode a fault whose
return never enters a table.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from hybrid.errors import EnvFailureError


@dataclass
class EnvFaults:
    """Steps an env, turning its faults into episode ends, and counts them."""

    env_id: str
    limit: int
    """Raising steps in a row that stop the loop."""
    advice: str = ""
    """Appended to the :class:`EnvFailureError` message (what was saved, how to go on)."""
    raised: int = 0
    rejected: int = 0
    in_a_row: int = 0

    def step(self, env: gym.Env, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, bool] | None:
        """``(next_obs, reward, terminated, truncated, learnable)``, or ``None`` if the env raised.

        A non-finite observation or reward comes back as ``truncated=True, learnable=False``.
        """
        try:
            next_obs, reward, terminated, truncated, _ = env.step(action)
        except Exception as error:  # an env fault ends the episode, not the run
            self.raised += 1
            self.in_a_row += 1
            if self.in_a_row >= self.limit:
                raise EnvFailureError(
                    f"{self.env_id} raised on {self.in_a_row} steps in a row (last: "
                    f"{type(error).__name__}: {error}){self.advice}"
                ) from error
            return None
        self.in_a_row = 0
        try:
            finite = bool(
                np.isfinite(np.asarray(reward, dtype=np.float64)).all()
                and np.isfinite(np.asarray(next_obs, dtype=np.float64)).all()
            )
        except (TypeError, ValueError):  # an observation or reward that is not numeric
            finite = False
        if not finite:
            self.rejected += 1
            return next_obs, float("nan"), False, True, False
        return next_obs, float(reward), bool(terminated), bool(truncated), True
