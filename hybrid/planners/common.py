"""What the planners share: the observation check, the per-row memory of the previous plan, and
the per-row random streams of a batch."""

from __future__ import annotations

import math
from collections.abc import Sequence

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor

from hybrid.core import DynamicsModel, Proposal
from hybrid.errors import InputError
from hybrid.spaces import box_bounds


def validated_obs(obs: object, model: DynamicsModel) -> Tensor:
    """``obs`` as a finite ``(S,)`` tensor of the model's dtype and device, else :class:`InputError`."""
    obs = torch.as_tensor(obs, dtype=model.dtype, device=model.device)
    if obs.shape != (model.observation_size,):
        raise InputError(f"obs must have shape ({model.observation_size},), got {tuple(obs.shape)}")
    return _finite(obs)


def validated_batch(obs: object, model: DynamicsModel) -> Tensor:
    """``obs`` as a finite ``(B, S)`` tensor (``B >= 1``) of the model's dtype and device, else
    :class:`InputError` naming the first bad row and column."""
    obs = torch.as_tensor(obs, dtype=model.dtype, device=model.device)
    if obs.ndim != 2 or obs.shape[0] == 0 or obs.shape[1] != model.observation_size:
        raise InputError(f"obs must have shape (B, {model.observation_size}), got {tuple(obs.shape)}")
    return _finite(obs)


def _finite(obs: Tensor) -> Tensor:
    if not bool(torch.isfinite(obs).all()):
        index = tuple(int(i) for i in (~torch.isfinite(obs)).nonzero()[0])
        where = ", ".join(map(str, index))
        raise InputError(f"obs[{where}] = {float(obs[index])} is not finite")
    return obs


def batch_rows(batch: int, rows: Sequence[int] | None) -> list[int]:
    """The warm-start slots of a batch of ``batch`` observations: ``rows``, else ``0 .. B-1``;
    :class:`InputError` for a wrong count, a negative or a repeated slot."""
    slots = list(range(batch)) if rows is None else [int(r) for r in rows]
    if len(slots) != batch or len(set(slots)) != batch or any(r < 0 for r in slots):
        raise InputError(f"rows must be {batch} distinct slots >= 0, one per observation, got {rows!r}")
    return slots


def batch_proposals(batch: int, proposals: Sequence[Proposal | None] | None) -> list[Proposal | None]:
    """One proposal (or ``None``) per observation."""
    if proposals is None:
        return [None] * batch
    if len(proposals) != batch:
        raise InputError(f"got {len(proposals)} proposals for {batch} observations")
    return list(proposals)


def previous_actions(proposals: Sequence[Proposal | None], like: Tensor) -> Tensor:
    """``(B, A)`` each row's :attr:`~hybrid.core.Proposal.previous_action` (NaN for a row
    without a proposal or one at an episode's first step), in ``like``'s dtype and device
    (``like (..., A)``): where the constraints' rate bounds start."""
    missing = torch.full(like.shape[-1:], math.nan, dtype=like.dtype, device=like.device)
    known = [None if p is None else p.previous_action for p in proposals]
    return torch.stack([missing if a is None else a.to(missing).reshape(missing.shape) for a in known])


def policy_first_actions(proposals: Sequence[Proposal | None], like: Tensor) -> Tensor:
    """``(B, A)`` each row's policy action (the proposal's ``actions[0]``; NaN for a row without
    a proposal), in ``like``'s dtype and device (``like (..., A)``): what the safety filter stays
    near."""
    missing = torch.full(like.shape[-1:], math.nan, dtype=like.dtype, device=like.device)
    return torch.stack([missing if p is None else p.actions[0].to(missing) for p in proposals])


def first_action_distance(candidates: Tensor, references: Tensor, half_range: Tensor) -> Tensor:
    """``(B, K)`` the squared distance, in half-ranges, of each candidate's first action
    (``candidates (B, K, H, A)``) to its row's reference ``(B, A)`` (NaN where that is NaN)."""
    return (((candidates[:, :, 0] - references[:, None].to(candidates)) / half_range) ** 2).sum(dim=-1)


def row_seed(seed: int, row: int) -> int:
    """The seed of batch slot ``row``'s random stream: ``seed`` itself for slot 0 (a
    one-observation planner), a stream of its own for every other slot. A planner seeded with
    ``row_seed(seed, r)`` plans row ``r`` of a batch planned with ``seed`` from slot ``r``."""
    if row == 0:
        return int(seed)
    return int(np.random.SeedSequence([int(seed) % 2**63, row]).generate_state(1, np.uint64)[0] % 2**63)


class RowGenerators:
    """One ``torch.Generator`` per batch slot, seeded by :func:`row_seed`, made when first used."""

    def __init__(self, seed: int, device: torch.device) -> None:
        self.seed, self.device = seed, device
        self._streams: dict[int, torch.Generator] = {}

    def __getitem__(self, row: int) -> torch.Generator:
        if row not in self._streams:
            self._streams[row] = torch.Generator(device=self.device).manual_seed(row_seed(self.seed, row))
        return self._streams[row]

    def reseed(self, seed: int) -> None:
        """Restart every slot's stream from ``seed`` (as if the planner had been made with it)."""
        self.seed = seed
        self._streams.clear()


class SequenceMemory:
    """The action box, and per batch slot the previous plan shifted one step per call: the warm
    start and the first fallback.

    It assumes one :meth:`~hybrid.core.Planner.plan` call per env step for each slot; whoever
    skips steps (an agent whose gate kept the policy's action) resets that slot. A
    one-observation plan uses slot 0.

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
        self.half_range = (self.high - self.low) / 2
        """``(A,)`` the box's half-widths: the unit of sampling spreads and of the filter's distance."""
        self._previous: dict[int, Tensor] = {}

    def clear(self, rows: Sequence[int] | None = None) -> None:
        """Forget the previous plan of ``rows`` (of every slot when ``None``)."""
        if rows is None:
            self._previous.clear()
        for row in rows or ():
            self._previous.pop(int(row), None)

    def remember(self, actions: Tensor, row: int) -> None:
        """Keep ``actions (H, A)`` for slot ``row``'s next call; a sequence of another shape or with
        NaN/inf is not a warm start: the slot is cleared instead (the next call starts cold)."""
        shape = (self.horizon, *self.low.shape)
        if tuple(actions.shape) != shape or not bool(torch.isfinite(actions).all()):
            self._previous.pop(row, None)
            return
        self._previous[row] = actions.detach().clone()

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

    def prior(self, proposal: Proposal | None) -> Tensor | None:
        """The proposal's actions fitted to the horizon, or ``None``."""
        return None if proposal is None else self.fit_to_horizon(proposal.actions)

    def shifted(self, row: int) -> Tensor | None:
        """Slot ``row``'s previous plan advanced one step (its last action held), or ``None``."""
        previous = self._previous.get(row)
        if previous is None:
            return None
        return torch.cat([previous[1:], previous[-1:]])

    def initial_mean(self, prior: Tensor | None, row: int) -> Tensor:
        """``(H, A)``: the shifted previous plan, else ``prior``, else the middle of the box."""
        shifted = self.shifted(row)
        if shifted is not None:
            return shifted
        if prior is not None:
            return prior.clone()
        return ((self.low + self.high) / 2).expand(self.horizon, -1).clone()

    def fallback(self, prior: Tensor | None, row: int) -> Tensor:
        """``(H, A)`` to return when planning failed: same order as :meth:`initial_mean`; it is
        remembered, so the next call shifts it again."""
        actions = self.initial_mean(prior, row)
        self.remember(actions, row)
        return actions

    def clip(self, actions: Tensor) -> Tensor:
        """``actions (..., A)`` clipped into the box."""
        return torch.maximum(torch.minimum(actions, self.high), self.low)
