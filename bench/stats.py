"""Timing statistics for benchmarks: medians and tails, never a single number."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np


def summarize_ns(samples_ns: list[int] | np.ndarray) -> dict[str, float]:
    """Median, p90, p99, min and max in microseconds of nanosecond samples."""
    a = np.asarray(samples_ns, dtype=float) / 1e3
    return {
        "n": int(a.size),
        "median_us": float(np.median(a)),
        "p90_us": float(np.percentile(a, 90)),
        "p99_us": float(np.percentile(a, 99)),
        "min_us": float(a.min()),
        "max_us": float(a.max()),
    }


def time_calls(fn: Callable[[int], Any], n: int, warmup: int = 50) -> dict[str, float]:
    """Time ``fn(i)`` for i in range(n) one call at a time (after ``warmup`` calls)."""
    for i in range(warmup):
        fn(i)
    samples = np.empty(n, dtype=np.int64)
    clock = time.perf_counter_ns
    for i in range(n):
        t0 = clock()
        fn(i)
        samples[i] = clock() - t0
    return summarize_ns(samples)


def fmt(name: str, s: dict[str, float]) -> str:
    return (
        f"{name:<50} median {s['median_us']:9.2f} us   p99 {s['p99_us']:9.2f} us   "
        f"(min {s['min_us']:.2f} - max {s['max_us']:.1f}, n={s['n']})"
    )
