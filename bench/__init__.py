"""Benchmarks: each prints its figures (median, p99, min-max) and returns them for JSON output."""
