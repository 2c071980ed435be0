"""Writing and reading what training produces: adapter files, whole-model checkpoints,
method state (EWC Fisher/anchor, PackNet owners) and resume state. safetensors + JSON only.
"""
from __future__ import annotations

import json
from pathlib import Path

import torch
import torch.nn as nn

from adapters.file import SUFFIX as ADAPTER_SUFFIX, save_adapter
from policy.checkpoint import save_base
from toolbox.files import atomic_write_text
from toolbox.safetensors_io import FileFormatError, read_file, save_file
from trainer.data import TaskDemos


class StateError(RuntimeError):
    """A state file that cannot be used to resume (one-line message)."""


def task_list(tasks: list[TaskDemos]) -> list[dict]:
    return [{"name": t.name, "instruction": t.instruction} for t in tasks]


def write_artefact(path: Path, model: nn.Module, learner, base_fingerprint: str, suite: str,
                   tasks: list[TaskDemos], training: dict, metrics: dict, adapter_id: str | None = None) -> Path:
    """Adapter methods: an adapter file (`adapter_id`: the name it is kept under, when that
    is not `path`'s); whole-model baselines: a base-format checkpoint."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if learner.aset is not None:
        save_adapter(path, learner.aset, base_fingerprint, adapter_id=adapter_id, suite=suite,
                     tasks=task_list(tasks), training=training, metrics=metrics)
    else:
        save_base(path, model, extra_meta={"method": learner.method.name, "suite": suite, "tasks": task_list(tasks),
                                           "trained_from": base_fingerprint, "training": training,
                                           "metrics": metrics})
    return path


def artefact_metrics(path: Path) -> dict:
    """The final metrics an adapter file or checkpoint written by `write_artefact` carries."""
    return read_file(Path(path))[1].get("metrics", {})


def write_json(path: Path, obj) -> None:
    """Atomic JSON write (tmp + rename)."""
    atomic_write_text(path, json.dumps(obj, indent=1, sort_keys=True))


def read_json(path: Path) -> dict:
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError) as exc:
        raise StateError(f"{path}: cannot read ({exc})") from None


def save_tensors(path: Path, tensors: dict[str, torch.Tensor], meta: dict) -> None:
    save_file(Path(path), {k: v.detach().cpu().contiguous() for k, v in tensors.items()}, meta)


def load_tensors(path: Path) -> tuple[dict[str, torch.Tensor], dict]:
    try:
        return read_file(Path(path))
    except FileFormatError as exc:
        raise StateError(str(exc)) from None


def method_state_path(artefact: Path) -> Path:
    """EWC/PackNet state beside a checkpoint; the suffix keeps adapter-folder watchers away."""
    artefact = Path(artefact)
    return artefact.with_name(artefact.name.removesuffix(ADAPTER_SUFFIX) + ".method-state")
