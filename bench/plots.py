"""Pictures of the benchmarks' figures (matplotlib, written off-screen)."""
from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np


def latency_histogram(path: str | Path, latencies_ms: list[float], what: str) -> None:
    """Histogram of per-action latencies with p50 and p99 marked; the title says what was
    measured (`what`), when, and the machine's load."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    values = np.asarray(latencies_ms, dtype=np.float64)
    if values.size == 0:
        raise ValueError("no latencies to plot")
    p50, p99 = np.percentile(values, [50, 99])
    fig, ax = plt.subplots(figsize=(8, 4))
    hi = max(float(np.percentile(values, 99.9)), p99) * 1.1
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
