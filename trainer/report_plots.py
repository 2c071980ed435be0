"""The plots of `tail-train continual`: success while adapting (with episode counts and Wilson
95% intervals), the stage x suite success heatmap (the paper's view of continual learning),
and the train/validation loss, each with its stage names and a title that says what it shows."""
from __future__ import annotations

from pathlib import Path

from sim_client.stats import wilson_interval


def wilson(successes: int, episodes: int) -> tuple[float, float]:
    """Wilson 95% interval of a success rate (sim_client.stats); (0, 1) for no episodes."""
    return wilson_interval(successes, episodes) or (0.0, 1.0)


def _pyplot():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def stage_offsets(methods: dict, suites: list[str]) -> list[int]:
    """Cumulative epoch at which each stage starts (the longest method's stages)."""
    lengths = [0] * len(suites)
    for r in methods.values():
        for k, tl in enumerate(r["train_loss"]):
            lengths[k] = max(lengths[k], len(tl))
    offsets, acc = [], 0
    for n in lengths:
        offsets.append(acc)
        acc += n
    return offsets


def _stages(ax, offsets: list[int], suites: list[str], end: float) -> None:
    """Shade every other stage and name each one above the plot."""
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    # stage k holds epochs offsets[k] + 1 .. offsets[k + 1]
    bounds = [o + 0.5 for o in offsets] + [max(end, offsets[-1] + 1.5 if offsets else 1.5)]
    for k, s in enumerate(suites):
        lo, hi = bounds[k], max(bounds[k + 1], bounds[k] + 1)
        if k % 2:
            ax.axvspan(lo, hi, color="0.93", zorder=0)
        ax.text((lo + hi) / 2, 1.0, f"stage {k + 1}: {s}", transform=ax.get_xaxis_transform(),
                ha="center", va="bottom", fontsize=8)
    if suites:  # every stage on the axis, also where only its last epoch has a point
        ax.set_xlim(bounds[0], max(bounds[len(suites)], bounds[len(suites) - 1] + 1))


def _save(fig, ax, path: Path, title: str, ylabel: str) -> None:
    plt = _pyplot()
    ax.set_title(title, fontsize=10, pad=16)
    ax.set_xlabel("epoch (cumulative over stages)")
    ax.set_ylabel(ylabel)
    ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_success(path: Path, suites: list[str], methods: dict) -> None:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(9, 4.5))
    offsets = stage_offsets(methods, suites)
    end, shift = 0.0, 0.12  # methods side by side, so equal points stay visible
    for j, (m, r) in enumerate(methods.items()):
        color, dx = f"C{j}", (j - (len(methods) - 1) / 2) * shift
        all_counts = r.get("curve_counts") or [[]] * len(r["curves"])
        for k, (curve, epochs) in enumerate(zip(r["curves"], r["eval_epochs"])):
            points = [(offsets[k] + e + dx, c, all_counts[k][i] if i < len(all_counts[k]) else None)
                      for i, (c, e) in enumerate(zip(curve, epochs)) if c is not None]
            if not points:
                continue
            xs, ys = [x for x, _, _ in points], [y for _, y, _ in points]
            bounds = [wilson(*sn) if sn else (y, y) for _, y, sn in points]
            ax.errorbar(xs, ys, yerr=[[y - a for y, (a, _) in zip(ys, bounds)], [b - y for y, (_, b) in zip(ys, bounds)]],
                        marker="o", capsize=3, color=color, label=m if k == 0 else None)
            for x, y, sn in points:  # one line per stage: stages are different suites
                if sn:
                    ax.annotate(f"{sn[0]}/{sn[1]}", (x, y), textcoords="offset points", xytext=(4, 4 + 8 * j),
                                fontsize=7, color=color)
            end = max(end, max(xs))
    _stages(ax, offsets, suites, end + 0.5)
    ax.set_ylim(-0.02, 1.02)
    _save(fig, ax, path, "Success on the suite being learned (labels: successes/episodes; bars: Wilson 95%)",
          "success rate")


def plot_success_matrix(path: Path, suites: list[str], methods: dict) -> None:
    """One heatmap per method: row = model kept after stage k, column = suite, cell = success."""
    plt = _pyplot()
    n = max(1, len(methods))
    fig, axes = plt.subplots(1, n, figsize=(1.2 + 1.1 * len(suites) * n + 0.6 * n, 1.4 + 0.6 * len(suites)),
                             squeeze=False)
    for ax, (m, r) in zip(axes[0], methods.items()):
        rows = [row + [None] * (len(suites) - len(row)) for row in r["success"]]
        rows += [[None] * len(suites)] * (len(suites) - len(rows))
        values = [[float("nan") if v is None else v for v in row] for row in rows]
        image = ax.imshow(values, vmin=0, vmax=1, cmap="viridis")
        counts = r.get("success_counts") or []
        for k, row in enumerate(rows):
            for i, v in enumerate(row):
                if v is None:
                    continue
                sn = counts[k][i] if k < len(counts) and i < len(counts[k]) else None
                text = f"{v:.2f}" + (f"\n{sn[0]}/{sn[1]}" if sn else "")
                ax.text(i, k, text, ha="center", va="center", fontsize=7, color="white" if v < 0.6 else "black")
        ax.set_xticks(range(len(suites)), suites, rotation=30, ha="right", fontsize=8)
        ax.set_yticks(range(len(suites)), [f"after {s}" for s in suites] if ax is axes[0][0] else [], fontsize=8)
        ax.set_title(m, fontsize=9)
    fig.colorbar(image, ax=axes[0].tolist(), fraction=0.04, label="success rate")
    fig.suptitle("Success on each suite (column) of the model kept after each stage (row)", fontsize=10, y=1.06)
    fig.savefig(path, dpi=100, bbox_inches="tight")
    plt.close(fig)


def plot_losses(path: Path, suites: list[str], methods: dict) -> None:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(9, 4.5))
    offsets = stage_offsets(methods, suites)
    end = 0.0
    for m, r in methods.items():
        for kind, style in (("train_loss", "-"), ("val_loss", "--")):
            xs, ys = [], []
            for k, losses in enumerate(r[kind]):
                for e, v in enumerate(losses):
                    if v is not None:
                        xs.append(offsets[k] + e + 1)
                        ys.append(v)
            if xs:
                ax.plot(xs, ys, style, label=f"{m} {kind.split('_')[0]}")
                end = max(end, max(xs))
    _stages(ax, offsets, suites, end + 0.5)
    ax.text(0.01, 0.02, "GMM loss = negative log-likelihood of the demonstrated actions: lower is better, and it "
                        "goes below 0 on near-constant action dimensions,\nso it says little about closed-loop "
                        "success (see success.png)", transform=ax.transAxes, fontsize=7, va="bottom")
    _save(fig, ax, path, "Training (solid) and validation (dashed) loss per epoch",
          "GMM negative log-likelihood")
