"""``hybrid.eval``: ``hybrid-eval`` (the gate sweep, the oracle, the change-point study), the
demo, and the benchmarks under ``hybrid.eval.benchmarks``."""
