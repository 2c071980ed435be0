"""results.json, the markdown table (like the paper's table 2) and the plots
(success over training like figures 4-5 with episode counts and Wilson 95% intervals, the
stage x suite success heatmap, train/validation loss like figure 6; trainer.report_plots)."""
from __future__ import annotations

from pathlib import Path

from trainer import artefacts as art
from trainer.methods import parse_method
from trainer.metrics import markdown_table, summary
from trainer.report_plots import plot_losses, plot_success, plot_success_matrix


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


def _counts(rec: dict | None) -> list[int] | None:
    return [int(rec["successes"]), int(rec["episodes"])] if rec and rec.get("episodes") else None


def evaluation_counts(hist: list[dict], suites: list[str], packnet: bool = False) -> tuple[list, list]:
    """[successes, episodes] (None where unknown) of each point of `curves` and each cell of
    `success`, from the evaluation records the progress keeps."""
    curve_counts, matrix = [], []
    for k, st in enumerate(hist):
        own = [r for r in st.get("evals", []) if r["suite"] == suites[k]]
        back = [r for r in st.get("evals", []) if r["suite"] != suites[k]][:k]
        curve_counts.append([_counts(r) for r in own[: len(st.get("curve", []))]])
        kept = own[len(st.get("curve", [])) - 1] if packnet and own else _kept_record(st, suites[k])
        matrix.append([_counts(r) for r in back] + [None] * (k - len(back)) + [_counts(kept)])
    return curve_counts, matrix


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
    keeps_last = parse_method(prog["method"]).keeps_last if prog.get("method") else False
    rows, curves = [], []
    for h in hist:
        kept = h["curve"][-1] if keeps_last else h["best"]
        rows.append(list(h["backward"]) + [kept])
        curves.append(h["curve"])
    out = {"stages_done": len(hist),
           "success": [r + [None] * (n_suites - len(r)) for r in rows],
           "curves": curves, "eval_epochs": [h["eval_epochs"] for h in hist],
           "train_loss": [h["train_loss"] for h in hist], "val_loss": [h["val_loss"] for h in hist],
           "replay_checks": replay_checks(hist, prog.get("suites", [])), "episode_counts": episode_counts(hist)}
    if prog.get("recipe"):            # what its stages were trained with (progress written since it was kept)
        out["recipe"] = prog["recipe"]
    if len(prog.get("suites", [])) >= len(hist):
        curve_counts, matrix = evaluation_counts(hist, prog["suites"], keeps_last)
        out["curve_counts"] = curve_counts
        out["success_counts"] = [r + [None] * (n_suites - len(r)) for r in matrix]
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
    plot_success_matrix(out_dir / "success_matrix.png", suites, results["methods"])
    plot_losses(out_dir / "loss.png", suites, results["methods"])
    return results
