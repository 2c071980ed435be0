import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from policy.checkpoint import CheckpointError, load_base, save_base
from policy.config import PolicyConfig, preset
from policy.model import TAILPolicy
from policy.tokenizer import CLIPTokenizer
from tests.policy_fixtures import tiny_batch, tiny_model

GOLDEN = Path(__file__).parent / "golden"


def test_paper_preset_matches_table_4():
    with torch.device("meta"):
        m = TAILPolicy(preset("paper"))
    clip = sum(p.numel() for mod in (m.vision, m.text) for p in mod.parameters())
    gpt2 = sum(p.numel() for p in m.decoder.parameters())
    fusion_head = sum(p.numel() for mod in (m.fusion, m.head) for p in mod.parameters())
    total = sum(p.numel() for p in m.parameters())
    for got, paper in ((clip, 149.62e6), (gpt2, 21.78e6), (fusion_head, 0.84e6), (total, 172.24e6)):
        assert abs(got - paper) / paper <= 0.05, (got, paper)


def test_config_rejects_impossible_combinations():
    with pytest.raises(ValueError, match="not divisible"):
        PolicyConfig(n_embd=100, n_head=8)
    with pytest.raises(ValueError, match="unknown preset"):
        preset("huge")


def test_shapes_and_deterministic_action():
    m = tiny_model()
    batch = tiny_batch(m)
    with torch.no_grad():
        dist = m(batch)
        a1, a2 = m.act_from(dist), m.act_from(m(batch))
    assert dist.means.shape == (3, 4, 5, 7) and dist.logits.shape == (3, 4, 5)
    assert a1.shape == (3, 7) and torch.equal(a1, a2)
    assert (a1.abs() <= 1).all()
    assert torch.isfinite(m.loss(dist, batch["actions"]))


def test_step_by_step_equals_whole_window():
    """Encoding one frame at a time (what the server caches) gives the same tokens as a window."""
    m = tiny_model()
    b = tiny_batch(m)
    with torch.no_grad():
        task = m.encode_task(b["token_ids"])
        window = m.encode_steps(b["images"], b["state"], task)
        steps = torch.stack([m.encode_step(b["images"][:, t], b["state"][:, t], task) for t in range(4)], 1)
    assert (window - steps).abs().max() < 1e-5


@pytest.mark.parametrize("change", ["in place", "load with assign", "data replaced"])
def test_inference_form_is_left_once_the_weights_change(change):
    """Blocks prepared for serving (fused q/k/v, folded activation) compute with the weights
    they were prepared from only while those are unchanged: after any way of changing them,
    the forward equals a model that was never prepared."""
    from policy.blocks import Block

    m, plain = tiny_model(), tiny_model()
    b = tiny_batch(m)
    for mod in m.modules():
        if isinstance(mod, Block):
            mod.prepare_inference()
    with torch.no_grad():
        before = m(b).means
        assert (before - plain(b).means).abs().max() < 1e-5
        for model in (m, plain):   # the same change on both
            block = model.decoder.h[0]
            w = block.fc2.weight
            if change == "in place":
                w.mul_(3.0)
                block.self_attn.q_proj.bias.add_(0.5)
            elif change == "load with assign":
                block.fc2.load_state_dict({"weight": w * 3.0, "bias": block.fc2.bias + 0.5}, assign=True)
            else:
                block.self_attn.v_proj.weight.data = block.self_attn.v_proj.weight.data * 3.0
        after, reference = m(b).means, plain(b).means
    assert (after - before).abs().max() > 1e-3          # the change reaches the output
    assert (after - reference).abs().max() < 1e-5

def test_byte_level_tokenizer_is_offline_and_stable():
    tok = CLIPTokenizer.byte_level()
    ids = tok.encode("Put the bowl on the plate.")
    assert ids[0] == 512 and ids[-1] == 513 and max(ids) == 513
    assert tok.encode("put  the BOWL on the plate.") == ids  # case and whitespace normalised


def test_bpe_tokenizer_from_folder(tmp_path):
    base = CLIPTokenizer.byte_level()
    vocab = dict(base.encoder)
    del vocab["<|startoftext|>"], vocab["<|endoftext|>"]
    vocab["th"] = len(vocab)
    vocab["the</w>"] = len(vocab)
    vocab["<|startoftext|>"], vocab["<|endoftext|>"] = len(vocab), len(vocab) + 1
    (tmp_path / "vocab.json").write_text(json.dumps(vocab))
    (tmp_path / "merges.txt").write_text("#version: 0.2\nt h\nth e</w>\n")
    tok = CLIPTokenizer.from_folder(tmp_path)
    assert tok.encode("the")[1:-1] == [vocab["the</w>"]]


def test_base_checkpoint_round_trip(tmp_path):
    m = tiny_model()
    fp = save_base(tmp_path / "base.safetensors", m)
    m2, fp2 = load_base(tmp_path / "base.safetensors")
    assert fp == fp2
    b = tiny_batch(m)
    with torch.no_grad():
        assert torch.equal(m(b).means, m2(b).means)
    assert not list(tmp_path.glob("*.tmp"))


def test_base_checkpoint_rejections(tmp_path):
    m = tiny_model()
    path = tmp_path / "base.safetensors"
    save_base(path, m)
    data = path.read_bytes()
    (tmp_path / "cut.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="truncated"):
        load_base(tmp_path / "cut.safetensors")
    with pytest.raises(CheckpointError, match="no such file"):
        load_base(tmp_path / "missing.safetensors")
    flipped = bytearray(data)
    flipped[-5] ^= 0xFF
    (tmp_path / "flip.safetensors").write_bytes(bytes(flipped))
    with pytest.raises(CheckpointError, match="fingerprint|NaN"):
        load_base(tmp_path / "flip.safetensors")


def test_golden_outputs():
    """A refactor must not silently change actions: fixed weights + inputs -> stored outputs."""
    model, _ = load_base(GOLDEN / "tiny_base.safetensors")
    ref = load_file(str(GOLDEN / "tiny_outputs.safetensors"))
    batch = {k: ref[k] for k in ("images", "state", "token_ids")}
    with torch.no_grad():
        dist = model(batch)
    assert (dist.means - ref["means"]).abs().max() < 1e-5
    assert (dist.scales - ref["scales"]).abs().max() < 1e-5
    assert torch.equal(model.tokenize(["put the black bowl on the plate"]), ref["token_ids"][:1])
