"""LIBERO-layout hdf5: writer/reader round trip, atomic writes, summaries of foreign files."""
import json

import h5py
import numpy as np
import pytest

from sim_client.demos import cli as demos_cli
from sim_client.hdf5_io import (
    DemoData, DemoFileError, DemoFileWriter, TaskFileInfo, is_finished_file, read_demo,
    read_report, read_task_identity,
)
from sim_client.demos.summary import summarise
from sim_client.hdf5_io import tmp_path as tmp_file_of


def _demo(rng, steps, split="train", init_index=3, size=16):
    obs = {
        "agentview_rgb": rng.integers(0, 256, (steps, size, size, 3), dtype=np.uint8),
        "eye_in_hand_rgb": rng.integers(0, 256, (steps, size, size, 3), dtype=np.uint8),
        "joint_states": rng.normal(size=(steps, 7)),
        "gripper_states": rng.normal(size=(steps, 2)),
        "ee_states": rng.normal(size=(steps, 6)),
    }
    rewards = np.zeros(steps, np.uint8)
    rewards[-1] = 1
    return DemoData(actions=rng.uniform(-1, 1, (steps, 7)), states=rng.normal(size=(steps, 20)),
                    obs=obs, rewards=rewards, dones=rewards.copy(), init_index=init_index,
                    expert_seed=7, split=split)


INFO = TaskFileInfo(suite="spatial", task_index=2, task_name="pick_up_the_bowl",
                    language="pick up the bowl", bddl_file="/nonexistent/task.bddl",
                    libero_suite="libero_spatial", libero_index=2, problem_name="libero_tabletop_manipulation")


def test_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    path = tmp_path / "task_demo.hdf5"
    written = [_demo(rng, 12, "train", 0), _demo(rng, 9, "train", 1), _demo(rng, 15, "valid", 2)]
    writer = DemoFileWriter(path, INFO)
    for d in written:
        writer.add_demo(d)
    assert not path.exists() and tmp_path.joinpath("task_demo.hdf5.tmp").exists()
    writer.finish({"attempts": 4, "successes": 3})
    assert path.exists() and not tmp_path.joinpath("task_demo.hdf5.tmp").exists()
    assert is_finished_file(path)
    assert read_report(path) == {"attempts": 4, "successes": 3}
    for i, d in enumerate(written):
        back = read_demo(path, i)
        np.testing.assert_array_equal(back.actions, d.actions)
        np.testing.assert_array_equal(back.states, d.states)
        for key, value in d.obs.items():
            np.testing.assert_array_equal(back.obs[key], value)
        np.testing.assert_array_equal(back.obs["ee_pos"], d.obs["ee_states"][:, :3])
        assert (back.init_index, back.expert_seed, back.split) == (d.init_index, 7, d.split)
    s = summarise(path)
    assert s.problems == []
    assert (s.num_demos, s.total_steps, s.length_min, s.length_max) == (3, 36, 9, 15)
    assert s.masks == {"train": 2, "valid": 1}
    assert s.language == "pick up the bowl"
    assert s.image_convention == "opencv"
    assert s.obs["agentview_rgb"] == {"shape": [16, 16, 3], "dtype": "uint8"}
    assert s.tail["suite"] == "spatial" and s.tail["init_indices"] == [0, 1, 2]
    with h5py.File(path, "r") as f:
        assert f["data"].attrs["num_demos"] == 3 and f["data"].attrs["total"] == 36
        assert json.loads(f["data"].attrs["problem_info"])["language_instruction"] == "pick up the bowl"
        assert json.loads(f["data"].attrs["env_args"])["problem_name"] == "libero_tabletop_manipulation"
        assert sorted(x.decode() for x in f["mask/valid"][()]) == ["demo_2"]
        assert f["data/demo_0/robot_states"].shape == (12, 9)
        np.testing.assert_array_equal(f["data/demo_1"].attrs["init_state"], written[1].states[0])


def test_leftover_tmp_is_replaced_and_abort_leaves_nothing(tmp_path):
    path = tmp_path / "t_demo.hdf5"
    tmp_path.joinpath("t_demo.hdf5.tmp").write_bytes(b"half a file from a killed run")
    rng = np.random.default_rng(1)
    with pytest.raises(RuntimeError):
        with DemoFileWriter(path, INFO) as writer:
            writer.add_demo(_demo(rng, 5))
            raise RuntimeError("killed")
    assert not path.exists() and not tmp_file_of(path).exists()
    assert not is_finished_file(path)


def _official_like(path, rng):
    """A file shaped like LIBERO's published datasets: no tail-demos attributes, opengl images."""
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["problem_info"] = json.dumps({"problem_name": "libero_kitchen_tabletop_manipulation",
                                                 "domain_name": "robosuite",
                                                 "language_instruction": list("open the top drawer")})
        data.attrs["env_args"] = json.dumps({"type": 1, "env_name": "x"})
        data.attrs["bddl_file_name"] = "chiliocosm/bddl_files/KITCHEN_SCENE1_open_the_top_drawer.bddl"
        data.attrs["macros_image_convention"] = "opengl"
        for i, steps in enumerate((10, 11)):
            d = _demo(rng, steps)
            g = data.create_group(f"demo_{i}")
            for k, v in d.obs.items():
                g.create_dataset(f"obs/{k}", data=v)
            for k in ("actions", "states", "rewards", "dones"):
                g.create_dataset(k, data=getattr(d, k))
            g.attrs["num_samples"] = steps
        data.attrs["num_demos"] = 2
        data.attrs["total"] = 21


def test_summarise_official_layout(tmp_path, capsys):
    path = tmp_path / "official_demo.hdf5"
    _official_like(path, np.random.default_rng(2))
    s = summarise(path)
    assert s.problems == [] and s.tail == {} and s.masks == {}
    assert s.language == "open the top drawer" and s.image_convention == "opengl"
    assert (s.num_demos, s.total_steps) == (2, 21)
    assert read_demo(path, 1, images=False).init_index == -1
    assert "agentview_rgb" not in read_demo(path, 1, images=False).obs
    assert demos_cli.main(["inspect", str(path)]) == 0
    out = capsys.readouterr().out
    assert "open the top drawer" in out and "structure:  OK" in out
    assert demos_cli.main(["inspect", str(path), "--json"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["num_demos"] == 2


def test_structure_problems_are_reported(tmp_path, capsys):
    path = tmp_path / "broken.hdf5"
    _official_like(path, np.random.default_rng(3))
    with h5py.File(path, "a") as f:
        del f["data/demo_1/obs/joint_states"]
        f["data/demo_1/obs/joint_states"] = np.zeros((3, 7))
        del f["data/demo_0/dones"]
    s = summarise(path)
    assert any("joint_states has 3 steps" in p for p in s.problems)
    assert any("no dones" in p for p in s.problems)
    assert demos_cli.main(["inspect", str(path)]) == 1
    assert "problem" in capsys.readouterr().out


@pytest.mark.parametrize("make", ["text", "other_hdf5", "empty_data", "obs_not_a_group"])
def test_non_libero_files_fail_with_one_line(tmp_path, capsys, make):
    path = tmp_path / "file.hdf5"
    if make == "text":
        path.write_text("not hdf5")
    elif make == "other_hdf5":
        with h5py.File(path, "w") as f:
            f["images"] = np.zeros((2, 3))
    elif make == "empty_data":
        with h5py.File(path, "w") as f:
            f.create_group("data")
    else:
        with h5py.File(path, "w") as f:
            f["data/demo_0/actions"] = np.zeros((4, 7))
            f["data/demo_0/obs"] = np.zeros(4)
    with pytest.raises(DemoFileError):
        summarise(path)
    assert demos_cli.main(["inspect", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("tail-demos: ") and len(err.splitlines()) == 1
    assert demos_cli.main(["inspect", str(tmp_path / "missing.hdf5")]) == 2


@pytest.mark.parametrize("stored", [list("open the top drawer"), ["open", "the", "top", "drawer"]])
def test_training_reader_and_demo_reader_agree_on_a_list_valued_instruction(tmp_path, stored):
    """trainer.data reads demonstrations through this module's reader: a list-valued
    language_instruction (characters, as LIBERO's "".join reads it, or BDDL words) gives one
    string to both, and demo order, task name and image convention agree too."""
    from trainer.data import DataConfig, load_task

    path = tmp_path / "KITCHEN_SCENE1_open_the_top_drawer_demo.hdf5"
    _official_like(path, np.random.default_rng(0))
    with h5py.File(path, "a") as f:
        f["data"].attrs["problem_info"] = json.dumps({"language_instruction": stored})
    task = load_task(path, DataConfig())
    identity = read_task_identity(path)
    assert task.instruction == identity["language"] == "open the top drawer"
    assert task.name == identity["stem"] == "KITCHEN_SCENE1_open_the_top_drawer"
    assert task.flip and task.demo_keys == ["demo_0", "demo_1"]
