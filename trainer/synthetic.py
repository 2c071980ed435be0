"""Tiny LIBERO-layout demonstration files for tests, benchmarks and smoke runs.

The images and trajectories are random but shaped exactly like LIBERO's datasets
(upside-down images, problem_info JSON, demo_i groups), so the same reader handles
both. Not for learning anything: only for exercising the pipeline.

They are written here, not by sim_client.hdf5_io's writer, on purpose: that writer makes
tail-demos files (right side up, tail_* attributes), while these stand for files LIBERO's
own scripts wrote (the "opengl" convention, no tail attributes), so the reader's path for
LIBERO's datasets stays under test.
"""
from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np


def write_task_file(path: Path, instruction: str, n_demos: int, steps: int, image_size: int,
                    seed: int, opencv: bool = False, with_mask: bool = False) -> Path:
    rng = np.random.default_rng(seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["problem_info"] = json.dumps(
            {"problem_name": "synthetic", "domain_name": "robosuite", "language_instruction": instruction})
        data.attrs["macros_image_convention"] = "opencv" if opencv else "opengl"
        data.attrs["env_name"] = "synthetic"
        for d in range(n_demos):
            t = int(steps + rng.integers(-2, 3))
            g = data.create_group(f"demo_{d}")
            obs = g.create_group("obs")
            for view in ("agentview_rgb", "eye_in_hand_rgb"):
                obs.create_dataset(view, data=rng.integers(0, 256, (t, image_size, image_size, 3), dtype=np.uint8))
            obs.create_dataset("joint_states", data=rng.normal(size=(t, 7)).astype(np.float32))
            obs.create_dataset("gripper_states", data=rng.uniform(0, 0.04, (t, 2)).astype(np.float32))
            obs.create_dataset("ee_states", data=rng.normal(size=(t, 6)).astype(np.float32))
            g.create_dataset("actions", data=np.clip(rng.normal(0, 0.5, (t, 7)), -1, 1).astype(np.float32))
            g.create_dataset("states", data=rng.normal(size=(t, 20)))
            g.create_dataset("rewards", data=np.r_[np.zeros(t - 1), 1.0].astype(np.uint8))
            g.create_dataset("dones", data=np.r_[np.zeros(t - 1), 1.0].astype(np.uint8))
            g.attrs["num_samples"] = t
        if with_mask:
            names = [f"demo_{d}".encode() for d in range(n_demos)]
            n_val = max(1, n_demos // 5)
            f.create_dataset("mask/train", data=np.array(names[:-n_val]))
            f.create_dataset("mask/valid", data=np.array(names[-n_val:]))
    return path


def write_suite(root: Path, suite: str, n_tasks: int = 2, n_demos: int = 5, steps: int = 12,
                image_size: int = 32, seed: int = 0, instructions: list[str] | None = None) -> list[Path]:
    """root/<suite>/<suite>_task_<i>_demo.hdf5 for i < n_tasks (instructions: real ones to
    evaluate the result in simulation; default made-up ones)."""
    paths = []
    for i in range(n_tasks):
        text = instructions[i] if instructions else f"{suite} synthetic task {i}"
        path = write_task_file(Path(root) / suite / f"{suite}_task_{i}_demo.hdf5", text, n_demos, steps,
                               image_size, seed * 1000 + i)
        with h5py.File(path, "a") as f:
            f["data"].attrs["tail_task_index"] = i
        paths.append(path)
    return paths
