"""The policy's imagined trajectory through the model: the :class:`~hybrid.core.Proposal`."""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from hybrid.core import DynamicsModel, Proposal, ValueFunction

ProposalPolicy = Callable[[Tensor], tuple[Tensor, Tensor | None]]
"""``states (N, S) -> (actions (N, A), head spreads (N,) or None)``: what :func:`imagine` asks of
a policy."""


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
    return imagine_batch(policy, model, obs[None], horizon, value)[0]


@torch.no_grad()
def imagine_batch(
    policy: ProposalPolicy,
    model: DynamicsModel,
    obs: Tensor,
    horizon: int,
    value: ValueFunction | None = None,
) -> list[Proposal]:
    """:func:`imagine` from each row of ``obs (N, S)``, all rows in one policy call and one model
    call per imagined step (and one value call): ``N`` proposals."""
    state = obs.to(model.dtype)
    states, actions, disagreement, spreads = [state], [], [], []
    for _ in range(horizon):
        action, spread = policy(state)
        action = action.to(model.dtype)
        members = model.predict(state, action).mean  # (E, N, S)
        if len(members) > 1:
            disagreement.append(members.std(dim=0).mean(dim=-1))
        else:
            disagreement.append(members.new_zeros(members.shape[1]))
        spreads.append(spread)
        actions.append(action)
        state = members.mean(dim=0)
        states.append(state)
    imagined = torch.stack(states, dim=1)  # (N, H + 1, S)
    known = [s for s in spreads if s is not None]
    action_spread = torch.stack(known, dim=1).to(model.dtype) if len(known) == len(spreads) else None
    values = None if value is None else value.values(imagined).permute(1, 2, 0).to(model.dtype)
    planned_actions, steps_disagreement = torch.stack(actions, dim=1), torch.stack(disagreement, dim=1)
    return [
        Proposal(
            planned_actions[n],
            imagined[n],
            steps_disagreement[n],
            None if action_spread is None else action_spread[n],
            values=None if values is None else values[n],
        )
        for n in range(len(obs))
    ]
