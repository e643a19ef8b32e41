"""The label stage: the planner's first actions at stored states, for the states a round left
unlabelled (``labels="batched"``) and for relabelling (``reanalyse``)."""

from __future__ import annotations

import time

import numpy as np
import torch

from hybrid.agent import ActingPolicy, imagine_batch, proposal_policy
from hybrid.errors import ConfigError
from hybrid.training.config import TrainConfig
from hybrid.training.data import Labels
from hybrid.training.parts import RunParts


def relabels(config: TrainConfig, iteration: int) -> bool:
    """Whether round ``iteration`` relabels its stored states (``reanalyse``) for the next
    round's planner."""
    if config.reanalyse == "every_round":
        return True
    return (
        config.reanalyse == "on_value" and config.use_value and iteration + 1 == config.value_from_iteration
    )


def reanalyse(parts: RunParts, labels: Labels, iteration: int) -> tuple[Labels, float]:
    """Every label state's action from round ``iteration``'s planner (the freshly fitted
    model and value); a state whose plan failed keeps its old label. Returns the labels and
    ms per state."""
    actions, ok, milliseconds = plan_states(parts, labels.obs, iteration)
    return Labels(labels.obs, np.where(ok[:, None], actions, labels.action)), milliseconds


def label(parts: RunParts, obs: np.ndarray, iteration: int) -> tuple[Labels, float]:
    """Labels of ``obs (N, S)`` from round ``iteration``'s planner (``labels="batched"``),
    the states whose plan failed left out; and ms per state."""
    actions, ok, milliseconds = plan_states(parts, obs, iteration)
    return Labels(obs[ok], actions[ok]), milliseconds


def plan_states(parts: RunParts, obs: np.ndarray, iteration: int) -> tuple[np.ndarray, np.ndarray, float]:
    """Round ``iteration``'s planner on every row of ``obs (N, S)``, ``label_batch`` states
    per cold-started ``plan_batch`` call, seeded by the current policy's proposals (and, for
    CEM, its sequences), as the acting agent's plans are:
    ``(first actions (N, A), plan ok (N,), ms per state)``."""
    config = parts.config
    planner = parts.planner(iteration)
    propose = proposal_policy(parts.policy, parts.model)
    attach = getattr(planner, "attach_policy", None)
    if callable(attach):  # CEM's policy sequences: the policy that acted in the round
        attach(ActingPolicy(propose))
    plan_batch = getattr(planner, "plan_batch", None)
    if not callable(plan_batch):
        raise ConfigError(
            f"--labels batched and --reanalyse need a planner with plan_batch; {config.planner} has none"
        )
    actions = np.zeros((len(obs), parts.action_size), np.float32)
    ok = np.zeros(len(obs), dtype=bool)
    start = time.perf_counter()
    batch = config.label_batch
    for first in range(0, len(obs), batch):
        rows = torch.as_tensor(obs[first : first + batch], dtype=torch.float64)
        planner.reset()
        proposals = imagine_batch(propose, parts.model, rows, config.agent.imagination_horizon)
        for offset, plan in enumerate(plan_batch(rows, proposals)):
            if plan.ok:
                actions[first + offset] = plan.actions[0].detach().cpu().float().numpy()
                ok[first + offset] = True
    return actions, ok, (time.perf_counter() - start) * 1e3 / max(len(obs), 1)
