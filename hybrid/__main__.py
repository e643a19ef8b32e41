"""``python -m hybrid``: the version, what is installed beside it, and the commands."""

from __future__ import annotations

import platform

import gymnasium
import numpy
import proxsuite
import torch

import hybrid

COMMANDS = (
    ("hybrid-train", "train an agent (random steps, planner rounds, distillation, calibration)"),
    ("hybrid-eval", "gate sweeps against matched random controls, the oracle, changing worlds"),
    ("hybrid-demo", "the primer's drone under the condensed linear MPC"),
)


def main() -> None:
    print(
        f"hybrid {hybrid.__version__} (python {platform.python_version()}, torch {torch.__version__}, "
        f"gymnasium {gymnasium.__version__}, numpy {numpy.__version__}, "
        f"proxsuite {getattr(proxsuite, '__version__', 'unknown')})"
    )
    for command, what in COMMANDS:
        print(f"  {command:<13} {what} ({command} --help)")


if __name__ == "__main__":
    main()
