"""How many of hybrid's files one ``act()`` call enters, when the gate keeps the policy and when
it plans (a reader follows the same path, and every crossing costs a Python call).

    python -m hybrid.eval.benchmarks.act_path [--run DIR]

``sys.setprofile`` records every Python function entered during one ``act()`` after a warm-up
call; the files are those under hybrid's installed root (the repository), with their count of
calls. The default run is the format-1 fixture the tests load (the drone, CEM, with a value).
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from types import FrameType
from typing import Any

import numpy as np

import hybrid
from hybrid.agent import HybridAgent
from hybrid.gates import AlwaysPlan, NeverPlan

ROOT = Path(hybrid.__file__).resolve().parent.parent
FIXTURE = ROOT / "tests" / "fixtures" / "run_v1"


def files_entered(agent: HybridAgent, obs: np.ndarray) -> Counter[str]:
    """Project file (relative to the repository) -> functions entered in it by one ``act(obs)``."""
    agent.act(obs)  # warm: lazy imports and first-call work are not the path
    entered: Counter[str] = Counter()

    def profile(frame: FrameType, event: str, arg: Any) -> None:
        if event != "call" or frame.f_code.co_filename.startswith("<"):  # generated code (dataclasses)
            return
        path = Path(frame.f_code.co_filename).resolve()
        if path.is_relative_to(ROOT) and ".venv" not in path.parts:
            entered[path.relative_to(ROOT).as_posix()] += 1

    sys.setprofile(profile)
    try:
        agent.act(obs)
    finally:
        sys.setprofile(None)
    return entered


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--run", default=str(FIXTURE), help="a run or saved agent (default: the test fixture)"
    )
    args = parser.parse_args(argv)
    agent = HybridAgent.load(args.run)
    obs = np.full(agent.model.observation_size, 0.1, dtype=np.float32)
    for name, gate in (("policy (never plans)", NeverPlan()), ("planning (always)", AlwaysPlan())):
        agent.gate = gate
        entered = files_entered(agent, obs)
        print(f"{name}: {len(entered)} files")
        for path, calls in entered.most_common():
            print(f"  {calls:>5}  {path}")


if __name__ == "__main__":
    main()
