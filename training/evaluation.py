"""The evaluate stage: the final table's three agents on the same evaluation episodes, and the
result a run hands back (:class:`TrainResult`)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from hybrid.agent import HybridAgent
from hybrid.core import Gate
from hybrid.episodes import EvalReport
from hybrid.gates import AlwaysPlan, NeverPlan
from hybrid.training.parts import Logger, RunParts
from hybrid.training.run_folder import Ownership
from hybrid.training.run_state import RunState

AGENTS = ("policy alone", "planner always", "hybrid")
"""The rows of the final table."""


@dataclass(frozen=True)
class TrainResult:
    """The trained agent's parts and the final evaluation."""

    run: Path
    agent: HybridAgent
    env_steps: int
    evaluations: dict[str, EvalReport]
    """The rows of :data:`AGENTS` (none when ``eval_episodes`` is 0)."""

    def save(self, table: str) -> None:
        """Write ``evaluation.json`` (every agent's metrics and returns) and ``result.txt``
        (``table``) into the run folder, each atomically."""
        evaluation = {
            name: {**report.metrics(""), "returns": report.returns.tolist()}
            for name, report in self.evaluations.items()
        }
        ownership = Ownership(self.run)
        ownership.write("evaluation.json", json.dumps(evaluation, indent=1))
        ownership.write("result.txt", table + "\n")


def evaluate_agents(parts: RunParts, state: RunState, log: Logger) -> dict[str, EvalReport]:
    """The policy alone, the planner always and the hybrid (the run's gate) on the same
    ``eval_episodes`` episodes from reset seeds ``eval_seed, eval_seed + 1, ...``."""
    config = parts.config
    gates: dict[str, Gate] = {
        "policy alone": NeverPlan(),
        "planner always": AlwaysPlan(),
        "hybrid": parts.gate(state),
    }
    results = {}
    for name in AGENTS:
        results[name] = parts.episodes(
            parts.agent(gates[name], state), config.eval_episodes, config.eval_seed
        )
        log(results[name].metrics(f"eval/{name.replace(' ', '_')}"), len(state.buffer))
    return results
