"""What an untrusted record costs to load or refuse: CPU seconds and peak Python memory.

    python -m hybrid.eval.benchmarks.record_bounds --run DIR

The newest checkpoint of ``DIR`` is copied three times into a temporary folder, its record
rewritten (and the manifest re-hashed, as an attacker who can write the folder would): with
the most calibration scores a record may hold (200,000), with 124,000 objects under an unknown
key, and with a list of 5 million zeros (10 MB, under the 16 MB record limit). Each is loaded
with ``HybridAgent.from_checkpoint`` twice: once timed (``time.process_time``), once under
``tracemalloc`` for the peak of Python objects. Prints one line per case (docs/trust.md
quotes them).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import tempfile
import time
import tracemalloc
from collections.abc import Callable, Sequence
from pathlib import Path

from hybrid.agent import HybridAgent
from hybrid.checkpoint import resolve
from hybrid.errors import HybridError
from hybrid.record import MAX_CALIBRATION_SCORES

CASES: dict[str, Callable[[dict], None]] = {
    "200,000 calibration scores": lambda r: r.update(
        calibration_scores=[0.123456789012345] * MAX_CALIBRATION_SCORES
    ),
    "124,000 objects under an unknown key": lambda r: r.update(junk=[{"a": 1}] * 124_000),
    "5 million zeros under an unknown key": lambda r: r.update(junk=[0] * 5_000_000),
}


def tampered_copy(run: Path, folder: Path, change: Callable[[dict], None]) -> tuple[Path, int]:
    """The newest checkpoint of ``run`` copied under ``folder``, its record changed and the
    manifest re-hashed; the run folder and the record's size in bytes."""
    checkpoint = folder / "checkpoints" / "iteration_0001"
    shutil.copytree(resolve(run), checkpoint)
    record = json.loads((checkpoint / "record.json").read_text())
    change(record)
    data = json.dumps(record, separators=(",", ":")).encode()
    (checkpoint / "record.json").write_bytes(data)
    manifest = json.loads((checkpoint / "manifest.json").read_text())
    manifest["files"]["record.json"] = hashlib.sha256(data).hexdigest()
    manifest.get("sizes", {})["record.json"] = len(data)
    (checkpoint / "manifest.json").write_text(json.dumps(manifest))
    return folder, len(data)


def load(folder: Path) -> str:
    """``"loaded"``, or the project error's type that refused it."""
    try:
        HybridAgent.from_checkpoint(folder)
    except HybridError as error:
        return f"refused ({type(error).__name__})"
    return "loaded"


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", required=True, help="a training run (its newest checkpoint is copied)")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as directory:
        for index, (name, change) in enumerate(CASES.items()):
            folder, size = tampered_copy(Path(args.run), Path(directory) / str(index), change)
            start = time.process_time()
            outcome = load(folder)
            seconds = time.process_time() - start
            tracemalloc.start()
            try:
                load(folder)
                _, peak = tracemalloc.get_traced_memory()
            finally:
                tracemalloc.stop()
            print(
                f"{name}: {size / 2**20:.1f} MB record, {outcome} in {seconds:.2f} s CPU, "
                f"peak {peak / 2**20:.0f} MB of Python objects"
            )


if __name__ == "__main__":
    main()
