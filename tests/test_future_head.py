"""The training-only heads (FutureHead: each target's next actions; WaypointHead: each frame's
next grasp and release) and state dropout: their targets, their terms in the objective, and a
base that carries them still acts (and serves) from its GMM alone."""
from __future__ import annotations

import numpy as np
import torch

from policy.checkpoint import load_base, save_base
from policy.config import preset
from tests.policy_fixtures import tiny_model
from trainer.data import DataConfig, SegmentDataset, WindowDataset, collate, load_suite
from trainer.synthetic import write_task_file

SMALL_LIKE = dict(vision_stem="conv", vision_pool="cls+keypoints", keypoints=4, keypoint_source="stem",
                  patch_size=16, state_fk=True, aux_l1=1.0, min_std=1e-2)


def test_each_target_carries_its_next_actions(tmp_path):
    write_task_file(tmp_path / "s" / "t_demo.hdf5", "x", n_demos=2, steps=13, image_size=8, seed=5)
    cfg = DataConfig(train_demos=2, val_demos=0, future=4)
    tasks = load_suite(tmp_path, "s", cfg)
    for data in (SegmentDataset(tasks, "train", cfg, segment=5), WindowDataset(tasks, "train", cfg)):
        for i in range(len(data)):
            t, d, start = (int(v) for v in data.index[i])
            item, actions = data[i], tasks[t].actions[d]
            assert item["future"].shape == (len(item["mask"]), 4, 7)
            for j in range(len(item["mask"])):
                for k in range(4):
                    step = start + j + 1 + k
                    want = bool(item["mask"][j]) and step < len(actions)
                    assert bool(item["future_mask"][j, k]) == want
                    if want:
                        np.testing.assert_array_equal(item["future"][j, k].numpy(), actions[step])
    assert "future" not in SegmentDataset(tasks, "train", DataConfig(train_demos=2, val_demos=0))[0]


def test_data_config_follows_the_model():
    cfg = DataConfig().for_model(preset("small", future_steps=6, context=4))
    assert (cfg.window, cfg.future) == (4, 6)
    assert DataConfig().for_model(preset("small")).future == 0


def _batch(model, seed=0):
    g = torch.Generator().manual_seed(seed)
    B, T, k = 2, 3, model.cfg.future_steps
    return {"images": torch.rand(B, T, 2, 3, 32, 32, generator=g), "state": torch.randn(B, T, 9, generator=g),
            "token_ids": model.tokenize(["a", "b"]), "actions": torch.rand(B, T, 7, generator=g) * 2 - 1,
            "mask": torch.ones(B, T, dtype=torch.bool), "future": torch.rand(B, T, k, 7, generator=g) * 2 - 1,
            "future_mask": torch.rand(B, T, k, generator=g) > 0.3}


def test_objective_adds_the_weighted_future_l1_and_it_reaches_the_image_pathway():
    model = tiny_model(**SMALL_LIKE, future_steps=3, future_weight=2.0).train()
    model.dropout = 0.0
    batch = _batch(model)
    torch.manual_seed(0)
    loss, dist = model.objective(batch)
    torch.manual_seed(0)
    _, future, _ = model(batch, future=True)
    m = batch["future_mask"].float()
    l1 = ((future - batch["future"]).abs().mean(-1) * m).sum() / m.sum()
    torch.manual_seed(0)
    bc = model.loss(model(batch), batch["actions"], batch["mask"])
    assert torch.allclose(loss, bc + 2.0 * l1, atol=1e-5)
    # the future term alone moves the image pathway's keypoints (their conv reads the stem)
    model.zero_grad()
    (l1 * 2.0).backward()
    assert model.vision.keypoint_logits.weight.grad.abs().sum() > 0
    assert model.future.mlp[0].weight.grad.abs().sum() > 0


def test_a_batch_without_future_targets_is_the_plain_loss():
    model = tiny_model(**SMALL_LIKE, future_steps=3).eval()
    batch = {k: v for k, v in _batch(model).items() if not k.startswith("future")}
    loss, dist = model.objective(batch)
    assert torch.allclose(loss, model.loss(model(batch), batch["actions"], batch["mask"]))


def test_a_base_with_the_head_round_trips_and_acts_as_before(tmp_path):
    model = tiny_model(**SMALL_LIKE, future_steps=3).eval()
    batch = _batch(model)
    path = tmp_path / "base.safetensors"
    save_base(path, model)
    loaded, _ = load_base(path)
    assert loaded.cfg.future_steps == 3 and loaded.future is not None
    with torch.no_grad():
        assert torch.equal(loaded.act_from(loaded(batch)), model.act_from(model(batch)))
    # a config without the head keeps the fingerprint of the files written before it existed
    assert "future_steps" not in preset("small").to_dict()


def test_pretraining_further_adds_the_head_and_keeps_every_weight():
    import pytest

    from trainer.commands import with_overrides

    model = tiny_model(**SMALL_LIKE).eval()
    batch = _batch(tiny_model(**SMALL_LIKE, future_steps=2))
    grown = with_overrides(model, {"future_steps": 2, "state_noise": 0.3})
    assert grown.future is not None and grown.cfg.state_noise == 0.3
    with torch.no_grad():
        assert torch.equal(grown.act_from(grown(batch)), model.act_from(model(batch)))
    assert with_overrides(grown, {"future_steps": 0}).future is None
    with pytest.raises(ValueError, match="n_embd"):
        with_overrides(model, {"n_embd": 64})


def test_state_dropout_blanks_whole_windows_in_training_only():
    model = tiny_model(**SMALL_LIKE, state_dropout=0.5)
    enc = model.state_encoder
    state = torch.randn(64, 5, 9)
    blank = enc.fc2(torch.relu(enc.fc1(torch.zeros(enc.fc1.in_features))))  # the mean state's features
    enc.train()
    torch.manual_seed(0)
    out = enc(state)
    dropped = (out - blank).abs().amax(dim=(1, 2)) < 1e-6  # (64,): every step of the window, or none
    assert 16 < int(dropped.sum()) < 48
    kept = ~dropped
    assert ((out[kept] - blank).abs().amax(-1) > 1e-4).all()
    enc.eval()
    assert not ((enc(state) - blank).abs().amax(dim=(1, 2)) < 1e-6).any()


def test_hand_waypoints_are_the_flange_at_the_next_close_and_open():
    from policy.kinematics import panda_flange_pose
    from trainer.data import hand_waypoints

    T = 12
    states = np.random.default_rng(0).normal(size=(T, 9)).astype(np.float32) * 0.3
    actions = np.zeros((T, 7), np.float32)
    actions[:, 6] = -1
    actions[4:9, 6] = 1  # closes at step 4, opens at step 9
    way, there = hand_waypoints(states, actions)
    pos = panda_flange_pose(torch.from_numpy(states[:, :7]).double())[:, :3, 3].numpy() * 10
    for t in range(T):
        assert there[t, 0] == (t <= 4) and there[t, 1] == (t <= 9)
        if t <= 4:
            np.testing.assert_allclose(way[t, 0], pos[4], rtol=1e-5)
        if t <= 9:
            np.testing.assert_allclose(way[t, 1], pos[9], rtol=1e-5)


def test_each_frame_carries_its_waypoints(tmp_path):
    from trainer.data import hand_waypoints

    write_task_file(tmp_path / "s" / "t_demo.hdf5", "x", n_demos=2, steps=13, image_size=8, seed=5)
    cfg = DataConfig(train_demos=2, val_demos=0, waypoints=True)
    tasks = load_suite(tmp_path, "s", cfg)
    for data in (SegmentDataset(tasks, "train", cfg, segment=5), WindowDataset(tasks, "train", cfg)):
        for i in range(len(data)):
            t, d, start = (int(v) for v in data.index[i])
            item = data[i]
            way, there = hand_waypoints(tasks[t].states[d], tasks[t].actions[d])
            n = len(tasks[t].actions[d])
            first = max(0, start - 7) if isinstance(data, SegmentDataset) else start
            assert item["waypoints"].shape == (len(item["images"]), 2, 3)
            for f in range(len(item["images"])):
                step = first + f
                if step < min(n, start + len(item["mask"])):
                    np.testing.assert_array_equal(item["waypoints"][f].numpy(), way[step])
                    assert item["waypoint_mask"][f].tolist() == there[step].tolist()
                else:  # padding: never a target
                    assert not item["waypoint_mask"][f].any()


def test_the_waypoint_term_reaches_the_image_pathway_without_the_state():
    model = tiny_model(**SMALL_LIKE, waypoint_weight=3.0).train()
    batch = _batch(model)
    g = torch.Generator().manual_seed(2)
    batch = {k: v for k, v in batch.items() if not k.startswith("future")}
    batch["waypoints"] = torch.randn(2, 3, 2, 3, generator=g)
    batch["waypoint_mask"] = torch.rand(2, 3, 2, generator=g) > 0.3
    torch.manual_seed(0)
    loss, _ = model.objective(batch)
    torch.manual_seed(0)
    dist, _, way = model(batch, waypoints=True)
    bc = model.loss(dist, batch["actions"], batch["mask"])
    m = batch["waypoint_mask"].float()
    l1 = ((way - batch["waypoints"]).abs().mean(-1) * m).sum() / m.sum()
    assert torch.allclose(loss, bc + 3.0 * l1, atol=1e-5)
    model.zero_grad()
    l1.backward()
    assert model.vision.keypoint_logits.weight.grad.abs().sum() > 0
    assert model.text.token_embedding.weight.grad.abs().sum() > 0  # it hears which bowl is meant
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in model.state_encoder.parameters())
