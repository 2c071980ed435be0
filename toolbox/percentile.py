"""Percentiles, the one definition every latency figure of TAIL uses (tail-serve's metrics
and summary lines, tail-sim's episode and run latencies, the benchmarks).

Nearest rank: the p-th percentile of n values is the smallest of them with at least p% of
the values at or below it, the ceil(p * n / 100)-th in sorted order. It is always a value
that was measured: the p99 of 100 requests is the second slowest, not a blend of two.
"""
from __future__ import annotations

import math
from typing import Iterable


def percentile(values: Iterable[float], p: float, digits: int | None = None) -> float | None:
    """The nearest-rank p-th percentile (0 <= p <= 100) of `values`, rounded to `digits`
    when given; None when there are no values."""
    if not 0 <= p <= 100:
        raise ValueError(f"a percentile is between 0 and 100, got {p}")
    ordered = sorted(values)
    if not ordered:
        return None
    rank = max(1, math.ceil(round(p * len(ordered) / 100, 9)))  # the rounding drops float noise (0.29 * 100)
    value = ordered[rank - 1]
    value = value.item() if hasattr(value, "item") else value  # a numpy scalar as a Python number (JSON)
    return value if digits is None else round(value, digits)


def p50_p99(values: Iterable[float], digits: int | None = None) -> tuple[float | None, float | None]:
    """(p50, p99) of `values` (percentile's definition); (None, None) when there are none."""
    values = list(values)
    return percentile(values, 50, digits), percentile(values, 99, digits)
