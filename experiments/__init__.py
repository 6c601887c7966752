"""Benchmark suite: ``python -m experiments.compare``."""
