"""Benchmarks that print ratios against a baseline measured in the same run, or machine-
independent counts (model rows); each module is ``python -m hybrid.eval.benchmarks.NAME``."""
