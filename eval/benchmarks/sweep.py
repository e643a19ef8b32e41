"""Wall time of one gate sweep on 1 worker and on 2, in the same run: the process pool's speed-up.

    python -m hybrid.eval.benchmarks.sweep --run DIR [--rates 0.1 0.3] [--seeds 0 1] [--episodes 1]

Both sweeps evaluate the same cells with the same seeds (the rows are checked equal, timing
columns aside). Target: 2 workers take at most 0.6x the time of 1.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence

from hybrid.eval.sweep import TIMING_COLUMNS, SweepConfig, same_rows, sweep


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", required=True, help="a hybrid-train run directory")
    parser.add_argument("--rates", type=float, nargs="+", default=[0.1, 0.3])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--episodes", type=int, default=1)
    args = parser.parse_args(argv)
    walls, results = {}, {}
    for workers in (1, 2):
        config = SweepConfig(
            rates=tuple(args.rates),
            seeds=tuple(args.seeds),
            episodes=args.episodes,
            calibration_episodes=1,
            workers=workers,
        )
        start = time.perf_counter()
        results[workers] = sweep(args.run, config, show_progress=False)
        walls[workers] = time.perf_counter() - start
    same = all(same_rows(a, b, TIMING_COLUMNS) for a, b in zip(results[1], results[2], strict=True))
    cells = len(results[1])
    print(
        f"{cells} cells: 1 worker {walls[1]:.1f} s, 2 workers {walls[2]:.1f} s, "
        f"ratio {walls[2] / walls[1]:.2f} (target <= 0.6); identical rows: {same}"
    )


if __name__ == "__main__":
    main()
