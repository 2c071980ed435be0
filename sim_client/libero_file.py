"""What LIBERO's own tools expect of a demonstration file's task attributes.

The one reader of `problem_info.language_instruction` (`instruction_text`), BDDL paths as
LIBERO's files name them (relative to the folder that holds the `libero` package), and the
`problem_info` / `env_kwargs` that LIBERO's `create_dataset.py` writes, computed with
LIBERO's own `get_problem_info` and the keys its `update_env_kwargs` call sets. Imports only the standard
library at module level, so the trainer reads files through it without the simulator.
"""
from __future__ import annotations

import importlib.util
from pathlib import Path

CAMERA_NAMES = ["robot0_eye_in_hand", "agentview"]  # the order LIBERO's create_dataset.py uses


def instruction_text(value) -> str:
    """problem_info's `language_instruction` as one string: the one reader of that field.

    LIBERO writes a string (its BDDL `:language` words joined by spaces) and its tools read
    it with "".join, so a list of characters reads back too; a list of words (BDDL tokens)
    is joined with spaces. Surrounding quotes and blanks are dropped."""
    if isinstance(value, (list, tuple)):
        parts = [str(x) for x in value]
        value = ("" if all(len(x) <= 1 for x in parts) else " ").join(parts)
    return " ".join(str(value).strip().strip('"').split())


def libero_root() -> Path | None:
    """The folder holding the `libero` package (relative bddl_file_name values start there)."""
    spec = importlib.util.find_spec("libero")  # found, not imported
    if spec is None or not spec.submodule_search_locations:
        return None
    return Path(list(spec.submodule_search_locations)[0]).resolve().parent


def relative_bddl(path: str | Path) -> str:
    """An absolute BDDL path as LIBERO's files name it: relative to the `libero` package's
    folder (libero/libero/bddl_files/...); a path outside it is kept as it is."""
    root, path = libero_root(), Path(path)
    if root is not None and path.is_absolute():
        try:
            return path.resolve().relative_to(root).as_posix()
        except ValueError:
            pass
    return str(path)


def resolve_bddl(name: str | Path) -> Path | None:
    """A file's bddl_file_name on this machine: as given, under the `libero` package's
    folder, or by its part after `bddl_files/` under LIBERO's bddl folder; None if absent."""
    name = str(name)
    if not name:
        return None
    candidates = [Path(name)]
    root = libero_root()
    if root is not None:
        candidates.append(root / name)
        if "bddl_files/" in name:
            candidates.append(root / "libero" / "libero" / "bddl_files" / name.split("bddl_files/")[-1])
    return next((p for p in candidates if p.is_file()), None)


def problem_info(bddl_file: str | Path) -> dict:
    """LIBERO's problem_info of a BDDL file: problem_name (lower case, LIBERO's TASK_MAPPING
    key), domain_name and the BDDL `:language` text; empty values when there is no such file."""
    if not Path(bddl_file).is_file():
        return {"problem_name": "", "domain_name": "", "language_instruction": ""}
    from libero.libero.envs.bddl_utils import get_problem_info

    return dict(get_problem_info(str(bddl_file)))


def env_class_name(problem_name: str) -> str:
    """The task env's class name (LIBERO's data.attrs["env_name"]), '' if unknown."""
    from libero.libero.envs import TASK_MAPPING

    cls = TASK_MAPPING.get(problem_name)
    return cls.__name__ if cls is not None else ""


def env_kwargs(bddl_name: str, camera_size: int = 128, controller: str = "OSC_POSE") -> dict:
    """env_kwargs as LIBERO's create_dataset.py leaves them: the collection config (robots,
    controller_configs) updated (its `update_env_kwargs` is a dict update) with the replay
    settings that script passes.
    `TASK_MAPPING[problem_name](**env_kwargs)` builds the env from them (from the folder
    holding the `libero` package when bddl_name is relative)."""
    from robosuite import load_controller_config

    kwargs = {"robots": ["Panda"], "controller_configs": load_controller_config(default_controller=controller)}
    kwargs.update(bddl_file_name=bddl_name, has_renderer=False, has_offscreen_renderer=True,
                  ignore_done=True, use_camera_obs=True, camera_depths=False, camera_names=list(CAMERA_NAMES),
                  reward_shaping=True, control_freq=20, camera_heights=camera_size, camera_widths=camera_size,
                  camera_segmentations=None)
    return kwargs
