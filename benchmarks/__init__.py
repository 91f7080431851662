"""Benchmarks: `python -m benchmarks [--quick] [NAME ...]` prints every table in one run."""
