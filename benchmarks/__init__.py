"""Benchmarks of cdpm-env (run as ``python -m benchmarks.<name>``)."""
