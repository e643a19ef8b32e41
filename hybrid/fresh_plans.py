"""Fresh plans at stored states: the planner's first actions at many states at once, each
batch cold-started and seeded by the policy's proposals (and, for CEM, its sequences), as an
acting agent's plans are. Used for DAgger labels after a round (``labels="batched"``), for
relabelling (``reanalyse``) and for the learned gate's labels (:mod:`hybrid.gate_learning`).

Shapes: ``N`` states, ``S`` observation size, ``A`` action size.
"""

from __future__ import annotations

import torch
from torch import Tensor

from hybrid.agent import ActingPolicy, ProposalPolicy, imagine_batch
from hybrid.core import DynamicsModel, Planner


@torch.no_grad()
def plan_states(
    planner: Planner,
    policy: ProposalPolicy,
    model: DynamicsModel,
    obs: Tensor,
    imagination_horizon: int,
    batch: int,
) -> tuple[Tensor, Tensor]:
    """``planner``'s first action at every row of ``obs (N, S)``: ``(actions (N, A), ok (N,))``
    (``ok`` False where the plan failed; its row is then the fallback's action). ``batch`` rows
    per cold-started ``plan_batch`` call, each seeded by ``policy``'s proposals imagined on
    ``model`` (the planner's own model); a planner without ``plan_batch`` plans row by row."""
    attach = getattr(planner, "attach_policy", None)
    if callable(attach):  # CEM's policy sequences: the policy that proposes
        attach(ActingPolicy(policy))
    plan_batch = getattr(planner, "plan_batch", None)
    actions: list[Tensor] = []
    ok: list[bool] = []
    for first in range(0, len(obs), batch):
        rows = obs[first : first + batch]  # the planner casts (to its model's dtype) as it plans
        planner.reset()
        proposals = imagine_batch(policy, model, rows, imagination_horizon)
        if callable(plan_batch):
            plans = plan_batch(rows, proposals)
        else:
            plans = [planner.plan(row, proposal) for row, proposal in zip(rows, proposals, strict=True)]
        actions.extend(plan.actions[0].detach().to("cpu", torch.float64) for plan in plans)
        ok.extend(plan.ok for plan in plans)
    if not actions:
        return torch.zeros(0, model.action_size, dtype=torch.float64), torch.zeros(0, dtype=torch.bool)
    return torch.stack(actions), torch.tensor(ok, dtype=torch.bool)
