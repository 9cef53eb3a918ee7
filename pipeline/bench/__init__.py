"""Benchmarks: speed and memory ratios measured in one run."""
