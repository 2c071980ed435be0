"""Forward and backward transfer over a curriculum of suites (paper section 5.2).

Inputs, per method:
  curves[k]     success rates on suite k at each evaluation while adapting to suite k
  success[k][i] success on suite i (i <= k) of the model kept for stage k (the best
                evaluation of stage k); success[k][k] is that best value itself.

FWT_k = F_k = max(curves[k])            (best success on suite k while adapting to it)
BWT_k = 1/(k-1) * sum_{i<k} (S_i - F_i) with S_i = success[k][i]; undefined for k = 0.
Higher is better for both; BWT = 0 means no forgetting.
"""
from __future__ import annotations

import math


def fwt(curves: list[list[float]]) -> list[float]:
    out = []
    for k, curve in enumerate(curves):
        if not curve:
            raise ValueError(f"stage {k} has no evaluations: FWT needs at least one")
        out.append(max(curve))
    return out


def bwt(success: list[list[float]], forward: list[float]) -> list[float | None]:
    """Per stage; None for the first stage (nothing earlier to forget)."""
    out: list[float | None] = []
    for k, row in enumerate(success):
        if k == 0:
            out.append(None)
            continue
        if len(row) < k:
            raise ValueError(f"stage {k} has {len(row)} earlier-suite results, needs {k}")
        out.append(sum(row[i] - forward[i] for i in range(k)) / k)
    return out


def mean_defined(values: list[float | None]) -> float | None:
    vals = [v for v in values if v is not None and not math.isnan(v)]
    return sum(vals) / len(vals) if vals else None


def summary(curves: list[list[float]], success: list[list[float]]) -> dict:
    forward = fwt(curves)
    backward = bwt(success, forward)
    return {"fwt": forward, "bwt": backward,
            "fwt_mean": mean_defined(forward), "bwt_mean": mean_defined(backward)}


def markdown_table(suites: list[str], methods: dict[str, dict]) -> str:
    """Like the paper's table 2: one row per method, FWT and BWT per suite plus the mean."""
    head = "| method | " + " | ".join(f"{s} FWT | {s} BWT" for s in suites) + " | mean FWT | mean BWT |"
    sep = "|---|" + "---|---|" * len(suites) + "---|---|"
    rows = [head, sep]
    fmt = lambda v: "-" if v is None else f"{v:.2f}"  # noqa: E731
    for name, m in methods.items():
        cells = []
        for k in range(len(suites)):
            f = m["fwt"][k] if k < len(m["fwt"]) else None
            b = m["bwt"][k] if k < len(m["bwt"]) else None
            cells += [fmt(f), fmt(b)]
        rows.append(f"| {name} | " + " | ".join(cells)
                    + f" | {fmt(mean_defined(m['fwt']))} | {fmt(mean_defined(m['bwt']))} |")
    return "\n".join(rows) + "\n"
