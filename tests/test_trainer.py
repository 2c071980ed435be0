"""Trainer: data windows, augmentations, FWT/BWT, and one epoch of every method."""
from __future__ import annotations

import json
import math

import h5py
import numpy as np
import pytest
import torch

from trainer import commands
from trainer.augment import AugmentConfig, augment
from trainer.data import DataConfig, DataError, SegmentDataset, WindowDataset, load_suite
from trainer.distributed import DistInfo
from trainer.loop import TrainConfig, plan_epoch
from trainer.methods import MethodError, parse_method
from trainer.metrics import bwt, fwt, markdown_table, summary
from trainer.synthetic import write_suite, write_task_file

TINY = dict(image_size=32, patch_size=16, vision_width=32, vision_layers=1, vision_heads=2, text_width=32,
            text_layers=1, text_heads=2, embed_dim=32, state_width=16, film_hidden=16, n_embd=32, n_layer=2,
            n_head=2, head_hidden=32, dropout=0.0)
ALL_METHODS = ["lora", "prefix", "bottleneck", "roboadapter", "lora+prefix+bottleneck", "fpf", "fft", "er", "ewc", "packnet"]


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    old = torch.get_num_threads()
    torch.set_num_threads(1)  # 2 shared cores: one thread is several times faster for tiny models
    yield
    torch.set_num_threads(old)


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    root = tmp_path_factory.mktemp("demos")
    for suite in ("kitchen", "spatial", "goal"):
        write_suite(root, suite, n_tasks=2, n_demos=4, steps=8, image_size=32, seed=hash(suite) % 100)
    return root


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    path = tmp_path_factory.mktemp("base") / "base.safetensors"
    commands.run_init("small", TINY, path, seed=0)
    return path


# -- data ----------------------------------------------------------------------------------
def test_windows_split_flip_and_padding(tmp_path):
    path = write_task_file(tmp_path / "s" / "t_demo.hdf5", "put the bowl on the plate", n_demos=6, steps=10,
                           image_size=16, seed=1)
    with h5py.File(path, "r") as f:
        first = f["data/demo_0/obs/agentview_rgb"][0]
        n0 = f["data/demo_0/actions"].shape[0]
        act0 = f["data/demo_0/actions"][()]
    tasks = load_suite(tmp_path, "s", DataConfig(train_demos=4, val_demos=2))
    t = tasks[0]
    assert t.instruction == "put the bowl on the plate" and t.flip  # opengl: stored upside down
    assert t.split == {"train": [0, 1, 2, 3], "val": [4, 5]}
    ds = WindowDataset(tasks, "train", DataConfig(window=8))
    item = ds[0]
    assert item["images"].shape == (8, 2, 16, 16, 3) and item["state"].shape == (8, 9)
    assert np.array_equal(item["images"][0, 0].numpy(), first[::-1])  # flipped right side up
    last = ds[n0 - 1]  # the window starting at the demo's last step: 1 valid step, padded
    assert last["mask"].tolist() == [True] + [False] * 7
    assert np.allclose(last["actions"][0].numpy(), act0[-1])
    assert len(ds) == sum(len(t.actions[d]) for d in t.split["train"])


def test_other_layout_is_another_demo_of_the_task_at_the_same_steps(tmp_path):
    """The layout reliance's counterfactual: the same task and time, another demonstration."""
    write_task_file(tmp_path / "s" / "t_demo.hdf5", "put the bowl on the plate", n_demos=6, steps=10,
                    image_size=16, seed=1)
    tasks = load_suite(tmp_path, "s", DataConfig(train_demos=4, val_demos=2))
    ds = SegmentDataset(tasks, "val", DataConfig(window=8))
    for i in range(len(ds)):
        ti, d, start = (int(x) for x in ds.index[i])
        other = ds.other_layout(i)
        expected = ds.item_at(ti, 5 if d == 4 else 4, start)  # the split's other demo
        assert torch.equal(other["images"], expected["images"]) and not torch.equal(other["images"], ds[i]["images"])
    alone = SegmentDataset(load_suite(tmp_path, "s", DataConfig(train_demos=5, val_demos=1)), "val", DataConfig())
    assert alone.other_layout(0) is None  # one demo: no other layout to swap in


def test_mask_split_and_opencv(tmp_path):
    write_task_file(tmp_path / "t_demo.hdf5", "x", n_demos=5, steps=6, image_size=8, seed=2, opencv=True,
                    with_mask=True)
    t = load_suite(tmp_path, None, DataConfig())[0]
    assert not t.flip and t.split == {"train": [0, 1, 2, 3], "val": [4]}


def test_bad_data_says_why(tmp_path):
    with pytest.raises(DataError, match="no .hdf5"):
        load_suite(tmp_path, "spatial", DataConfig())
    (tmp_path / "bad_demo.hdf5").write_bytes(b"not hdf5")
    with pytest.raises(DataError, match="not an HDF5 file"):
        load_suite(tmp_path, None, DataConfig())
    # the trainer and tail-demos inspect read through one opener (sim_client.hdf5_io.open_demos)
    from sim_client.demos.summary import summarise
    from sim_client.hdf5_io import DemoFileError

    with h5py.File(tmp_path / "bad_demo.hdf5", "w") as f:
        f.create_group("other")
    with pytest.raises(DataError, match="no 'data' group") as trainer_err:
        load_suite(tmp_path, None, DataConfig())
    with pytest.raises(DemoFileError) as inspect_err:
        summarise(tmp_path / "bad_demo.hdf5")
    assert str(trainer_err.value) == str(inspect_err.value)


def test_bounded_image_cache(tmp_path):
    write_task_file(tmp_path / "t_demo.hdf5", "x", n_demos=4, steps=10, image_size=16, seed=3)
    tasks = load_suite(tmp_path, None, DataConfig())
    per_demo = 2 * 16 * 16 * 3 * 12  # at most 12 steps per synthetic demo
    ds = WindowDataset(tasks, "train", DataConfig(image_cache_bytes=per_demo))
    for i in range(len(ds)):
        ds[i]
    assert ds.reader.used <= per_demo and len(ds.reader.files) == 1  # one handle, opened once


# -- augmentations ---------------------------------------------------------------------------
def test_augment_shapes_identity_and_rank_slices():
    x = torch.rand(4, 3, 2, 3, 24, 24)
    off = AugmentConfig(color_p=0, affine_p=0, erase_p=0)
    assert torch.allclose(augment(x, off, torch.Generator().manual_seed(0)), x, atol=1e-5)
    y = augment(x, AugmentConfig(), torch.Generator().manual_seed(1))
    assert y.shape == x.shape and y.min() >= 0 and y.max() <= 1 and not torch.allclose(y, x)
    # a rank holding samples 2..3 of the global batch gets exactly those samples' augmentations
    half = augment(x[2:], AugmentConfig(), torch.Generator().manual_seed(1), global_batch=4, offset=2)
    assert torch.allclose(half, y[2:])
    # the same parameters across a window's time steps
    same = x[:, :1].expand(4, 3, 2, 3, 24, 24).contiguous()
    z = augment(same, AugmentConfig(), torch.Generator().manual_seed(2))
    assert torch.allclose(z[:, 0], z[:, 2])


def test_augment_probabilities():
    x = torch.rand(400, 1, 1, 3, 8, 8)
    only_erase = AugmentConfig(color_p=0, affine_p=0, erase_p=0.1)
    y = augment(x, only_erase, torch.Generator().manual_seed(3))
    changed = (y != x).flatten(1).any(1).float().mean().item()
    assert 0.05 < changed < 0.16
    only_color = AugmentConfig(color_p=0.9, affine_p=0, erase_p=0)
    y = augment(x, only_color, torch.Generator().manual_seed(4))
    changed = ((y - x).abs().flatten(1).max(1).values > 1e-4).float().mean().item()
    assert 0.84 < changed < 0.96


def test_augment_geometry_none_leaves_every_pixel_where_it_was():
    x = torch.zeros(64, 1, 1, 3, 16, 16)
    x[..., 5, 9] = 1.0                       # one white pixel per image
    for geometry, moved_expected in (("none", False), ("shift", True)):
        cfg = AugmentConfig(geometry=geometry, affine_p=1.0, erase_p=0)
        y = augment(x, cfg, torch.Generator().manual_seed(5))
        brightest = y.sum(3).flatten(1).argmax(1)           # per image, the brightest pixel
        moved = (brightest != 5 * 16 + 9).any().item()
        assert moved == moved_expected, geometry


# -- metrics ---------------------------------------------------------------------------------
def test_fwt_bwt_hand_made_matrix():
    curves = [[0.2, 0.6, 0.5], [0.1, 0.4], [0.3, 0.8, 0.7]]
    # row k: the kept model of stage k on suites 0..k
    success = [[0.6], [0.5, 0.4], [0.3, 0.2, 0.8]]
    assert fwt(curves) == [0.6, 0.4, 0.8]
    b = bwt(success, fwt(curves))
    assert b[0] is None
    assert math.isclose(b[1], 0.5 - 0.6)
    assert math.isclose(b[2], ((0.3 - 0.6) + (0.2 - 0.4)) / 2)
    s = summary(curves, success)
    assert math.isclose(s["fwt_mean"], 0.6) and math.isclose(s["bwt_mean"], (-0.1 - 0.25) / 2)
    no_forgetting = [[0.6], [0.6, 0.4], [0.6, 0.4, 0.8]]
    assert bwt(no_forgetting, fwt(curves))[1:] == [0.0, 0.0]
    table = markdown_table(["a", "b", "c"], {"lora": s})
    assert "| lora | 0.60 | - | 0.40 | -0.10 | 0.80 | -0.25 | 0.60 | -0.17 |" in table


def test_replay_checks_compare_backward_evaluations_with_the_kept_ones():
    from trainer.report import episode_counts, replay_checks

    def rec(suite, wins, digests, artefact="x"):
        return {"suite": suite, "successes": wins, "episodes": len(digests), "actions_sha256": digests,
                "artefact": artefact}
    s0 = {"eval_epochs": [2, 4], "best_epoch": 4, "evals": [rec("goal", 0, ["a", "b"]), rec("goal", 1, ["c", "d"])]}
    same = {"eval_epochs": [2], "best_epoch": 2, "evals": [rec("spatial", 0, ["e", "f"]), rec("goal", 1, ["c", "d"], "goal.st")]}
    moved = {"eval_epochs": [2], "best_epoch": 2, "evals": [rec("spatial", 0, ["e", "f"]), rec("goal", 0, ["c", "z"])]}
    assert replay_checks([s0, same], ["goal", "spatial"]) == [
        {"stage": "spatial", "suite": "goal", "artefact": "goal.st", "successes": 1, "episodes": 2,
         "kept_successes": 1, "identical_actions": True}]
    assert replay_checks([s0, moved], ["goal", "spatial"])[0]["identical_actions"] is False
    assert episode_counts([s0, same]) == {"evaluations": 4, "episodes": 8, "successes": 2}


# -- methods -----------------------------------------------------------------------------------
def test_method_names():
    assert parse_method("LoRA+prefix").name == "lora+prefix"
    assert parse_method("fpf").uses_adapter and not parse_method("fft").uses_adapter
    for bad in ("lora+lora", "dora", ""):
        with pytest.raises(MethodError):
            parse_method(bad)


def test_adapter_lr_applies_to_frozen_base_methods_only(demos, base):
    from policy.checkpoint import load_base
    from trainer.loop import TrainingLoop

    cfg = TrainConfig(epochs=1, lr=1e-4, adapter_lr=1e-3, progress=False)
    tasks = load_suite(demos, "spatial", DataConfig())
    train = WindowDataset(tasks, "train", DataConfig())
    lrs = {}
    for name in ("lora", "fpf", "fft", "ewc"):
        model, _ = load_base(base)
        learner = parse_method(name).learner(model, 0, None, torch.Generator().manual_seed(0))
        loop = TrainingLoop(model, learner, train, cfg, DistInfo(), [t.instruction for t in tasks])
        lrs[name] = loop.lr
    assert lrs == {"lora": 1e-3, "fpf": 1e-3, "fft": 1e-4, "ewc": 1e-4}


def test_er_batches_are_half_replay():
    batches = plan_epoch(10, 4, seed=0, epoch=0, n_replay=30)
    assert sum(len(b) for b in batches) == 20
    for b in batches:
        new = [i for i in b if i < 10]
        assert len(new) == len(b) // 2 and all(10 <= i < 40 for i in b if i >= 10)
    assert sorted(i for b in batches for i in b if i < 10) == list(range(10))


@pytest.mark.parametrize("method", ALL_METHODS)
def test_one_epoch_each_method_writes_a_loadable_artefact(method, demos, base, tmp_path):
    from adapters import AdapterWeights
    from adapters.file import load_adapter
    from policy.checkpoint import load_base

    cfg = TrainConfig(epochs=1, batch_size=16, bf16=False, progress=False, seed=0)
    out = commands.run_adapt(DistInfo(), base, "spatial", method, str(demos), tmp_path, cfg, DataConfig(),
                             None, None, ["kitchen"] if method == "er" else [])
    assert out == tmp_path / "spatial.safetensors" and out.exists()
    model, fp = load_base(base)
    if parse_method(method).uses_adapter:
        tensors, meta = load_adapter(out, base_fingerprint=fp)
        assert meta["suite"] == "spatial" and [t["instruction"] for t in meta["tasks"]] == \
            ["spatial synthetic task 0", "spatial synthetic task 1"]
        adapter = AdapterWeights.from_tensors(tensors)
    else:
        model, _ = load_base(out)
        adapter = None
    batch = {"images": torch.rand(1, 2, 2, 3, 32, 32), "state": torch.zeros(1, 2, 9),
             "token_ids": model.tokenize(["spatial synthetic task 0"])}
    action = model.act_from(model(batch, adapter=adapter))
    assert action.shape == (1, 7) and torch.isfinite(action).all()
    if method in ("ewc", "packnet"):
        assert (tmp_path / "spatial.method-state").exists()


def test_adapt_scores_every_k_epochs_and_the_last(demos, base, tmp_path, monkeypatch):
    from adapters.file import load_adapter

    seen = []
    record = commands.EpochMetrics.record

    def spy(self, loop, epoch, train_loss, seconds, label, scored=True):
        seen.append(scored)
        record(self, loop, epoch, train_loss, seconds, label, scored)
        if not scored:
            assert self.history["val_loss"][-1] is None and self.history["train_loss"][-1] == train_loss

    monkeypatch.setattr(commands.EpochMetrics, "record", spy)
    cfg = TrainConfig(epochs=5, batch_size=16, bf16=False, progress=False, seed=0, max_steps=None)
    out = commands.run_adapt(DistInfo(), base, "spatial", "lora", str(demos), tmp_path, cfg, DataConfig(),
                             None, None, [], score_every=2)
    assert seen == [False, True, False, True, True]
    _, meta = load_adapter(out)
    assert meta["metrics"]["epochs_done"] == 5 and meta["metrics"]["val_action_error"] is not None


def test_pretrain_writes_base_with_merged_encoder_lora(demos, tmp_path):
    from policy.checkpoint import load_base

    cfg = TrainConfig(epochs=1, batch_size=16, bf16=False, progress=False, max_steps=2)
    res = commands.run_pretrain(DistInfo(), "kitchen", str(demos), "small", TINY, tmp_path, cfg, DataConfig())
    model, fp = load_base(tmp_path / "base.safetensors")
    assert fp == res["fingerprint"] and res["merged_lora_sites"] == 2 * 2  # q, v in 1 vision + 1 text layer
    meta = json.loads((tmp_path / "pretrain.json").read_text())
    assert meta["steps"] == 2 and len(meta["train_loss"]) == 1
    # how far actions move with frozen frames / another instruction: measured every epoch
    assert len(meta["image_reliance"]) == len(meta["layout_reliance"]) == len(meta["instruction_reliance"]) == 1
    assert meta["image_reliance"][0] >= 0 and meta["instruction_reliance"][0] >= 0


def test_cli_errors_are_one_line(demos, base, tmp_path, capsys):
    from trainer.cli import main

    assert main(["adapt", "--base", str(base), "--suite", "spatial", "--method", "dora", "--data", str(demos),
                 "--out-dir", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("tail-train adapt: unknown method 'dora'") and "\n" not in err
    assert main(["adapt", "--base", str(tmp_path / "nope.safetensors"), "--suite", "spatial", "--method", "lora",
                 "--data", str(demos), "--out-dir", str(tmp_path)]) == 2
    assert main(["continual", "--suites", "spatial", "--methods", "lora", "--data", str(demos),
                 "--out-dir", str(tmp_path / "cl")]) == 2
    assert "no base model" in capsys.readouterr().err


@pytest.mark.parametrize("native", [True, False])
def test_bf16_autocast_only_where_the_cpu_has_native_bf16(native, monkeypatch):
    from policy.config import preset
    from trainer.loop import bf16_helps

    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: native)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False)
    assert bf16_helps(preset("paper"), torch.device("cpu")) is native   # emulated bf16: 6.6x slower steps here
    assert bf16_helps(preset("small"), torch.device("cpu")) is False    # too narrow to gain either way


def test_quickstart_report_names_only_files_that_exist(tmp_path):
    from types import SimpleNamespace

    from trainer.quickstart_report import format_report

    base = tmp_path / "base" / "base.safetensors"
    base.parent.mkdir()
    plan = SimpleNamespace(timings={"demos": 1.0}, work=tmp_path, base=base, adapters=tmp_path / "adapters",
                           versions=tmp_path / "versions")
    live = {"timeline": [], "summary": None, "rounds": [], "serve_events": [], "mcap_dir": tmp_path / "episodes"}
    assert "base's training" not in format_report(plan, live)   # a base without its training record
    (base.parent / "pretrain.json").write_text("{}")
    assert f"base's training  {base.parent / 'pretrain.json'}" in format_report(plan, live)


def test_adapt_refuses_to_replace_an_adapter_without_force_and_says_what_it_wrote(demos, base, tmp_path, capsys):
    from adapters.file import load_adapter
    from trainer.cli import main

    shipped = tmp_path / "spatial.safetensors"
    shipped.write_bytes(b"the shipped adapter")
    args = ["adapt", "--base", str(base), "--suite", "spatial", "--method", "lora", "--data", str(demos),
            "--out-dir", str(tmp_path), "--epochs", "1", "--max-steps", "1", "--batch-size", "4", "--no-progress"]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"tail-train adapt: {shipped} already exists; pass --force") and "\n" not in err
    assert shipped.read_bytes() == b"the shipped adapter"  # refused before any training
    assert main([*args, "--force"]) == 0
    err = capsys.readouterr().err
    assert f"wrote {shipped} (replaced the file that was there: --force)" in err
    assert load_adapter(shipped)[1]["suite"] == "spatial"


def test_an_empty_validation_split_warns_once_and_never_prints_nan(demos, base, tmp_path, capsys):
    from adapters.file import load_adapter
    from trainer.cli import main

    assert main(["adapt", "--base", str(base), "--suite", "spatial", "--method", "lora", "--data", str(demos),
                 "--out-dir", str(tmp_path), "--epochs", "2", "--max-steps", "2", "--batch-size", "4",
                 "--no-progress", "--val-demos", "0"]) == 0
    err = capsys.readouterr().err
    assert err.count("no validation demos") == 1 and "nan" not in err.lower()
    assert "val -;" in err
    assert load_adapter(tmp_path / "spatial.safetensors")[1]["metrics"]["val_loss"] is None
    # the curriculum without simulation has nothing else to choose its kept epoch by: refused
    assert main(["continual", "--suites", "spatial", "--methods", "lora", "--data", str(demos), "--base", str(base),
                 "--out-dir", str(tmp_path / "cl"), "--eval-episodes", "0", "--val-demos", "0", "--epochs", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("tail-train continual: spatial: no validation demos") and "\n" not in err


def test_the_quickstarts_refine_run_replaces_its_own_first_file_and_only_that_run(tmp_path, monkeypatch):
    from trainer import quickstart

    runs = []

    class Finished:  # a tail-train process that printed nothing and exited 0
        stdout, returncode = iter(()), 0

        def __init__(self, cmd, **kwargs):
            runs.append(cmd)

        def wait(self):
            return 0

    monkeypatch.setattr(quickstart.subprocess, "Popen", Finished)
    plan = quickstart.Plan(work=tmp_path)
    quickstart.AdapterTraining(plan).run()
    first, refine = runs
    assert "--force" not in first  # the first run writes into a fresh folder
    assert refine[refine.index("--init-from") + 1] == str(plan.adapters / "spatial.safetensors") and "--force" in refine


def test_adapt_keeps_each_snapshot_out_of_the_served_folder(demos, base, tmp_path):
    from adapters.file import load_adapter

    cfg = TrainConfig(epochs=3, batch_size=16, bf16=False, progress=False, seed=0, max_steps=None)
    out = commands.run_adapt(DistInfo(), base, "spatial", "lora", str(demos), tmp_path, cfg, DataConfig(),
                             None, 1, [])
    kept = sorted(p.name for p in (tmp_path / "snapshots").iterdir())
    assert kept == ["spatial-e001.safetensors", "spatial-e002.safetensors"]  # the last epoch is the file itself
    assert sorted(p.name for p in tmp_path.glob("*.safetensors")) == ["spatial.safetensors"]
    first, meta = load_adapter(tmp_path / "snapshots" / kept[0])
    assert meta["adapter_id"] == "spatial" and meta["metrics"]["epoch"] == 1
    assert load_adapter(out)[1]["metrics"]["epochs_done"] == 3


def test_the_adapt_log_names_the_training_settings_a_base_carries():
    import dataclasses

    from policy.config import PolicyConfig

    assert commands.training_settings(PolicyConfig()) == ""
    note = commands.training_settings(dataclasses.replace(PolicyConfig(), state_fk=True, state_dropout=0.5,
                                                          future_steps=16))
    assert note == "; trains with the base's state_dropout=0.5, future_steps=16"
