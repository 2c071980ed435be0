"""Files that LIBERO's and robomimic's own tools read, and LIBERO's own files in TAIL's trainer.

`write_create_dataset_layout` lays a file out the way LIBERO's scripts/create_dataset.py
does (opengl frames, problem_info from get_problem_info with the BDDL `:language` text,
env_args with update_env_kwargs' keys, per-demo model_file, no masks), so the trainer is
checked against LIBERO's layout rather than against our own writer.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from sim_client import libero_file
from sim_client.demos.task import _file_info
from sim_client.hdf5_io import DemoData, DemoFileWriter, read_language
from sim_client.suites import get_task
from trainer import commands
from trainer.continual import match_files_to_tasks
from trainer.data import DataConfig, _instruction, load_task

ROOT = Path(__file__).resolve().parent.parent
TINY = dict(image_size=32, patch_size=16, vision_width=32, vision_layers=1, vision_heads=2, text_width=32,
            text_layers=1, text_heads=2, embed_dim=32, state_width=16, film_hidden=16, n_embd=32, n_layer=2,
            n_head=2, head_hidden=32, dropout=0.0)
ENV = dict(os.environ, OMP_NUM_THREADS="1", MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))


def _demo(rng, steps: int, split: str = "train", size: int = 32, model_file: str = "") -> DemoData:
    obs = {"agentview_rgb": rng.integers(0, 256, (steps, size, size, 3), dtype=np.uint8),
           "eye_in_hand_rgb": rng.integers(0, 256, (steps, size, size, 3), dtype=np.uint8),
           "joint_states": rng.normal(size=(steps, 7)), "gripper_states": rng.normal(size=(steps, 2)),
           "ee_states": rng.normal(size=(steps, 6))}
    flags = np.zeros(steps, np.uint8)
    flags[-1] = 1
    return DemoData(actions=rng.uniform(-1, 1, (steps, 7)), states=rng.normal(size=(steps, 20)), obs=obs,
                    rewards=flags, dones=flags.copy(), split=split, model_file=model_file)


def _tail_file(path: Path, spec, splits: list[str], seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    with DemoFileWriter(path, _file_info(spec, fast_render=False)) as w:
        for split in splits:
            w.add_demo(_demo(rng, 12, split, model_file="<mujoco model='x'/>"))
        w.finish({})
    return path


def write_create_dataset_layout(path: Path, spec, n_demos: int, steps: int, size: int, seed: int) -> Path:
    """A task file as LIBERO's create_dataset.py writes it (random content, LIBERO's layout)."""
    rng = np.random.default_rng(seed)
    info = libero_file.problem_info(spec.bddl_file)
    bddl = "libero/libero/bddl_files/" + spec.bddl_file.split("bddl_files/")[-1]
    kwargs = libero_file.env_kwargs(bddl)
    env_name = libero_file.env_class_name(info["problem_name"])
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as f:
        grp = f.create_group("data")
        grp.attrs["env_name"] = env_name
        grp.attrs["problem_info"] = json.dumps(info)
        grp.attrs["macros_image_convention"] = "opengl"
        grp.attrs["bddl_file_name"] = bddl
        grp.attrs["bddl_file_content"] = Path(spec.bddl_file).read_text()
        grp.attrs["env_args"] = json.dumps({"type": 1, "env_name": env_name, "problem_name": info["problem_name"],
                                            "bddl_file": bddl, "env_kwargs": kwargs})
        total = 0
        for i in range(n_demos):
            d = _demo(rng, steps + i, size=size)
            g = grp.create_group(f"demo_{i}")
            ee = d.obs["ee_states"]
            for key, value in (("gripper_states", d.obs["gripper_states"]), ("joint_states", d.obs["joint_states"]),
                               ("ee_states", ee), ("ee_pos", ee[:, :3]), ("ee_ori", ee[:, 3:]),
                               ("agentview_rgb", d.obs["agentview_rgb"][:, ::-1]),  # upside down (opengl)
                               ("eye_in_hand_rgb", d.obs["eye_in_hand_rgb"][:, ::-1])):
                g.create_dataset(f"obs/{key}", data=value)
            for key in ("actions", "states", "rewards", "dones"):
                g.create_dataset(key, data=getattr(d, key))
            g.create_dataset("robot_states", data=rng.normal(size=(d.length, 9)))
            g.attrs["num_samples"] = d.length
            g.attrs["model_file"] = "<mujoco model='x'/>"
            g.attrs["init_state"] = d.states[0]
            total += d.length
        grp.attrs["num_demos"] = n_demos
        grp.attrs["total"] = total
    return path


@pytest.mark.parametrize("stored, text", [
    (list("open the top drawer"), "open the top drawer"),              # a list of characters
    (["open", "the", "top", "drawer"], "open the top drawer"),          # a list of words (BDDL tokens)
    ('"open the top drawer"', "open the top drawer"),
])
def test_one_reader_for_the_language_field(tmp_path, stored, text):
    path = tmp_path / "t_demo.hdf5"
    with h5py.File(path, "w") as f:
        f.create_group("data").attrs["problem_info"] = json.dumps({"language_instruction": stored})
    with h5py.File(path, "r") as f:
        assert read_language(f["data"]) == _instruction(f["data"], str(path)) == text


def test_tail_demos_file_has_libero_task_attributes(tmp_path):
    from libero.libero.envs import TASK_MAPPING

    spec = get_task("spatial", 0)
    path = _tail_file(tmp_path / f"{spec.name}_demo.hdf5", spec, ["train", "train"])
    with h5py.File(path, "r") as f:
        data = f["data"]
        problem = json.loads(data.attrs["problem_info"])
        env_args = json.loads(data.attrs["env_args"])
        assert problem["problem_name"] == "libero_tabletop_manipulation" and problem["problem_name"] in TASK_MAPPING
        assert problem["language_instruction"] == spec.language
        assert data.attrs["env_name"] == TASK_MAPPING[problem["problem_name"]].__name__
        bddl = data.attrs["bddl_file_name"]
        assert bddl == f"libero/libero/bddl_files/libero_spatial/{spec.name}.bddl" == env_args["bddl_file"]
        assert libero_file.resolve_bddl(bddl) == Path(spec.bddl_file)
        assert data.attrs["bddl_file_content"] == Path(spec.bddl_file).read_text()
        kwargs = env_args["env_kwargs"]
        assert kwargs["bddl_file_name"] == bddl and kwargs["controller_configs"]["type"] == "OSC_POSE"
        assert kwargs["camera_names"] == ["robot0_eye_in_hand", "agentview"] and kwargs["camera_heights"] == 128
        assert not {"controller", "wrapper", "fast_render"} & set(kwargs)
        assert data.attrs["tail_renderer"] == "stock"
        assert all(data[f"demo_{i}"].attrs["model_file"].startswith("<mujoco") for i in range(2))
        assert list(f["mask"]) == ["train"]  # no empty mask/valid
    # LIBERO builds the task env from exactly these kwargs (from the folder holding `libero`)
    kwargs.update(has_offscreen_renderer=False, use_camera_obs=False)
    cwd = os.getcwd()
    os.chdir(libero_file.libero_root())
    try:
        env = TASK_MAPPING[problem["problem_name"]](**kwargs)
    finally:
        os.chdir(cwd)
    assert type(env).__name__ == env_args["env_name"]
    assert libero_file.instruction_text(env.parsed_problem["language_instruction"]) == problem_text(spec)
    env.close()


def problem_text(spec) -> str:
    return libero_file.problem_info(spec.bddl_file)["language_instruction"]


def test_robomimic_sequence_dataset_reads_filters_none_train_valid(tmp_path):
    pytest.importorskip("robomimic", reason="robomimic not installed (docs/INTEROP.md: robomimic check)")
    import robomimic.utils.obs_utils as obs_utils
    from robomimic.utils.dataset import SequenceDataset

    spec = get_task("spatial", 0)
    path = _tail_file(tmp_path / f"{spec.name}_demo.hdf5", spec, ["train", "train", "train", "valid"])
    # LIBERO's get_dataset(): its obs keys and modalities, seq_length 10, frame_stack 1
    modality = {"rgb": ["agentview_rgb", "eye_in_hand_rgb"], "low_dim": ["gripper_states", "joint_states"]}
    obs_utils.initialize_obs_utils_with_obs_specs({"obs": modality})
    sizes = {}
    for key in (None, "train", "valid"):
        ds = SequenceDataset(hdf5_path=str(path), obs_keys=sum(modality.values(), []), dataset_keys=["actions"],
                             load_next_obs=False, frame_stack=1, seq_length=10, pad_frame_stack=True,
                             pad_seq_length=True, get_pad_mask=False, goal_mode=None, hdf5_cache_mode="low_dim",
                             hdf5_use_swmr=False, hdf5_normalize_obs=None, filter_by_attribute=key)
        item = ds[0]
        assert item["actions"].shape == (10, 7) and item["obs"]["agentview_rgb"].shape[0] == 10
        sizes[key] = (ds.n_demos, len(ds))
        ds.close_and_delete_hdf5_handle() if hasattr(ds, "close_and_delete_hdf5_handle") else None
    assert sizes == {None: (4, 48), "train": (3, 36), "valid": (1, 12)}


def test_files_match_tasks_by_stem_then_bddl_then_text(tmp_path):
    specs = [get_task("spatial", i) for i in range(3)]
    by_stem = write_create_dataset_layout(tmp_path / f"{specs[2].name}_demo.hdf5", specs[2], 1, 6, 32, 0)
    by_bddl = write_create_dataset_layout(tmp_path / "renamed_a.hdf5", specs[0], 1, 6, 32, 1)
    by_text = write_create_dataset_layout(tmp_path / "renamed_b.hdf5", specs[1], 1, 6, 32, 2)
    with h5py.File(by_text, "a") as f:
        f["data"].attrs["bddl_file_name"] = "elsewhere/unknown.bddl"
    cfg = DataConfig()
    tasks = [load_task(p, cfg) for p in (by_stem, by_bddl, by_text)]
    assert tasks[2].instruction != specs[1].language  # the BDDL text, not the benchmark's
    assert match_files_to_tasks("spatial", tasks) == [2, 0, 1]
    with h5py.File(by_text, "a") as f:
        f["data"].attrs["problem_info"] = json.dumps({"language_instruction": "juggle three bowls"})
    from trainer.evaluate import EvalError
    with pytest.raises(EvalError, match="juggle three bowls"):
        match_files_to_tasks("spatial", [load_task(by_text, cfg)])


@pytest.fixture(scope="module")
def official(tmp_path_factory):
    root = tmp_path_factory.mktemp("official")
    spec = get_task("spatial", 1)  # task 1: a file matched by position would be sent to task 0
    write_create_dataset_layout(root / "data" / "spatial" / f"{spec.name}_demo.hdf5", spec, 4, 8, 32, 3)
    base = root / "base.safetensors"
    commands.run_init("small", TINY, base, seed=0)
    return root, base


def test_create_dataset_layout_trains_through_adapt(official):
    root, base = official
    res = subprocess.run([sys.executable, "-m", "trainer", "adapt", "--base", str(base), "--suite", "spatial",
                          "--method", "lora", "--data", str(root / "data"), "--out-dir", str(root / "adapt"),
                          "--epochs", "1", "--max-steps", "2", "--batch-size", "4", "--no-progress", "--precision", "fp32"],
                         env=ENV, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    assert (root / "adapt" / "spatial.safetensors").exists()


@pytest.mark.slow
def test_create_dataset_layout_trains_through_continual_with_simulation(official):
    root, base = official
    out = root / "cl"
    res = subprocess.run([sys.executable, "-m", "trainer", "continual", "--suites", "spatial", "--methods", "lora",
                          "--data", str(root / "data"), "--out-dir", str(out), "--base", str(base), "--epochs", "1",
                          "--eval-every", "1", "--eval-episodes", "1", "--episode-steps", "2",
                          "--batch-size", "4", "--no-progress", "--precision", "fp32"],
                         env=ENV, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    prog = json.loads((out / "lora" / "progress.json").read_text())
    evals = prog["history"][0]["evals"]
    assert evals and list(evals[0]["per_task"]) == ["1"], evals  # evaluated on suite task 1, its own task
