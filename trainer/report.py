"""results.json, the markdown table (like the paper's table 2) and the plots
(success over training like figures 4-5, train/validation loss like figure 6)."""
from __future__ import annotations

from pathlib import Path

from trainer import artefacts as art
from trainer.metrics import markdown_table, summary


def _save_epoch_plot(fig, ax, path, ylabel: str) -> None:
    """The shared x axis (epochs over all stages), legend and file of the training plots."""
    import matplotlib.pyplot as plt

    ax.set_xlabel("epoch (cumulative over stages)")
    ax.set_ylabel(ylabel)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _kept_record(stage: dict, suite: str) -> dict | None:
    """The evaluation record that chose the stage's kept model (its best epoch's)."""
    own = [r for r in stage.get("evals", []) if r["suite"] == suite][: len(stage.get("eval_epochs", []))]
    epochs = stage.get("eval_epochs", [])
    if stage.get("best_epoch") in epochs and len(own) == len(epochs):
        return own[epochs.index(stage["best_epoch"])]
    return None


def replay_checks(hist: list[dict], suites: list[str]) -> list[dict]:
    """Per backward evaluation: did it repeat, action for action, the episodes of the
    evaluation that kept suite i's model? For TAIL (suite i's own, untouched adapter file)
    it must, and then BWT = 0 is measured, not assumed; for FFT it shows what changed."""
    out = []
    for k, st in enumerate(hist):
        back = [r for r in st.get("evals", []) if r["suite"] != suites[k]]
        for i, rec in enumerate(back[:k]):
            kept = _kept_record(hist[i], suites[i])
            same = kept is not None and kept.get("actions_sha256") == rec.get("actions_sha256")
            out.append({"stage": suites[k], "suite": suites[i], "artefact": rec.get("artefact"),
                        "successes": rec.get("successes"), "episodes": rec.get("episodes"),
                        "kept_successes": kept.get("successes") if kept else None,
                        "identical_actions": same})
    return out


def episode_counts(hist: list[dict]) -> dict:
    """Evaluation episodes run and won over the whole curriculum (every evaluation)."""
    recs = [r for st in hist for r in st.get("evals", [])]
    return {"evaluations": len(recs), "episodes": sum(r["episodes"] for r in recs),
            "successes": sum(r["successes"] for r in recs)}


def method_results(prog: dict, n_suites: int) -> dict:
    """One method's FWT/BWT and its stage x suite success matrix (finished stages only).

    Row k: the kept model of stage k on suites 0..k (None beyond). The kept model is the
    best evaluation of the stage (PackNet: the pruned and fine-tuned model, its last one).
    Without simulation (success None) FWT/BWT are None.
    """
    hist = prog.get("history", [])
    rows, curves = [], []
    for h in hist:
        kept = h["curve"][-1] if prog.get("method") == "packnet" else h["best"]
        rows.append(list(h["backward"]) + [kept])
        curves.append(h["curve"])
    out = {"stages_done": len(hist),
           "success": [r + [None] * (n_suites - len(r)) for r in rows],
           "curves": curves, "eval_epochs": [h["eval_epochs"] for h in hist],
           "train_loss": [h["train_loss"] for h in hist], "val_loss": [h["val_loss"] for h in hist],
           "replay_checks": replay_checks(hist, prog.get("suites", [])), "episode_counts": episode_counts(hist)}
    measured = all(v is not None for r in rows for v in r) and all(v is not None for c in curves for v in c)
    if hist and measured:
        out.update(summary(curves, rows))
    else:
        out.update({"fwt": [None] * len(hist), "bwt": [None] * len(hist), "fwt_mean": None, "bwt_mean": None})
    return out


def write_reports(out_dir: Path, suites: list[str], progress: dict[str, dict], config: dict) -> dict:
    out_dir = Path(out_dir)
    results = {"suites": suites, "methods": {m: method_results(p, len(suites)) for m, p in progress.items()},
               "config": config}
    art.write_json(out_dir / "results.json", results)
    table = markdown_table(suites, {m: r for m, r in results["methods"].items()})
    lines = ["# Continual adaptation: forward and backward transfer", "",
             f"Suites in order: {', '.join(suites)}. FWT_k = best success on suite k while adapting to it; "
             "BWT_k = mean over earlier suites i of (S_i - F_i) with the model kept for stage k.", "", table, "",
             "## Success matrix (row: model kept after stage; column: suite)", ""]
    for m, r in results["methods"].items():
        lines.append(f"**{m}**\n")
        lines.append("| stage | " + " | ".join(suites) + " |")
        lines.append("|---|" + "---|" * len(suites))
        for k, row in enumerate(r["success"]):
            lines.append(f"| {suites[k]} | " + " | ".join("-" if v is None else f"{v:.2f}" for v in row) + " |")
        lines.append("")
        c = r["episode_counts"]
        lines.append(f"Evaluation episodes won over the curriculum: {c['successes']} of {c['episodes']} "
                     f"({c['evaluations']} evaluations).")
        for chk in r["replay_checks"]:
            lines.append(f"- after {chk['stage']}, {chk['suite']} re-evaluated with {chk['artefact']}: "
                         f"{chk['successes']}/{chk['episodes']} (kept: {chk['kept_successes']}/{chk['episodes']}); "
                         f"actions {'identical to' if chk['identical_actions'] else 'differ from'} the kept evaluation's")
        lines.append("")
    (out_dir / "table.md").write_text("\n".join(lines))
    plot_success(out_dir / "success.png", suites, results["methods"])
    plot_losses(out_dir / "loss.png", suites, results["methods"])
    return results


def _stage_offsets(methods: dict, suites: list[str]) -> list[int]:
    lengths = [0] * len(suites)
    for r in methods.values():
        for k, tl in enumerate(r["train_loss"]):
            lengths[k] = max(lengths[k], len(tl))
    offsets, acc = [], 0
    for n in lengths:
        offsets.append(acc)
        acc += n
    return offsets


def plot_success(path: Path, suites: list[str], methods: dict) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4))
    offsets = _stage_offsets(methods, suites)
    for m, r in methods.items():
        xs, ys = [], []
        for k, (curve, epochs) in enumerate(zip(r["curves"], r["eval_epochs"])):
            for c, e in zip(curve, epochs):
                if c is not None:
                    xs.append(offsets[k] + e)
                    ys.append(c)
        if xs:
            ax.plot(xs, ys, marker="o", label=m)
    for k, s in enumerate(suites):
        ax.axvline(offsets[k], color="grey", lw=0.5)
        ax.text(offsets[k], 1.02, s, fontsize=8)
    ax.set_ylim(0, 1.08)
    _save_epoch_plot(fig, ax, path, "success rate on the current suite")


def plot_losses(path: Path, suites: list[str], methods: dict) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4))
    offsets = _stage_offsets(methods, suites)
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
    for k in range(len(suites)):
        ax.axvline(offsets[k], color="grey", lw=0.5)
    _save_epoch_plot(fig, ax, path, "GMM negative log-likelihood")
