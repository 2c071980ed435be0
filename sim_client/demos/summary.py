"""`tail-demos inspect`: summarise and check any LIBERO-layout hdf5 (ours or LIBERO's)."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from sim_client.hdf5_io import (IMAGE_KEYS, OBS_KEYS, DemoFileError, _json_attr, _text, open_demos, problem_info,
                                read_language)


@dataclass
class FileSummary:
    """What `tail-demos inspect` prints."""

    path: str
    language: str
    problem_name: str
    bddl_file_name: str
    image_convention: str
    num_demos: int
    total_steps: int
    length_min: int
    length_mean: float
    length_max: int
    obs: dict[str, dict]  # key -> {"shape": [...per step], "dtype": str} from the first demo
    datasets: dict[str, dict]  # actions, states, ... -> {"shape", "dtype"}
    masks: dict[str, int]
    action_min: float
    action_max: float
    tail: dict  # tail-demos attributes (suite, task, init indices, report); {} for others
    problems: list[str]  # structural problems found; empty means well formed

    def to_json(self) -> dict:
        return self.__dict__.copy()


def _spec(ds: h5py.Dataset) -> dict:
    return {"shape": list(ds.shape[1:]), "dtype": str(ds.dtype)}


def _check_demo(key: str, grp: h5py.Group) -> list[str]:
    problems = []
    if "actions" not in grp or not isinstance(grp["actions"], h5py.Dataset):
        return [f"{key}: no actions dataset"]
    n = grp["actions"].shape[0]
    if grp["actions"].ndim != 2:
        problems.append(f"{key}: actions has shape {grp['actions'].shape}, expected (T, A)")
    if "obs" not in grp:
        problems.append(f"{key}: no obs group")
    else:
        for name, ds in grp["obs"].items():
            if isinstance(ds, h5py.Dataset) and ds.shape[0] != n:
                problems.append(f"{key}: obs/{name} has {ds.shape[0]} steps, actions {n}")
        missing = [k for k in OBS_KEYS if k not in grp["obs"]]
        if missing:
            problems.append(f"{key}: obs lacks {', '.join(missing)}")
        for name in IMAGE_KEYS:
            if name in grp["obs"]:
                ds = grp["obs"][name]
                if ds.ndim != 4 or ds.shape[-1] != 3 or ds.dtype != np.uint8:
                    problems.append(f"{key}: obs/{name} is {ds.dtype} {ds.shape}, expected uint8 (T,H,W,3)")
    for name in ("states", "rewards", "dones"):
        if name not in grp:
            problems.append(f"{key}: no {name} dataset")
        elif grp[name].shape[0] != n:
            problems.append(f"{key}: {name} has {grp[name].shape[0]} steps, actions {n}")
    return problems


def summarise(path: Path) -> FileSummary:
    """Summarise and check any LIBERO-layout hdf5 (ours or LIBERO's official datasets).

    Raises DemoFileError when the file is not a LIBERO demo file at all; smaller
    structural problems are listed in `problems`.
    """
    try:
        return _summarise(path)
    except (KeyError, AttributeError, TypeError, ValueError, OSError) as err:
        raise DemoFileError(f"{path}: not a readable LIBERO demo file ({type(err).__name__}: {err})") from None


def _summarise(path: Path) -> FileSummary:
    f, data, keys = open_demos(path)
    with f:
        problems: list[str] = []
        lengths, amin, amax = [], np.inf, -np.inf
        for key in keys:
            grp = data[key]
            problems += _check_demo(key, grp)
            if "actions" in grp:
                actions = grp["actions"][()]
                lengths.append(actions.shape[0])
                if actions.size:
                    amin, amax = min(amin, float(actions.min())), max(amax, float(actions.max()))
        first = data[keys[0]]
        obs = {k: _spec(v) for k, v in first["obs"].items()} if "obs" in first else {}
        datasets = {k: _spec(v) for k, v in first.items() if isinstance(v, h5py.Dataset)}
        masks = {k: int(v.shape[0]) for k, v in f["mask"].items()} if "mask" in f else {}
        if "num_demos" in data.attrs and int(data.attrs["num_demos"]) != len(keys):
            problems.append(f"num_demos attribute says {int(data.attrs['num_demos'])}, file has {len(keys)}")
        if "total" in data.attrs and lengths and int(data.attrs["total"]) != sum(lengths):
            problems.append(f"total attribute says {int(data.attrs['total'])}, demos sum to {sum(lengths)}")
        problem_name = str(problem_info(data).get("problem_name", ""))
        lengths = lengths or [0]
        return FileSummary(
            path=str(path), language=read_language(data), problem_name=problem_name,
            bddl_file_name=_text(data.attrs.get("bddl_file_name", "")),
            image_convention=_text(data.attrs.get("macros_image_convention", "unknown")),
            num_demos=len(keys), total_steps=int(sum(lengths)), length_min=int(min(lengths)),
            length_mean=float(np.mean(lengths)), length_max=int(max(lengths)), obs=obs,
            datasets=datasets, masks=masks,
            action_min=float(amin) if np.isfinite(amin) else 0.0,
            action_max=float(amax) if np.isfinite(amax) else 0.0,
            tail=_tail_attrs(data), problems=problems,
        )


def _tail_attrs(data: h5py.Group) -> dict:
    out = {}
    for name, value in data.attrs.items():
        if not name.startswith("tail_"):
            continue
        if isinstance(value, np.ndarray):
            value = value.tolist()
        elif isinstance(value, np.generic):
            value = value.item()
        elif isinstance(value, bytes):
            value = value.decode()
        if name == "tail_report":
            value = _json_attr(data, name)
        out[name[5:]] = value
    return out
