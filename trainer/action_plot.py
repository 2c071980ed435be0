"""What the policy does along a demonstration: predicted vs demonstrated actions, per step.

Teacher-forced, as tail-serve would act at each step of the recorded episode (its true
observations, the 8-step window behind each step): one PNG per action group
(translation x/y/z, rotation, gripper), and the per-dimension mean |error| as JSON.

  tail-train plot-actions --base B [--adapter A] --demos FILE --demo 45 --out DIR
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

GROUPS = {"translation": (0, 1, 2), "rotation": (3, 4, 5), "gripper": (6,)}
NAMES = ("x", "y", "z", "roll", "pitch", "yaw", "gripper")


def predicted_actions(model, adapter, demos_file: Path, demo: int) -> tuple[np.ndarray, np.ndarray, str]:
    """-> (predicted (T, 7), demonstrated (T, 7), instruction) for demo number `demo`."""
    from policy.gmm import gmm_mode_mean
    from trainer.data import DataConfig, DataError, SegmentDataset, collate, load_task
    from trainer.loop import TokenTable, to_model_batch

    cfg = DataConfig(train_demos=10**6, val_demos=0)
    task = load_task(demos_file, cfg)
    key = f"demo_{demo}"
    if key not in task.demo_keys:
        raise DataError(f"{demos_file}: no data/{key}")
    position = task.demo_keys.index(key)
    task.split = {"train": [position]}
    data = SegmentDataset([task], "train", cfg)
    tokens = TokenTable(model, [task.instruction], torch.device("cpu"))
    out = []
    model.eval()
    with torch.no_grad():
        for i in range(len(data)):
            batch = to_model_batch(collate([data[i]]), model, tokens, torch.device("cpu"), None, None)
            act = gmm_mode_mean(model(batch, adapter=adapter))[0]
            out.append(act[batch["mask"][0]].numpy())
    return np.concatenate(out), task.actions[position], task.instruction


def plot_actions(predicted: np.ndarray, expert: np.ndarray, title: str, out_dir: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    steps = np.arange(len(expert))
    for group, dims in GROUPS.items():
        fig, axes = plt.subplots(len(dims), 1, figsize=(9, 2.2 * len(dims) + 0.6), sharex=True, squeeze=False)
        for ax, d in zip(axes[:, 0], dims):
            err = np.abs(predicted[:, d] - expert[:, d]).mean()
            ax.plot(steps, expert[:, d], color="black", lw=1.5, label="demonstrated")
            ax.plot(steps, predicted[:, d], color="tab:orange", lw=1.2, label="policy (teacher-forced)")
            ax.set_ylabel(NAMES[d])
            ax.set_title(f"{NAMES[d]}: mean |error| {err:.3f}", fontsize=9, loc="left")
            ax.grid(alpha=0.3)
        axes[0, 0].legend(loc="upper right", fontsize=8)
        axes[-1, 0].set_xlabel("step")
        fig.suptitle(f"{title} — {group}", fontsize=10)
        fig.tight_layout()
        path = out_dir / f"actions_{group}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


def run_plot_actions(base: Path, adapter_path: Path | None, demos_file: Path, demo: int, out_dir: Path) -> dict:
    from adapters.file import load_adapter
    from adapters.weights import AdapterWeights
    from policy.checkpoint import load_base

    model, fp = load_base(base)
    adapter = None
    if adapter_path is not None:
        tensors, _ = load_adapter(adapter_path, base_fingerprint=fp, policy_cfg=model.cfg)
        adapter = AdapterWeights.from_tensors(tensors)
    predicted, expert, instruction = predicted_actions(model, adapter, demos_file, demo)
    label = adapter_path.stem if adapter_path else "base"
    paths = plot_actions(predicted, expert, f"{label} on '{instruction}', demo {demo}", out_dir)
    error = np.abs(predicted - expert).mean(0)
    result = {"demos": str(demos_file), "demo": demo, "steps": int(len(expert)), "policy": label,
              "mean_abs_error": {n: round(float(e), 4) for n, e in zip(NAMES, error)},
              "plots": [str(p) for p in paths]}
    (out_dir / "actions.json").write_text(json.dumps(result, indent=2) + "\n")
    return result
