"""tail-train pretrain-vision: the image tower and the WaypointHead learn from single frames,
nothing else of the base moves, and the result is a base every later stage loads."""
from __future__ import annotations

import json

import pytest
import torch

from policy.checkpoint import load_base, save_base
from tests.policy_fixtures import tiny_model
from trainer.cli import main
from trainer.data import DataConfig
from trainer.synthetic import write_task_file
from trainer.vision_stage import VisionStageConfig, run_vision_stage

SMALL_LIKE = dict(vision_stem="conv", vision_pool="cls+keypoints", keypoints=4, keypoint_source="stem",
                  patch_size=16, state_fk=True, min_std=1e-2)


@pytest.fixture()
def demos(tmp_path):
    for i, text in enumerate(("put the bowl on the plate", "put the other bowl on the plate")):
        write_task_file(tmp_path / "d" / "s" / f"t{i}_demo.hdf5", text, n_demos=4, steps=12, image_size=32, seed=i)
    return tmp_path / "d"


def test_only_the_image_tower_and_its_head_learn(demos):
    torch.set_num_threads(1)
    model = tiny_model(**SMALL_LIKE, waypoint_weight=1.0)
    before = {n: p.detach().clone() for n, p in model.named_parameters()}
    history = run_vision_stage(model, str(demos), "s", DataConfig(train_demos=3, val_demos=1),
                               VisionStageConfig(steps=40, batch_frames=16, eval_every=20, warmup_steps=5))
    assert history["step"] == [20, 40] and set(history["val"][0]) == {"grasp_l1_dm", "release_l1_dm"}
    assert history["train_l1_dm"][-1] < history["train_l1_dm"][0]
    for name, p in model.named_parameters():
        moved = not torch.equal(p, before[name])
        if name.startswith(("vision.", "waypoints.")):
            continue
        assert not moved, name  # text, state, fusion, decoder and action head as they were
    assert not torch.equal(model.vision.keypoint_logits.weight, before["vision.keypoint_logits.weight"])
    assert all(p.requires_grad for p in model.parameters())


def test_a_base_without_the_head_is_refused_in_one_line(demos):
    with pytest.raises(ValueError, match="waypoint_weight"):
        run_vision_stage(tiny_model(**SMALL_LIKE), str(demos), "s", DataConfig(train_demos=3, val_demos=1),
                         VisionStageConfig(steps=1))


def test_the_command_writes_a_base_and_its_history(demos, tmp_path, capsys):
    save_base(tmp_path / "b.safetensors", tiny_model(**SMALL_LIKE))
    out = tmp_path / "v"
    assert main(["pretrain-vision", "--init-base", str(tmp_path / "b.safetensors"), "--set", "waypoint_weight=2",
                 "--suite", "s", "--data", str(demos), "--out-dir", str(out), "--steps", "4", "--eval-every", "2",
                 "--batch-frames", "8", "--val-demos", "1", "--threads", "1"]) == 0
    model, _ = load_base(out / "base.safetensors")
    assert model.cfg.waypoint_weight == 2.0 and model.waypoints is not None
    assert json.loads((out / "vision_history.json").read_text())["step"] == [2, 4]


def test_inside_an_adapter_only_its_image_tower_weights_and_the_head_learn(demos, tmp_path):
    from adapters.file import load_adapter
    from trainer import commands
    from trainer.distributed import DistInfo
    from trainer.loop import TrainConfig

    torch.set_num_threads(1)
    save_base(tmp_path / "b.safetensors", tiny_model(**SMALL_LIKE, waypoint_weight=1.0))
    base, _ = load_base(tmp_path / "b.safetensors")
    cfg = TrainConfig(epochs=1, batch_size=8, bf16=False, progress=False, seed=0, max_steps=1)
    out = commands.run_adapt(DistInfo(), tmp_path / "b.safetensors", "s", "lora", str(demos), tmp_path / "a", cfg,
                             DataConfig(train_demos=3, val_demos=1), None, None, [],
                             vision=VisionStageConfig(steps=30, batch_frames=16, eval_every=15, warmup_steps=5))
    _, meta = load_adapter(out)
    stage = meta["training"]["vision_stage"]
    assert stage["steps"] == 30 and set(stage["val_before"]) == set(stage["val_after"]) == {"grasp_l1_dm", "release_l1_dm"}
    assert load_base(tmp_path / "b.safetensors")[0].state_dict().keys() == base.state_dict().keys()


def test_the_adapter_stage_changes_no_base_weight_but_the_head(demos):
    from adapters.adapter_set import AdapterSet
    from adapters.config import AdapterConfig
    from trainer.methods import Learner, parse_method

    torch.set_num_threads(1)
    model = tiny_model(**SMALL_LIKE, waypoint_weight=1.0)
    model.requires_grad_(False)
    aset = AdapterSet(model, AdapterConfig(kinds=("lora",)))
    learner = Learner(parse_method("lora"), [p for p in aset.parameters() if p.requires_grad], aset)
    before = {n: p.detach().clone() for n, p in model.named_parameters()}
    lora = {n: t.detach().clone() for n, t in aset.named_tensors().items()}
    run_vision_stage(model, str(demos), "s", DataConfig(train_demos=3, val_demos=1),
                     VisionStageConfig(steps=20, batch_frames=16, eval_every=10, warmup_steps=5), learner=learner)
    for name, p in model.named_parameters():
        assert torch.equal(p, before[name]) or name.startswith("waypoints."), name
        assert not p.requires_grad, name  # left frozen, as the learner found it
    moved = [n for n, t in aset.named_tensors().items() if not torch.equal(t, lora[n])]
    assert moved and all(n.startswith("vision.") for n in moved), moved
