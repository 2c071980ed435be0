"""On-disk progress of one task's generation, so a killed run resumes where it stopped.

OUT/<suite>/.work/<task name>/ holds
  params.json          what the progress depends on (seed, fast_render); a mismatch starts over
  attempts.jsonl       one line per finished expert attempt, in attempt order
  episode_<k>.npz      the k-th kept episode (arrays only; loaded with allow_pickle=False)
  part_<k>.hdf5        the k-th kept episode rendered, one demo in the final layout
Every file appears whole or not at all (tmp + rename; a torn last jsonl line is dropped).
Expert seeds depend only on (seed, suite, task, attempt index), so a resumed run produces
the same attempts as an uninterrupted one. The folder is removed once the task file exists.
"""
from __future__ import annotations

import io
import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from toolbox.files import atomic_write_bytes

LOW_DIM = ("joint_states", "gripper_states", "ee_states")


@dataclass
class AttemptRecord:
    attempt: int
    init_index: int
    seed: int
    success: bool
    steps: int
    reason: str
    seconds: float
    placement_seed: int | None = None  # a sampled layout (init_index -1) instead of a fixed state
    placement_scale: float = 1.0

    def start(self):
        from sim_client.placements import Start

        if self.placement_seed is None:
            return Start(init_index=self.init_index)
        return Start(placement_seed=self.placement_seed, placement_scale=self.placement_scale)


@dataclass
class SavedEpisode:
    """A kept, replay-verified episode (what the render phase needs)."""

    actions: np.ndarray
    sim_states: np.ndarray
    low_dim: dict
    rewards: np.ndarray
    dones: np.ndarray
    steps: int
    success: bool = True
    reason: str = ""


class TaskWork:
    def __init__(self, out: Path, suite: str, task_name: str, params: dict):
        self.dir = Path(out) / suite / ".work" / task_name
        self.params = params
        stored = self.dir / "params.json"
        if self.dir.exists():
            try:
                same = json.loads(stored.read_text()) == params
            except (OSError, json.JSONDecodeError):
                same = False
            if not same:
                self.clear()
        self.dir.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(stored, json.dumps(params).encode())

    def clear(self) -> None:
        shutil.rmtree(self.dir, ignore_errors=True)

    # -- attempts --------------------------------------------------------------------
    def attempts(self) -> list[AttemptRecord]:
        """Attempts a previous run finished (stops at a torn line or a missing episode)."""
        path = self.dir / "attempts.jsonl"
        records: list[AttemptRecord] = []
        if path.exists():
            kept = 0
            for line in path.read_text().splitlines():
                try:
                    rec = AttemptRecord(**json.loads(line))
                except (json.JSONDecodeError, TypeError):
                    break
                if rec.attempt != len(records) or (rec.success and not self.episode_path(kept).exists()):
                    break
                kept += rec.success
                records.append(rec)
            atomic_write_bytes(path, "".join(json.dumps(r.__dict__) + "\n" for r in records).encode())
        return records

    def log_attempt(self, record: AttemptRecord) -> None:
        with open(self.dir / "attempts.jsonl", "a") as f:
            f.write(json.dumps(record.__dict__) + "\n")
            f.flush()
            os.fsync(f.fileno())

    # -- kept episodes ---------------------------------------------------------------
    def episode_path(self, k: int) -> Path:
        return self.dir / f"episode_{k:03d}.npz"

    def save_episode(self, k: int, ep) -> None:
        buf = io.BytesIO()
        np.savez(buf, actions=np.asarray(ep.actions), sim_states=np.asarray(ep.sim_states),
                 rewards=np.asarray(ep.rewards), dones=np.asarray(ep.dones),
                 **{k2: np.asarray(ep.low_dim[k2]) for k2 in LOW_DIM})
        atomic_write_bytes(self.episode_path(k), buf.getvalue())

    def load_episode(self, k: int) -> SavedEpisode:
        with np.load(self.episode_path(k), allow_pickle=False) as z:
            return SavedEpisode(actions=z["actions"], sim_states=z["sim_states"],
                                low_dim={key: z[key] for key in LOW_DIM}, rewards=z["rewards"],
                                dones=z["dones"], steps=int(z["actions"].shape[0]))

    # -- rendered parts --------------------------------------------------------------
    def part_path(self, k: int) -> Path:
        return self.dir / f"part_{k:03d}.hdf5"



