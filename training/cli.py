"""``hybrid-train``: train a hybrid agent on a gymnasium env, log to TensorBoard, print the result.

    hybrid-train [--env Pendulum-v1] [--out runs/hybrid] [--resume DIR] [--FIELD VALUE ...]

Every field of :class:`~hybrid.training.config.TrainConfig` (and of the configs nested in it) is a
flag; ``hybrid-train --help`` shows the ones a user sets, in groups, with the defaults that apply,
``--help-advanced`` every one.
"""

from __future__ import annotations

import argparse
import dataclasses
import signal
import sys
import threading
from collections.abc import Sequence
from pathlib import Path

from hybrid.checkpoint import CHECKPOINTS, list_checkpoints
from hybrid.envs import importable_from_working_directory
from hybrid.errors import HybridError, OutputError
from hybrid.flags import parse_flags
from hybrid.gates import signal_names
from hybrid.planners import planner_names
from hybrid.training.config import TrainConfig, config_changes
from hybrid.training.evaluation import TrainResult
from hybrid.training.help import ADVANCED, short_help
from hybrid.training.loop import Trainer
from hybrid.training.presets import NAMED, describe, with_preset
from hybrid.training.run_folder import TENSORBOARD, Mode, RunFolder
from hybrid.training.run_state import stored_config


def report(result: TrainResult) -> str:
    """The final table: policy alone, planner always, hybrid."""
    lines = [
        f"run {result.run}: {result.env_steps} env steps",
        f"{'agent':<16} {'return mean':>12} {'std':>8} {'planner share':>14} {'ms/step':>9} "
        f"{'model rows/step':>16} {'faults':>7}",
    ]
    for name, evaluation in result.evaluations.items():
        lines.append(
            f"{name:<16} {evaluation.returns.mean():>12.1f} {evaluation.returns.std():>8.1f} "
            f"{evaluation.planner_share:>13.0%} {evaluation.ms_per_step:>9.1f} "
            f"{evaluation.model_rows_per_step:>16,.0f} {evaluation.faults:>7d}"
        )
    violations = {name: e.violations for name, e in result.evaluations.items() if e.violations is not None}
    if violations:  # trained under --constraint: what each agent broke
        counts = ", ".join(
            f"{name} {steps.mean():.2f} ({(steps > 0).mean():.0%} of episodes)"
            for name, steps in violations.items()
        )
        lines.append(f"under the run's constraints, violating steps per episode: {counts}")
    return "\n".join(lines)


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt(signal.Signals(signum).name)


def parse(argv: Sequence[str] | None) -> TrainConfig:
    """The flags read over the defaults of the ``--env``'s preset (``hybrid.training.presets``): a flag
    given overrides the preset's value. With ``--resume DIR`` the defaults are the settings
    stored in DIR's newest checkpoint instead, so a resume needs no other flag."""
    arguments = list(sys.argv[1:] if argv is None else argv)
    early = argparse.ArgumentParser(add_help=False)
    early.add_argument("--env", default=TrainConfig.env)
    early.add_argument("--preset", default="auto", choices=("auto", "none", *NAMED))
    early.add_argument("--resume", default=None)
    early.add_argument("--trust-env-module", action="store_true")
    known, _ = early.parse_known_args(arguments)
    arguments = [a for a in arguments if a != "--trust-env-module"]
    if known.resume is not None and list_checkpoints(known.resume):
        defaults = stored_config(known.resume, known.trust_env_module)
    else:  # a run to resume that is not there is refused by RunFolder, with the reason
        named = known.preset if known.preset in NAMED else None
        preset = "auto" if named else known.preset
        defaults = with_preset(TrainConfig(env=known.env, preset=preset), named)
    registered = f" Planners: {', '.join(planner_names())}. Gates: {', '.join((*signal_names(), 'random'))}."
    description = __doc__.splitlines()[0] + registered
    shown = defaults if known.resume is not None else dataclasses.replace(defaults, preset=known.preset)
    if "-h" in arguments or "--help" in arguments:  # the flags a user sets; --help-advanced: all
        print(short_help(shown, description))
        sys.exit(0)
    arguments = ["--help" if argument == ADVANCED else argument for argument in arguments]
    config = parse_flags(TrainConfig, arguments, default=shown, description=description)
    return dataclasses.replace(config, preset=defaults.preset)


def main(argv: Sequence[str] | None = None) -> None:
    """Train; on SIGINT or SIGTERM stop with the last finished round saved (exit 130 / 143).

    ``--trust-env-module`` (with ``--resume``) allows a stored env id that names a module.
    """
    importable_from_working_directory()  # --env your_module:YourEnv-v0 from this folder
    try:
        config = parse(argv)
    except HybridError as error:
        sys.exit(f"hybrid-train: {error}")
    print(f"hybrid-train: {describe(config)}", file=sys.stderr)
    run = Path(config.resume or config.out)
    mode: Mode = "resume" if config.resume else "overwrite" if config.overwrite else "new"
    in_main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _interrupt) if in_main_thread else None
    try:
        with RunFolder(run, mode) as folder:
            if config.resume:
                for key, (before, after) in config_changes(stored_config(run, True), config).items():
                    print(
                        f"hybrid-train: resuming with {key} = {after!r} (the run had {before!r})",
                        file=sys.stderr,
                    )
            trainer = Trainer(config, folder=folder)  # a bad env or config fails before any file
            print(
                f"hybrid-train: checkpoints in {run / CHECKPOINTS}; "
                f"TensorBoard: tensorboard --logdir {run / TENSORBOARD}",
                file=sys.stderr,
            )
            result = trainer.train()
            text = report(result)
            print(text)
            try:
                result.save(text)
            except OSError as error:
                raise OutputError(
                    f"the table above is the result; writing it into {run} failed: {error}"
                ) from error
    except HybridError as error:
        sys.exit(f"hybrid-train: {error}")
    except KeyboardInterrupt as interruption:
        received = signal.Signals.__members__.get(str(interruption), signal.SIGINT)
        print(
            f"hybrid-train: interrupted ({received.name}); every finished round is saved: "
            f"hybrid-train --resume {run}",
            file=sys.stderr,
        )
        sys.exit(128 + received.value)
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    main()
