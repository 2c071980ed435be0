"""Demonstrations in the LIBERO hdf5 layout, as training windows.

One hdf5 file per task (LIBERO names them `<task_name>_demo.hdf5`):
  data.attrs["problem_info"]   JSON with "language_instruction"
  data.attrs["macros_image_convention"]  "opengl" (upside down, LIBERO's default) or "opencv"
  data/demo_i/obs/{agentview_rgb, eye_in_hand_rgb}  uint8 (T, H, W, 3)
  data/demo_i/obs/{joint_states (T, 7), gripper_states (T, 2)}
  data/demo_i/actions (T, 7)
  mask/{train, valid}   optional robomimic-style split (arrays of demo names)

The format is read through sim_client.hdf5_io (demo order, problem_info, image
convention, masks, task name), the same reader tail-demos uses for its own files.
Low-dimensional arrays live in memory; images are read by slices from a file handle
opened once per process, with a bounded per-demo uint8 cache in front of it.
"""
from __future__ import annotations

import os
from collections import OrderedDict
import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np
import torch

from sim_client.hdf5_io import (IMAGE_KEYS, DemoFileError, mask_names, open_demos, problem_info, stored_upside_down,
                                task_name)
from sim_client.libero_file import instruction_text

VIEWS = IMAGE_KEYS  # the two cameras, in the model's view order


class DataError(ValueError):
    """A demonstration folder or file that cannot be used (one-line message)."""


@dataclass
class DataConfig:
    window: int = 8               # time steps per sample (the decoder's context)
    train_demos: int = 40         # per task
    val_demos: int = 10           # per task
    image_cache_bytes: int = 1 << 30  # per process, per dataset
    max_tasks: int | None = None  # keep only the first N tasks (small experiments)
    max_demos: int | None = None  # keep only the first N training demos per task
    stride: int = 1               # start a window every `stride` steps (1: every step, the default)
    future: int = 0               # with each target, the next `future` actions (a FutureHead's targets)
    waypoints: bool = False       # with each frame, the hand's next grasp and release (a WaypointHead's targets)

    def for_model(self, model_cfg) -> "DataConfig":
        """The same data, windowed as a model with this config reads it (its decoder context,
        and the targets of its training-only heads)."""
        return dataclasses.replace(self, window=model_cfg.context, future=model_cfg.future_steps,
                                   waypoints=model_cfg.waypoint_weight > 0)


@dataclass
class TaskDemos:
    """One task's demonstrations: metadata and low-dimensional arrays in memory."""
    path: str
    name: str
    instruction: str
    flip: bool                    # stored upside down (opengl convention)
    demo_keys: list[str]
    states: list[np.ndarray]      # (T, 9) float32 each
    actions: list[np.ndarray]     # (T, 7) float32 each
    split: dict[str, list[int]] = field(default_factory=dict)  # "train"/"val" -> demo positions
    task_index: int = -1          # position in its suite when the file says so (tail-demos)


def _instruction(data: h5py.Group, path: str) -> str:
    """The task's instruction; the file must state one (sim_client.hdf5_io reads the field)."""
    if data.attrs.get("problem_info") is None:
        raise DataError(f"{path}: data.attrs['problem_info'] is missing (needs language_instruction)")
    info = problem_info(data)
    if "language_instruction" not in info:
        raise DataError(f"{path}: data.attrs['problem_info'] is not JSON with language_instruction")
    return instruction_text(info["language_instruction"])  # strings, char or word lists


def _split(f: h5py.File, keys: list[str], cfg: DataConfig) -> dict[str, list[int]]:
    pos = {k: i for i, k in enumerate(keys)}  # keys in demo order, so sorted positions are too
    if "mask" in f and "train" in f["mask"]:
        def positions(split: str) -> list[int]:
            return sorted(pos[n] for n in mask_names(f, split) if n in pos)
        train = positions("train")
        val_key = next((k for k in ("valid", "val", "validation") if k in f["mask"]), None)
        val = positions(val_key) if val_key else []
        return {"train": train[: cfg.train_demos], "val": val[: cfg.val_demos]}
    n = len(keys)
    # fewer demos than the paper's 40 + 10: keep a fifth (at least one) for validation
    n_val = cfg.val_demos if n >= cfg.train_demos + cfg.val_demos else min(cfg.val_demos, max(1, n // 5) if n > 1 else 0)
    n_train = min(cfg.train_demos, n - n_val)
    return {"train": list(range(n_train)), "val": list(range(n - n_val, n))}


def load_task(path: str | os.PathLike, cfg: DataConfig) -> TaskDemos:
    path = str(path)
    try:
        f, data, keys = open_demos(path)
    except DemoFileError as exc:
        raise DataError(str(exc)) from None
    with f:
        states, actions = [], []
        for k in keys:
            g = data[k]
            for need in ("obs/joint_states", "obs/gripper_states", "actions", *(f"obs/{v}" for v in VIEWS)):
                if need not in g:
                    raise DataError(f"{path}: data/{k}/{need} is missing")
            s = np.concatenate([g["obs/joint_states"][()], g["obs/gripper_states"][()]], axis=1)
            if s.shape[1] != 9:
                raise DataError(f"{path}: data/{k} state is {s.shape[1]}-D, expected joint 7 + gripper 2")
            states.append(s.astype(np.float32))
            actions.append(g["actions"][()].astype(np.float32))
        task = TaskDemos(path, task_name(path), _instruction(data, path), stored_upside_down(data), keys, states,
                         actions)
        task.split = _split(f, keys, cfg)
        task.task_index = int(data.attrs.get("tail_task_index", -1))
        if not bool(data.attrs.get("tail_complete", True)):
            raise DataError(f"{path}: file is incomplete (its writer did not finish)")
    if cfg.max_demos is not None:
        task.split["train"] = task.split["train"][: cfg.max_demos]
    return task


def task_files(data_dir: str | os.PathLike, suite: str | None = None) -> list[Path]:
    """The suite's hdf5 files: DIR/<suite>/*.hdf5 if that folder exists, else DIR/*.hdf5."""
    root = Path(data_dir)
    if not root.is_dir():
        raise DataError(f"data folder {root} does not exist")
    folder = root / suite if suite and (root / suite).is_dir() else root
    files = sorted(p for p in folder.glob("*.hdf5") if p.is_file())
    if not files:
        where = f"{root}/{suite}/ or {root}/" if suite else f"{root}/"
        raise DataError(f"no .hdf5 demonstration files in {where}")
    return files


def load_suite(data_dir: str | os.PathLike, suite: str | None, cfg: DataConfig) -> list[TaskDemos]:
    tasks = [load_task(p, cfg) for p in task_files(data_dir, suite)]
    # suite order when the files carry it (tail-demos does), else file-name order
    tasks.sort(key=lambda t: (t.task_index if t.task_index >= 0 else 1 << 30, t.name))
    if cfg.max_tasks is not None:
        tasks = tasks[: cfg.max_tasks]
    return tasks


class _ImageReader:
    """Per-process hdf5 handles and a bounded LRU cache of whole-demo image arrays."""

    def __init__(self, budget_bytes: int):
        self.budget = budget_bytes
        self.used = 0
        self.cache: OrderedDict[tuple[int, int], np.ndarray] = OrderedDict()
        self.files: dict[int, h5py.File] = {}
        self.pid = os.getpid()

    def _file(self, task_idx: int, path: str) -> h5py.File:
        if self.pid != os.getpid():  # forked into a DataLoader worker: handles are not shareable
            self.files, self.cache, self.used, self.pid = {}, OrderedDict(), 0, os.getpid()
        if task_idx not in self.files:
            self.files[task_idx] = h5py.File(path, "r")
        return self.files[task_idx]

    def window(self, task_idx: int, task: TaskDemos, demo: int, start: int, stop: int) -> np.ndarray:
        """uint8 (stop-start, 2, H, W, 3), right side up."""
        key = (task_idx, demo)
        whole = self.cache.get(key)
        if whole is not None:
            self.cache.move_to_end(key)
            return whole[start:stop]
        obs = self._file(task_idx, task.path)[f"data/{task.demo_keys[demo]}/obs"]
        n = len(task.actions[demo])
        size = n * sum(int(np.prod(obs[v].shape[1:])) for v in VIEWS)
        if size <= self.budget:
            whole = self._stack([obs[v][()] for v in VIEWS], task.flip)
            while self.used + size > self.budget and self.cache:
                _, old = self.cache.popitem(last=False)
                self.used -= old.nbytes
            self.cache[key] = whole
            self.used += whole.nbytes
            return whole[start:stop]
        return self._stack([obs[v][start:stop] for v in VIEWS], task.flip)

    @staticmethod
    def _stack(views: list[np.ndarray], flip: bool) -> np.ndarray:
        out = np.stack(views, axis=1)  # (T, 2, H, W, 3)
        return np.ascontiguousarray(out[:, :, ::-1]) if flip else out

    def close(self) -> None:
        for f in self.files.values():
            f.close()
        self.files.clear()


def hand_waypoints(states: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per step of a demo, where the hand (the flange, from the joint states) is when the gripper
    next starts to close and next starts to open: (T, 2, 3) in decimetres, robot base frame, and
    (T, 2) whether that event still comes. The robot's own record, no object state."""
    from policy.kinematics import panda_flange_pose

    pos = panda_flange_pose(torch.from_numpy(states[:, :7]).double())[:, :3, 3].numpy() * 10.0  # (T, 3)
    closed = actions[:, 6] > 0
    before = np.r_[False, closed[:-1]]
    out, there = np.zeros((len(states), 2, 3), np.float32), np.zeros((len(states), 2), bool)
    for e, onset in enumerate((closed & ~before, ~closed & before)):
        nxt = -1
        for t in range(len(states) - 1, -1, -1):
            nxt = t if onset[t] else nxt
            if nxt >= 0:
                out[t, e], there[t, e] = pos[nxt], True
    return out, there


def _repeat_last(a: np.ndarray, n: int) -> np.ndarray:
    """`a` padded to n rows by repeating its last row (padded inputs stay in-distribution)."""
    return a if len(a) >= n else np.concatenate([a, np.repeat(a[-1:], n - len(a), 0)])


class _DemoSteps(torch.utils.data.Dataset):
    """Items starting every `every` steps of each demo of a split, read through one image cache."""

    def __init__(self, tasks: list[TaskDemos], split: str, cfg: DataConfig, task_offset: int, every: int):
        self.tasks, self.cfg, self.split, self.task_offset = tasks, cfg, split, task_offset
        index = [(ti, d, s) for ti, t in enumerate(tasks) for d in t.split[split]
                 for s in range(0, len(t.actions[d]), every)]
        self.index = np.asarray(index, dtype=np.int64).reshape(-1, 3)
        self.reader = _ImageReader(cfg.image_cache_bytes)
        self.waypoints = {(ti, d): hand_waypoints(t.states[d], t.actions[d]) for ti, t in enumerate(tasks)
                          for d in t.split[split]} if cfg.waypoints else {}

    def __len__(self) -> int:
        return len(self.index)

    def demos(self) -> list[tuple[int, int]]:
        return sorted({(int(t), int(d)) for t, d, _ in self.index})

    def __getitem__(self, i: int) -> dict:
        ti, d, start = (int(x) for x in self.index[i])
        return self.item_at(ti, d, start)

    def other_layout(self, i: int) -> dict | None:
        """Item i's steps cut from another demonstration of the same task and split (another
        layout, the same task and time), or None when the task has one demo in the split."""
        ti, d, start = (int(x) for x in self.index[i])
        demos = self.tasks[ti].split[self.split]
        if len(demos) < 2:
            return None
        other = demos[(demos.index(d) + 1) % len(demos)]
        return self.item_at(ti, other, min(start, len(self.tasks[ti].actions[other]) - 1))

    def item_at(self, ti: int, d: int, start: int) -> dict:
        raise NotImplementedError

    def _item(self, ti: int, d: int, steps: np.ndarray, mask: np.ndarray, frames: np.ndarray,
              **arrays: np.ndarray) -> dict:
        """The arrays as tensors, with the mask and task; with cfg.future, also the next actions of
        each target step (`steps`, its step in demo d): future (L, k, A) and future_mask (L, k),
        false past the demo's end and on padded targets; with cfg.waypoints, each frame's
        (`frames`: its step, -1 for padding) hand_waypoints: waypoints (F, 2, 3), waypoint_mask (F, 2)."""
        item = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in arrays.items()}
        if self.cfg.waypoints:
            way, there = self.waypoints[(ti, d)]
            item["waypoints"] = torch.from_numpy(way[np.maximum(frames, 0)])
            item["waypoint_mask"] = torch.from_numpy(there[np.maximum(frames, 0)] & (frames >= 0)[:, None])
        k = self.cfg.future
        if k:
            actions = self.tasks[ti].actions[d]
            ahead = steps[:, None] + 1 + np.arange(k)  # (L, k)
            item["future"] = torch.from_numpy(actions[np.minimum(ahead, len(actions) - 1)])
            item["future_mask"] = torch.from_numpy((ahead < len(actions)) & mask[:, None])
        return {**item, "mask": torch.from_numpy(mask), "task": torch.tensor(ti + self.task_offset)}


class WindowDataset(_DemoSteps):
    """Every (demo, start step) of a split as a window of up to cfg.window steps.

    Windows start at each step and are padded at the end (causal decoder: padding after
    the valid steps cannot influence them); `mask` marks the valid steps.
    Items: images uint8 (T, 2, H, W, 3), state (T, 9), actions (T, 7), mask bool (T,),
    task (index into `tasks`).
    """

    def __init__(self, tasks: list[TaskDemos], split: str, cfg: DataConfig, task_offset: int = 0):
        super().__init__(tasks, split, cfg, task_offset, max(1, cfg.stride))

    def item_at(self, ti: int, d: int, start: int) -> dict:
        task = self.tasks[ti]
        n, w = len(task.actions[d]), self.cfg.window
        stop = min(start + w, n)
        imgs = self.reader.window(ti, task, d, start, stop)
        mask = np.zeros(w, dtype=bool)
        mask[:stop - start] = True  # padded steps are masked in the loss
        steps = np.minimum(start + np.arange(w), stop - 1)
        frames = np.where(mask, steps, -1)
        return self._item(ti, d, steps, mask, frames, images=_repeat_last(imgs, w),
                          state=_repeat_last(task.states[d][start:stop], w),
                          actions=_repeat_last(task.actions[d][start:stop], w))


class SegmentDataset(_DemoSteps):
    """Consecutive targets of a split, each frame encoded once (the faster training path).

    An item is `segment` consecutive target steps of one demo plus the up to `window - 1`
    steps before them, so every target is decoded over exactly the window tail-serve holds
    at that step (TAILPolicy.decode_windows); an epoch visits each step once as a target.
    Items: images uint8 (F, 2, H, W, 3) and state (F, 9) with F = segment + window - 1
    (padded by repeating the last frame), actions (L, 7) and mask (L,) per target,
    window_index (L, window) and window_last (L,) into the F frames, task.
    """

    def __init__(self, tasks: list[TaskDemos], split: str, cfg: DataConfig, segment: int = 24, task_offset: int = 0):
        super().__init__(tasks, split, cfg, task_offset, segment)
        self.segment = segment

    def targets(self) -> int:
        """Target steps in the split (each is one supervised step per epoch)."""
        return int(sum(min(self.segment, len(self.tasks[t].actions[d]) - s) for t, d, s in self.index))

    def item_at(self, ti: int, d: int, start: int) -> dict:
        task, C, L = self.tasks[ti], self.cfg.window, self.segment
        n = len(task.actions[d])
        first, stop = max(0, start - (C - 1)), min(n, start + L)
        frames = C - 1 + L
        imgs = self.reader.window(ti, task, d, first, stop)           # windows never read the padding
        steps = np.minimum(start + np.arange(L), stop - 1)            # each target's step in the demo
        window_first = np.maximum(0, steps - (C - 1))                  # the oldest step tail-serve holds
        index = np.minimum(window_first[:, None] - first + np.arange(C), frames - 1)
        mask = np.zeros(L, dtype=bool)
        mask[:stop - start] = True
        read = np.arange(first, first + frames)
        return self._item(ti, d, steps, mask, np.where(read < stop, read, -1), images=_repeat_last(imgs, frames),
                          state=_repeat_last(task.states[d][first:stop], frames),
                          actions=_repeat_last(task.actions[d][start:stop], L),
                          window_index=index.astype(np.int64), window_last=(steps - window_first).astype(np.int64))


def training_data(tasks: list[TaskDemos], split: str, cfg: DataConfig, path: str = "windows",
                  task_offset: int = 0) -> torch.utils.data.Dataset:
    """The dataset of a training path: "windows" (every 8-step window, the paper's way) or
    "segments" (consecutive targets, each frame encoded once per epoch)."""
    if path == "segments":
        return SegmentDataset(tasks, split, cfg, task_offset=task_offset)
    if path != "windows":
        raise ValueError(f"unknown training path {path!r}; choose windows or segments")
    return WindowDataset(tasks, split, cfg, task_offset=task_offset)


def collate(items: list[dict]) -> dict:
    return {k: torch.stack([it[k] for it in items]) for k in items[0]}
