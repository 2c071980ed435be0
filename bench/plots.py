"""Pictures of the benchmarks' figures (matplotlib, written off-screen)."""
from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from toolbox.percentile import p50_p99, percentile


def latency_histogram(path: str | Path, latencies_ms: list[float], what: str) -> None:
    """Histogram of per-action latencies with p50 and p99 marked; the title says what was
    measured (`what`), when, and the machine's load."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    values = np.asarray(latencies_ms, dtype=np.float64)
    if values.size == 0:
        raise ValueError("no latencies to plot")
    p50, p99 = p50_p99(values)
    fig, ax = plt.subplots(figsize=(8, 4))
    hi = max(percentile(values, 99.9), p99) * 1.1
    ax.hist(np.clip(values, 0, hi), bins=60, range=(0, hi), color="#4c72b0")
    for q, v, style in (("p50", p50, "-"), ("p99", p99, "--")):
        ax.axvline(v, color="black", ls=style, lw=1)
        ax.text(v, 1.0, f" {q} {v:.2f} ms", transform=ax.get_xaxis_transform(), va="top", fontsize=8)
    when = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    clipped = " (longer ones in the last bar)" if values.max() > hi else ""
    ax.set_title(f"{what}\n{values.size} requests (lines: p50/p99 of all of them), max {values.max():.1f} ms"
                 f"{clipped}, {when}, load {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores", fontsize=9)
    ax.set_xlabel("client latency per action (ms): request sent to action received")
    ax.set_ylabel("requests")
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def capacity_plot(path: str | Path, result: dict) -> None:
    """p99 latency against robot count (tail-bench serve --capacity), the 50 ms bound and
    robots_at_rate marked; levels that broke the rule drawn hollow."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = sorted((int(n), r) for n, r in result["levels"].items())
    if not rows:
        raise ValueError("no levels to plot")
    fig, ax = plt.subplots(figsize=(8, 4))
    xs = [n for n, _ in rows]
    ax.plot(xs, [r["p99_ms"] for _, r in rows], color="#4c72b0", lw=1)
    for n, r in rows:
        ax.scatter([n], [r["p99_ms"]], s=30, color="#4c72b0", facecolors="#4c72b0" if r["held"] else "none", zorder=3)
    bound = float(result["rule"]["p99_ms"].split()[-1])
    ax.axhline(bound, color="black", ls="--", lw=1)
    ax.text(xs[0], bound, f" p99 bound {bound:g} ms", va="bottom", fontsize=8)
    if result.get("robots_at_rate"):
        ax.axvline(result["robots_at_rate"], color="#55a868", lw=1)
        ax.text(result["robots_at_rate"], 0.98, f" robots_at_rate {result['robots_at_rate']}",
                transform=ax.get_xaxis_transform(), va="top", fontsize=8)
    ax.set_yscale("log")
    ax.set_xlabel(f"robots, each stepping at {result['rate_hz']:g} Hz (open loop)")
    ax.set_ylabel("p99 per reply (ms, from when due)")
    when = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    ax.set_title(f"tail-serve capacity, {result['preset']} preset, {result['dtype']}, {result['adapters']} adapters "
                 f"(Zipf {result['zipf_s']:g}); hollow: broke p99/failed/on-time\n{when}, load "
                 f"{result.get('load_avg_after', float('nan'))} on {result['cpu_count']} cores", fontsize=9)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
