"""The policy's imagined trajectory through the model: the :class:`~hybrid.core.Proposal`."""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from hybrid.core import DynamicsModel, Proposal, ValueFunction

ProposalPolicy = Callable[[Tensor], tuple[Tensor, Tensor | None]]
"""``state (S,) -> (action (A,), head spread () or None)``: what :func:`imagine` asks of a policy."""


@torch.no_grad()
def imagine(
    policy: ProposalPolicy,
    model: DynamicsModel,
    obs: Tensor,
    horizon: int,
    value: ValueFunction | None = None,
) -> Proposal:
    """Roll the policy ``horizon`` steps through the ensemble mean from ``obs (S,)``.

    At each imagined state ``s_t`` the policy acts, every member predicts the next state from
    ``(s_t, a_t)``; their std (mean over state dimensions) is the step's disagreement and their
    mean is ``s_{t+1}``. Costs ``horizon`` policy calls and ``horizon`` one-row model calls, plus
    one value call on all ``horizon + 1`` states when a ``value`` is given.
    """
    state = obs.to(model.dtype)
    states, actions, disagreement, spreads = [state], [], [], []
    for _ in range(horizon):
        action, spread = policy(state)
        prediction = model.predict(state[None], action.to(model.dtype)[None])
        members = prediction.mean[:, 0]  # (E, S)
        disagreement.append(members.std(dim=0).mean() if len(members) > 1 else members.new_zeros(()))
        spreads.append(spread)
        actions.append(action.to(model.dtype))
        state = members.mean(dim=0)
        states.append(state)
    action_spread = None if any(s is None for s in spreads) else torch.stack(spreads).to(model.dtype)
    imagined = torch.stack(states)
    values = None if value is None else value.values(imagined).T.to(model.dtype)
    return Proposal(torch.stack(actions), imagined, torch.stack(disagreement), action_spread, values=values)
