"""Benchmarks that `fencekit bench` runs; each module has `run(...) -> dict`."""
