"""LIBERO-layout demonstration files: the writer, and the one reader of the format.

The reader's parts (`demo_keys`, `problem_info`, `read_language`, `stored_upside_down`,
`mask_names`, `task_name`) are what trainer/data.py reads training demos with, and what
`tail-demos inspect` (sim_client/demos/summary.py) and the readers below use.

Layout (the one LIBERO's own datasets use, read by LIBERO and robomimic loaders):

    data                          attrs: problem_info, env_args, env_name, bddl_file_name,
                                         bddl_file_content, macros_image_convention,
                                         num_demos, total (+ tail_* attrs, see below)
    data/demo_i                   attrs: num_samples, model_file, init_state (+ init_index,
                                         expert_seed, split)
    data/demo_i/obs/{agentview_rgb, eye_in_hand_rgb}   uint8 (T, H, W, 3)
    data/demo_i/obs/{joint_states (T,7), gripper_states (T,2), ee_states (T,6),
                     ee_pos (T,3), ee_ori (T,3)}
    data/demo_i/{actions (T,7), states (T,S), robot_states (T,9), rewards (T,), dones (T,)}
    mask/{train, valid}           robomimic-style filter keys: byte strings "demo_i" (a split
                                  with no demos has no mask)

`problem_info` and `env_args` are what LIBERO's own scripts write: `problem_name` in lower
case (LIBERO's TASK_MAPPING key), `env_args.env_kwargs` as `update_env_kwargs` leaves them
(`bddl_file_name`, `controller_configs`, cameras, ...), and `bddl_file_name` relative to
the folder that holds the `libero` package (`libero/libero/bddl_files/<suite>/<task>.bddl`,
`resolve_bddl` finds it on this machine). Images are stored right side up (`macros_image_convention = "opencv"`). LIBERO's
official datasets were recorded upside down (`"opengl"`); readers flip those.
A file is written to `NAME.tmp` and renamed when complete, so a file with the final
name is always whole.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from sim_client.libero_file import instruction_text, resolve_bddl

FORMAT_VERSION = 1
IMAGE_KEYS = ("agentview_rgb", "eye_in_hand_rgb")
LOW_DIM_KEYS = ("joint_states", "gripper_states", "ee_states")
OBS_KEYS = IMAGE_KEYS + LOW_DIM_KEYS
SPLITS = ("train", "valid")


class DemoFileError(Exception):
    """A file is not a readable LIBERO demonstration file (message is one line)."""


@dataclass
class TaskFileInfo:
    """What the file says about its task (data-group attributes)."""

    suite: str
    task_index: int
    task_name: str
    language: str
    bddl_file: str
    libero_suite: str = ""
    libero_index: int = -1
    problem_name: str = ""
    env_args: dict = field(default_factory=dict)  # LIBERO's env_kwargs (bddl_file_name is added)
    env_name: str = ""  # the task env's class name (LIBERO's data.attrs["env_name"])
    extra_attrs: dict = field(default_factory=dict)  # more tail_* attributes (name without tail_)


@dataclass
class DemoData:
    """One demonstration. obs holds OBS_KEYS (images optional when reading low-dim)."""

    actions: np.ndarray  # (T, 7) float
    states: np.ndarray  # (T, S) float64, simulator state before each action
    obs: dict[str, np.ndarray]
    rewards: np.ndarray  # (T,)
    dones: np.ndarray  # (T,)
    init_index: int = -1  # index into the task's 50 fixed init states, -1 if unknown
    expert_seed: int = -1
    split: str = "train"
    placement_seed: int = -1  # a sampled layout (init_index -1): its seed and region scale
    placement_scale: float = 0.0
    model_file: str = ""  # MuJoCo XML of the model the demo ran in (LIBERO's per-demo attribute)

    @property
    def length(self) -> int:
        return int(self.actions.shape[0])


def tmp_path(path: Path) -> Path:
    return path.with_name(path.name + ".tmp")


def _axisangle_to_quat(axis_angle: np.ndarray) -> np.ndarray:
    """(T, 3) axis-angle -> (T, 4) quaternions (x, y, z, w), robosuite's convention."""
    angle = np.linalg.norm(axis_angle, axis=-1, keepdims=True)
    axis = np.divide(axis_angle, angle, out=np.zeros_like(axis_angle), where=angle > 1e-12)
    return np.concatenate([axis * np.sin(angle / 2), np.cos(angle / 2)], axis=-1)


class DemoFileWriter:
    """Writes one task's demonstrations to `path.tmp`; `finish()` renames it to `path`.

    Demos are appended one at a time so a file of 50 rendered demos never has to sit
    in memory. Anything left as `.tmp` (a killed run) is replaced by the next writer.
    """

    # gzip level 1: half the bytes for ~1.5 ms per frame (rendering one costs ~80 ms), and
    # unlike lzf every HDF5 reader can decode it.
    def __init__(self, path: Path, info: TaskFileInfo, image_compression: str | None = "gzip"):
        self.path = Path(path)
        self.tmp = tmp_path(self.path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.tmp.exists():
            self.tmp.unlink()
        self.image_compression = image_compression
        self.file = h5py.File(self.tmp, "w")
        self.data = self.file.create_group("data")
        self.splits: dict[str, list[str]] = {s: [] for s in SPLITS}
        self.total = 0
        self._write_task_attrs(info)

    def _write_task_attrs(self, info: TaskFileInfo) -> None:
        attrs = self.data.attrs
        problem_info = {
            "problem_name": info.problem_name,
            "domain_name": "robosuite",
            "language_instruction": info.language,
        }
        attrs["problem_info"] = json.dumps(problem_info)
        env_name = info.env_name or info.problem_name
        attrs["env_name"] = env_name
        env_kwargs = {**info.env_args, "bddl_file_name": info.bddl_file}
        attrs["env_args"] = json.dumps(
            {"type": 1, "env_name": env_name, "problem_name": info.problem_name,
             "bddl_file": info.bddl_file, "env_kwargs": env_kwargs}
        )
        attrs["bddl_file_name"] = info.bddl_file
        bddl = resolve_bddl(info.bddl_file)
        attrs["bddl_file_content"] = bddl.read_text() if bddl is not None else ""
        attrs["macros_image_convention"] = "opencv"
        attrs["tag"] = "tail-demos"
        attrs["tail_format_version"] = FORMAT_VERSION
        attrs["tail_suite"] = info.suite
        attrs["tail_task_index"] = info.task_index
        attrs["tail_task_name"] = info.task_name
        attrs["tail_libero_suite"] = info.libero_suite
        attrs["tail_libero_index"] = info.libero_index
        for name, value in info.extra_attrs.items():
            attrs[f"tail_{name}"] = value
        attrs["tail_complete"] = False

    def add_demo(self, demo: DemoData) -> str:
        if demo.split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {demo.split!r}")
        length = demo.length
        for key in OBS_KEYS:
            if key not in demo.obs:
                raise ValueError(f"demo is missing obs/{key}")
            if demo.obs[key].shape[0] != length:
                raise ValueError(f"obs/{key} has {demo.obs[key].shape[0]} steps, actions {length}")
        key = f"demo_{len(self.data)}"
        grp = self.data.create_group(key)
        obs = grp.create_group("obs")
        for name in IMAGE_KEYS:
            frames = np.ascontiguousarray(demo.obs[name], dtype=np.uint8)
            chunk = (min(length, 16),) + frames.shape[1:]
            opts = 1 if self.image_compression == "gzip" else None
            obs.create_dataset(name, data=frames, chunks=chunk, compression=self.image_compression,
                               compression_opts=opts)
        for name in LOW_DIM_KEYS:
            obs.create_dataset(name, data=np.asarray(demo.obs[name], dtype=np.float64))
        ee = np.asarray(demo.obs["ee_states"], dtype=np.float64)
        obs.create_dataset("ee_pos", data=ee[:, :3])
        obs.create_dataset("ee_ori", data=ee[:, 3:])
        grp.create_dataset("actions", data=np.asarray(demo.actions, dtype=np.float64))
        grp.create_dataset("states", data=np.asarray(demo.states, dtype=np.float64))
        # LIBERO's robot_states: gripper qpos (2) + eef pos (3) + eef quat (4).
        robot = np.concatenate([demo.obs["gripper_states"], ee[:, :3], _axisangle_to_quat(ee[:, 3:])], 1)
        grp.create_dataset("robot_states", data=robot)
        grp.create_dataset("rewards", data=np.asarray(demo.rewards, dtype=np.uint8))
        grp.create_dataset("dones", data=np.asarray(demo.dones, dtype=np.uint8))
        grp.attrs["num_samples"] = length
        if demo.model_file:
            grp.attrs["model_file"] = demo.model_file
        grp.attrs["init_state"] = np.asarray(demo.states[0], dtype=np.float64)
        grp.attrs["init_index"] = int(demo.init_index)
        grp.attrs["expert_seed"] = int(demo.expert_seed)
        if demo.placement_seed >= 0:
            grp.attrs["placement_seed"] = int(demo.placement_seed)
            grp.attrs["placement_scale"] = float(demo.placement_scale)
        grp.attrs["split"] = demo.split
        self.splits[demo.split].append(key)
        self.total += length
        return key

    def copy_demo(self, part: Path, split: str, index: int = 0) -> str:
        """Append data/demo_<index> of another file written by this class (a rendered part),
        copying its compressed chunks as they are."""
        if split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
        key = f"demo_{len(self.data)}"
        with _open(part) as src:
            src.copy(src["data"][f"demo_{index}"], self.data, name=key)
        grp = self.data[key]
        grp.attrs["split"] = split
        self.splits[split].append(key)
        self.total += int(grp["actions"].shape[0])
        return key

    def finish(self, report: dict | None = None) -> Path:
        """Write the totals and masks, close, and rename into place."""
        attrs = self.data.attrs
        attrs["num_demos"] = len(self.data)
        attrs["total"] = self.total
        init_indices = [int(self.data[k].attrs["init_index"]) for k in demo_keys(self.data)]
        attrs["tail_init_indices"] = np.asarray(init_indices, dtype=np.int64)
        attrs["tail_report"] = json.dumps(report or {})
        attrs["tail_complete"] = True
        for split, keys in self.splits.items():
            if keys:  # robomimic treats an empty filter key as an error
                self.file.create_dataset(f"mask/{split}", data=np.asarray(keys, dtype="S"))
        self.file.flush()
        self.file.close()
        os.replace(self.tmp, self.path)
        return self.path

    def abort(self) -> None:
        if self.file.id.valid:
            self.file.close()
        if self.tmp.exists():
            self.tmp.unlink()

    def __enter__(self) -> "DemoFileWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.abort()


def demo_keys(data: h5py.Group) -> list[str]:
    """demo_<i> keys in numeric order (demo_2 before demo_10)."""
    keys = [k for k in data.keys() if k.startswith("demo_") and k[5:].isdigit()]
    return sorted(keys, key=lambda k: int(k[5:]))


def _text(value) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)


def _open(path: Path) -> h5py.File:
    path = Path(path)
    if not path.is_file():
        raise DemoFileError(f"{path}: no such file")
    if not h5py.is_hdf5(path):
        raise DemoFileError(f"{path}: not an HDF5 file")
    try:
        return h5py.File(path, "r")
    except OSError as err:
        raise DemoFileError(f"{path}: cannot open as HDF5 ({err})") from None


def open_demos(path: str | Path) -> tuple[h5py.File, h5py.Group, list[str]]:
    """Open a LIBERO-layout file for reading -> (the file, its data group, the demo keys in
    order); DemoFileError with a one-line reason when it is not one. The caller closes the file."""
    f = _open(Path(path))
    if "data" not in f or not isinstance(f["data"], h5py.Group):
        f.close()
        raise DemoFileError(f"{path}: not a LIBERO demo file (no 'data' group)")
    keys = demo_keys(f["data"])
    if not keys:
        f.close()
        raise DemoFileError(f"{path}: not a LIBERO demo file (no data/demo_<i> groups)")
    return f, f["data"], keys


def _json_attr(data: h5py.Group, name: str) -> dict:
    """A JSON-document attribute as a dict ({} when absent or not JSON)."""
    try:
        value = json.loads(_text(data.attrs[name]))
    except (KeyError, json.JSONDecodeError, TypeError):
        return {}
    return value if isinstance(value, dict) else {}


def problem_info(data: h5py.Group) -> dict:
    """data.attrs["problem_info"] as a dict ({} when absent or not a JSON object)."""
    return _json_attr(data, "problem_info")


def read_language(data: h5py.Group) -> str:
    """The instruction from problem_info ('' when there is none)."""
    return instruction_text(problem_info(data).get("language_instruction", ""))


def stored_upside_down(data: h5py.Group) -> bool:
    """Whether the images are stored upside down: LIBERO's default "opengl" convention
    (also when the attribute is absent), not the "opencv" one tail-demos writes."""
    return _text(data.attrs.get("macros_image_convention", "opengl")) != "opencv"


def mask_names(f: h5py.File, split: str) -> list[str]:
    """The demo names listed in the robomimic-style mask/<split> ([] when there is none)."""
    if "mask" not in f or split not in f["mask"]:
        return []
    return [_text(n) for n in f["mask"][split][()]]


def task_name(path: str | Path) -> str:
    """A file's task name: its stem without LIBERO's `_demo` suffix."""
    stem = Path(path).stem
    return stem[: -len("_demo")] if stem.endswith("_demo") else stem


def is_finished_file(path: Path) -> bool:
    """True when `path` is a complete file written by DemoFileWriter (or any whole LIBERO file)."""
    try:
        with _open(path) as f:
            data = f["data"]
            if "tail_complete" in data.attrs:
                return bool(data.attrs["tail_complete"])
            return len(demo_keys(data)) > 0
    except (DemoFileError, KeyError, OSError):
        return False


def read_report(path: Path) -> dict:
    """The generation report stored in a finished file ({} if it has none)."""
    with _open(path) as f:
        raw = f["data"].attrs.get("tail_report", "{}")
    return json.loads(_text(raw))


def read_demo(path: Path, index: int, images: bool = True) -> DemoData:
    """Load demo number `index` (the i of demo_i)."""
    with _open(path) as f:
        if "data" not in f or f"demo_{index}" not in f["data"]:
            raise DemoFileError(f"{path}: no data/demo_{index}")
        grp = f["data"][f"demo_{index}"]
        keys = [k for k in grp["obs"].keys() if images or k not in IMAGE_KEYS]
        obs = {k: grp["obs"][k][()] for k in keys}
        n = grp["actions"].shape[0]
        rewards = grp["rewards"][()] if "rewards" in grp else np.zeros(n)
        dones = grp["dones"][()] if "dones" in grp else np.zeros(n)
        states = grp["states"][()] if "states" in grp else np.zeros((n, 0))
        return DemoData(
            actions=grp["actions"][()], states=states, obs=obs, rewards=rewards, dones=dones,
            init_index=int(grp.attrs.get("init_index", -1)),
            expert_seed=int(grp.attrs.get("expert_seed", -1)),
            placement_seed=int(grp.attrs.get("placement_seed", -1)),
            placement_scale=float(grp.attrs.get("placement_scale", 0.0)),
            split=_text(grp.attrs.get("split", "")) or _split_from_mask(f, f"demo_{index}"),
        )


def _split_from_mask(f: h5py.File, key: str) -> str:
    if "mask" not in f:
        return ""
    return next((split for split in f["mask"] if key in mask_names(f, split)), "")


def read_task_identity(path: Path) -> dict:
    """What names a file's task: its file stem (without `_demo`), bddl_file_name stem,
    instruction and tail_task_index (-1 when absent)."""
    with _open(path) as f:
        data = f["data"] if "data" in f else None
        attrs = data.attrs if data is not None else {}
        return {
            "stem": task_name(path),
            "bddl_stem": Path(_text(attrs.get("bddl_file_name", ""))).stem,
            "language": read_language(data) if data is not None else "",
            "task_index": int(attrs.get("tail_task_index", -1)),
        }
