"""The segment training path decodes every target over exactly the window tail-serve holds,
the small preset's additions (conv stem, keypoints, forward kinematics, L1 term) are wired,
and the teacher-forced action error is what its name says."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from policy.config import preset
from policy.gmm import gmm_mode_mean
from policy.kinematics import panda_flange_pose
from policy.model import TAILPolicy
from tests.policy_fixtures import tiny_model
from trainer.data import DataConfig, SegmentDataset, collate, load_suite
from trainer.synthetic import write_task_file

SMALL_LIKE = dict(vision_stem="conv", vision_pool="cls+keypoints", keypoints=4, state_fk=True, aux_l1=1.0,
                  min_std=1e-2)


def sliding_window_actions(model, images, state, ids) -> torch.Tensor:
    """What LocalPolicy / tail-serve compute: step k decoded over steps max(0, k-7)..k."""
    with torch.no_grad():
        task = model.encode_task(ids)
        tokens = model.encode_steps(images, state, task)
        out = []
        for k in range(images.shape[1]):
            out.append(model.act_from(model.decode(tokens[:, max(0, k - model.cfg.context + 1): k + 1])))
    return torch.stack(out, 1)  # (B, T, A)


def test_segment_batch_equals_sliding_window_serving(tmp_path):
    model = tiny_model(**SMALL_LIKE)
    write_task_file(tmp_path / "s" / "t_demo.hdf5", "put the bowl on the plate", n_demos=3, steps=30,
                           image_size=32, seed=4)
    cfg = DataConfig(train_demos=3, val_demos=0)
    tasks = load_suite(tmp_path, "s", cfg)
    seg = SegmentDataset(tasks, "train", cfg, segment=6)
    assert seg.targets() == sum(len(tasks[0].actions[d]) for d in tasks[0].split["train"])
    demo = tasks[0].split["train"][0]
    n = len(tasks[0].actions[demo])
    images = torch.from_numpy(np.stack([seg.reader.window(0, tasks[0], demo, 0, n)])).permute(0, 1, 2, 5, 3, 4)
    images = images.float() / 255
    state = torch.from_numpy(tasks[0].states[demo][None])
    ids = model.tokenize([tasks[0].instruction])
    want = sliding_window_actions(model, images, state, ids)[0]               # (n, A)
    got = torch.full_like(want, float("nan"))
    items = [i for i, (t, d, _) in enumerate(seg.index) if d == demo]
    for i in items:
        raw = collate([seg[i]])
        start = int(seg.index[i][2])
        batch = {"images": raw["images"].permute(0, 1, 2, 5, 3, 4).float() / 255, "state": raw["state"],
                 "token_ids": ids, "window_index": raw["window_index"], "window_last": raw["window_last"]}
        with torch.no_grad():
            act = gmm_mode_mean(model(batch))[0]                                # (L, A)
        valid = raw["mask"][0]
        got[start: start + int(valid.sum())] = act[valid]
    assert not torch.isnan(got).any()
    assert (got - want).abs().max() < 1e-5


def test_segment_windows_hold_the_preceding_steps(tmp_path):
    write_task_file(tmp_path / "s" / "t_demo.hdf5", "x", n_demos=2, steps=20, image_size=8, seed=5)
    cfg = DataConfig(train_demos=2, val_demos=0)
    tasks = load_suite(tmp_path, "s", cfg)
    seg = SegmentDataset(tasks, "train", cfg, segment=5)
    for i in range(len(seg)):
        t, d, start = (int(v) for v in seg.index[i])
        item, states = seg[i], tasks[t].states[d]
        first = max(0, start - 7)
        for j in range(int(item["mask"].sum())):
            k = start + j
            window = item["window_index"][j, : int(item["window_last"][j]) + 1]
            np.testing.assert_array_equal(item["state"][window].numpy(), states[max(0, k - 7): k + 1])
            assert int(item["window_last"][j]) == min(k, 7) and int(window[0]) == max(0, k - 7) - first
            np.testing.assert_array_equal(item["actions"][j].numpy(), tasks[t].actions[d][k])


def test_small_preset_parts_train():
    model = tiny_model(**SMALL_LIKE).train()
    assert hasattr(model.vision, "stem") and not hasattr(model.vision, "patch_embedding")
    g = torch.Generator().manual_seed(0)
    batch = {"images": torch.rand(2, 3, 2, 3, 32, 32, generator=g), "state": torch.randn(2, 3, 9, generator=g),
             "token_ids": model.tokenize(["a", "b"]), "actions": torch.rand(2, 3, 7, generator=g) * 2 - 1}
    loss = model.loss(model(batch), batch["actions"])
    loss.backward()
    grads = {n: p.grad for n, p in model.named_parameters()}
    # a tower trained from scratch starts silent (zero projection): only the projection learns first
    assert model.vision.visual_projection.weight.abs().sum() == 0
    for name in ("vision.visual_projection.weight", "state_encoder.fc1.weight"):
        assert grads[name].abs().sum() > 0, name
    assert grads["vision.stem.convs.0.weight"].abs().sum() == 0
    assert preset("paper").vision_stem == "patch" and preset("paper").aux_l1 == 0.0  # the paper's model and loss
    assert "vision_stem" not in preset("paper").to_dict()  # paper-preset files keep their fingerprints


def test_state_standardisation_is_part_of_the_base():
    model = tiny_model(**SMALL_LIKE)
    states = torch.randn(100, 9) * torch.tensor([0.3] * 7 + [0.01, 0.01]) + 1.0
    model.state_encoder.set_statistics(states)
    feats = model.state_encoder.features(states)
    z = (feats - model.state_encoder.input_mean) / model.state_encoder.input_std
    assert z.mean(0).abs().max() < 1e-4 and (z.std(0) - 1).abs().max() < 1e-3
    assert {"state_encoder.input_mean", "state_encoder.input_std"} <= set(model.state_dict())


def test_forward_kinematics_of_the_panda():
    # the zero configuration: flange 0.088 m forward, 0.333 + 0.316 + 0.384 - 0.107 m up, pointing down
    pose = panda_flange_pose(torch.zeros(7, dtype=torch.float64)).numpy()
    np.testing.assert_allclose(pose[:3, 3], [0.088, 0.0, 0.926], atol=1e-9)
    np.testing.assert_allclose(pose[:3, 2], [0.0, 0.0, -1.0], atol=1e-9)
    q = torch.randn(5, 7, dtype=torch.float64)
    rot = panda_flange_pose(q)[:, :3, :3]
    np.testing.assert_allclose((rot @ rot.transpose(1, 2)).numpy(), np.broadcast_to(np.eye(3), (5, 3, 3)), atol=1e-9)
    # the link constants follow the joints' device (a state on the GPU; 'meta' stands in for it here)
    assert panda_flange_pose(torch.zeros(3, 7, device="meta")).shape == (3, 4, 4)


def test_state_features_without_the_flange_rotation():
    """`fk_rotation=False` (the small preset): the state and the flange position, nothing else."""
    from policy.kinematics import panda_fk_features

    q = torch.randn(4, 7)
    assert preset("small").fk_rotation is False
    model = TAILPolicy(preset("small", state_dim=9))
    states = torch.cat([q, torch.zeros(4, 2)], dim=-1)
    feats = model.state_encoder.features(states)
    assert feats.shape == (4, 12) and model.state_encoder.fc1.in_features == 12
    torch.testing.assert_close(feats[:, 9:], panda_flange_pose(q)[:, :3, 3])
    assert panda_fk_features(q).shape == (4, 12)  # with rotation: position + rotation matrix


def test_state_noise_acts_in_training_only():
    model = TAILPolicy(preset("small"))
    enc = model.state_encoder
    with torch.no_grad():
        enc.fc1.weight.normal_()
        enc.fc2.weight.normal_()
    state = torch.randn(3, 9)
    enc.eval()
    torch.testing.assert_close(enc(state), enc(state))
    enc.train()
    assert (enc(state) - enc(state)).abs().max() > 1e-3


def test_stem_keypoints_read_from_the_start():
    """`keypoint_source="stem"`: keypoints on the stem's stride-8 map, sharp and read at initialisation,
    so the first step already sends gradient into the stem (the class token's columns start at zero)."""
    model = tiny_model(**{**SMALL_LIKE, "patch_size": 16, "keypoint_source": "stem"}).train()
    vision = model.vision
    assert vision.grid.shape == (16, 2)  # (32 / 8)^2 positions, against (32 / 16)^2 for the tokens
    w = model.cfg.vision_width
    assert vision.visual_projection.weight[:, :w].abs().sum() == 0
    assert vision.visual_projection.weight[:, w:].abs().min() > 0
    g = torch.Generator().manual_seed(0)
    pixels = torch.rand(6, 3, 32, 32, generator=g)
    tokens, points = vision.embed(pixels)
    assert tokens.shape == (6, 4, w) and points.shape == (6, 4, 2) and points.abs().max() <= 1
    torch.testing.assert_close(vision(pixels), vision.forward_embedded(tokens, points))
    vision(pixels).pow(2).sum().backward()
    assert vision.keypoint_logits.weight.grad.abs().sum() > 0
    assert vision.stem.convs[0].weight.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="keypoint_source 'stem' needs"):
        preset("paper", keypoint_source="stem", vision_pool="cls+keypoints")  # CLIP's patch stem has no stride-8 map
    assert preset("paper", keypoint_source="stem").vision_pool == "cls"  # unread without pooled keypoints


def test_gripper_only_state_ignores_the_arm():
    model = tiny_model(**{**SMALL_LIKE, "state_inputs": "gripper"}).eval()
    enc = model.state_encoder
    states = torch.randn(50, 9)
    enc.set_statistics(states)
    assert enc.fc1.in_features == 2 and enc.input_mean.shape == (2,)
    moved = states.clone()
    moved[:, :7] += 1.0
    torch.testing.assert_close(enc(states), enc(moved))
    assert (enc(states[:1]) - enc(states[1:2])).abs().max() > 0


def test_task_standardisation_is_part_of_the_base(tmp_path):
    from policy.checkpoint import load_base, save_base

    model = tiny_model(task_standardise=True)
    instructions = ["bowl to plate", "bowl to stove", "cup to plate"]  # within the tiny 16-token context
    ids = model.tokenize(instructions)
    raw = model.text(ids)
    model.set_task_statistics(instructions)
    emb = model.encode_task(ids)
    assert emb.mean(0).abs().max() < 1e-5
    torch.testing.assert_close(emb.pow(2).sum(-1).mean(), torch.tensor(1.0))
    # the raw embeddings differ by a small fraction of their norm; standardised, by about one
    spread = lambda e: float((e - e.mean(0)).norm(dim=-1).mean().detach() / e.norm(dim=-1).mean().detach())  # noqa: E731
    assert spread(raw) < spread(emb)
    save_base(tmp_path / "base.safetensors", model)
    again, _ = load_base(tmp_path / "base.safetensors")
    torch.testing.assert_close(again.encode_task(ids), emb)
