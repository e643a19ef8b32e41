"""What both planners share: the observation check and the memory of the previous plan."""

from __future__ import annotations

import gymnasium as gym
import torch
from torch import Tensor

from hybrid.core import DynamicsModel
from hybrid.errors import InputError
from hybrid.spaces import box_bounds


def validated_obs(obs: object, model: DynamicsModel) -> Tensor:
    """``obs`` as a finite ``(S,)`` tensor of the model's dtype and device, else :class:`InputError`."""
    obs = torch.as_tensor(obs, dtype=model.dtype, device=model.device)
    if obs.shape != (model.observation_size,):
        raise InputError(f"obs must have shape ({model.observation_size},), got {tuple(obs.shape)}")
    if not bool(torch.isfinite(obs).all()):
        index = int((~torch.isfinite(obs)).nonzero()[0])
        raise InputError(f"obs[{index}] = {float(obs[index])} is not finite")
    return obs


class SequenceMemory:
    """The action box, and the previous plan shifted one step per call: the warm start and the
    first fallback.

    It assumes one :meth:`~hybrid.core.Planner.plan` call per env step; whoever skips steps
    (an agent whose gate kept the policy's action) calls ``reset()`` on the planner.

    Args:
        horizon: ``H``.
        action_space: a finite 1-D Box of the model's action size.
        model: gives the dtype and device of the sequences.
    """

    def __init__(self, horizon: int, action_space: gym.Space, model: DynamicsModel) -> None:
        self.horizon = horizon
        self.low_numpy, self.high_numpy = box_bounds(action_space, model.action_size)
        self.low = torch.as_tensor(self.low_numpy, dtype=model.dtype, device=model.device)
        """``(A,)`` lower bounds."""
        self.high = torch.as_tensor(self.high_numpy, dtype=model.dtype, device=model.device)
        """``(A,)`` upper bounds."""
        self._previous: Tensor | None = None

    def clear(self) -> None:
        """Forget the previous plan."""
        self._previous = None

    def remember(self, actions: Tensor) -> None:
        """Keep ``actions (H, A)`` for the next call; a sequence of another shape or with NaN/inf
        is not a warm start: the memory is cleared instead (the next call starts cold)."""
        shape = (self.horizon, *self.low.shape)
        if tuple(actions.shape) != shape or not bool(torch.isfinite(actions).all()):
            self._previous = None
            return
        self._previous = actions.detach().clone()

    def fit_to_horizon(self, actions: Tensor) -> Tensor | None:
        """``actions (h, A)`` truncated or padded (last action held) to ``(H, A)`` and clipped to
        the box; ``None`` when they are empty, misshapen or not finite (a broken prior is ignored)."""
        actions = torch.as_tensor(actions, dtype=self.low.dtype, device=self.low.device)
        if actions.ndim != 2 or actions.shape[0] == 0 or actions.shape[1:] != self.low.shape:
            return None
        if not bool(torch.isfinite(actions).all()):
            return None
        if len(actions) < self.horizon:
            actions = torch.cat([actions, actions[-1:].expand(self.horizon - len(actions), -1)])
        return self.clip(actions[: self.horizon])

    def shifted(self) -> Tensor | None:
        """The previous plan advanced one step (its last action held), or ``None``."""
        if self._previous is None:
            return None
        return torch.cat([self._previous[1:], self._previous[-1:]])

    def initial_mean(self, prior: Tensor | None) -> Tensor:
        """``(H, A)``: the shifted previous plan, else ``prior``, else the middle of the box."""
        shifted = self.shifted()
        if shifted is not None:
            return shifted
        if prior is not None:
            return prior.clone()
        return ((self.low + self.high) / 2).expand(self.horizon, -1).clone()

    def fallback(self, prior: Tensor | None) -> Tensor:
        """``(H, A)`` to return when planning failed: same order as :meth:`initial_mean`; it is
        remembered, so the next call shifts it again."""
        actions = self.initial_mean(prior)
        self.remember(actions)
        return actions

    def clip(self, actions: Tensor) -> Tensor:
        """``actions (..., A)`` clipped into the box."""
        return torch.maximum(torch.minimum(actions, self.high), self.low)
