"""Success rates with their uncertainty: every rate TAIL prints or stores carries its episode
count and a Wilson 95% interval (a few dozen episodes leave wide intervals; two rates whose
intervals overlap are not called different)."""
from __future__ import annotations

import math

Z95 = 1.959964


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float] | None:
    """(low, high) of the Wilson score interval for successes / n; None for n = 0."""
    if n <= 0:
        return None
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def rate_record(successes: int, n: int) -> dict:
    """{"successes", "episodes", "rate", "ci95"} for JSON results."""
    ci = wilson_interval(successes, n)
    return {"successes": int(successes), "episodes": int(n), "rate": round(successes / n, 4) if n else None,
            "ci95": None if ci is None else [round(ci[0], 4), round(ci[1], 4)]}


def format_rate(successes: int, n: int) -> str:
    """'14/20 = 70% [48-85%]' (Wilson 95%)."""
    ci = wilson_interval(successes, n)
    if ci is None:
        return "0/0 = -"
    return f"{successes}/{n} = {100 * successes / n:.0f}% [{100 * ci[0]:.0f}-{100 * ci[1]:.0f}%]"
