"""Real-weight loading checked against transformers itself (tiny random models, same sizes)."""
import pytest
import torch

transformers = pytest.importorskip("transformers")

from policy.config import PolicyConfig
from policy.model import TAILPolicy
from policy.pretrained import PretrainedError, interpolate_positions, load_clip, load_gpt2

TINY = dict(image_size=32, patch_size=8, vision_width=32, vision_layers=2, vision_heads=4,
            vocab_size=99, text_context=16, text_width=32, text_layers=2, text_heads=4, embed_dim=16,
            n_embd=32, n_layer=2, n_head=4, context=8, state_width=8, film_hidden=8, head_hidden=16)


def _tiny_clip(tmp_path):
    cfg = transformers.CLIPConfig(
        text_config=dict(vocab_size=99, hidden_size=32, intermediate_size=128, num_hidden_layers=2,
                         num_attention_heads=4, max_position_embeddings=16, eos_token_id=98, bos_token_id=97),
        vision_config=dict(hidden_size=32, intermediate_size=128, num_hidden_layers=2, num_attention_heads=4,
                           image_size=32, patch_size=8),
        projection_dim=16)
    torch.manual_seed(0)
    hf = transformers.CLIPModel(cfg).eval()
    hf.save_pretrained(tmp_path, safe_serialization=True)
    return hf


def _features(out):
    # transformers 5 returns a model output from get_*_features; 4.x returned the tensor
    return out if isinstance(out, torch.Tensor) else out.pooler_output


def test_clip_towers_match_transformers(tmp_path):
    hf = _tiny_clip(tmp_path)
    ours = TAILPolicy(PolicyConfig(**TINY)).eval()
    assert load_clip(ours, tmp_path) == ["vision", "text"]
    pixels = torch.randn(3, 3, 32, 32)
    ids = torch.tensor([[97, 5, 17, 40, 98, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0],
                        [97, 60, 98, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0]])
    with torch.no_grad():
        ref_img = _features(hf.get_image_features(pixel_values=pixels))
        ref_txt = _features(hf.get_text_features(input_ids=ids))
        got_img = ours.vision(pixels, normalise=False)
        got_txt = ours.text(ids)
    assert (ref_img - got_img).abs().max().item() <= 1e-5
    assert (ref_txt - got_txt).abs().max().item() <= 1e-5


def test_gpt2_decoder_matches_transformers(tmp_path):
    cfg = transformers.GPT2Config(n_embd=32, n_layer=2, n_head=4, n_positions=64, activation_function="gelu_new")
    torch.manual_seed(1)
    hf = transformers.GPT2Model(cfg).eval()
    hf.save_pretrained(tmp_path, safe_serialization=True)
    ours = TAILPolicy(PolicyConfig(**TINY)).eval()
    load_gpt2(ours, tmp_path)
    x = torch.randn(2, 8, 32)
    with torch.no_grad():
        ref = hf(inputs_embeds=x).last_hidden_state
        got = ours.decoder(x)
    assert (ref - got).abs().max().item() <= 1e-5


def test_mismatched_folder_is_refused(tmp_path):
    _tiny_clip(tmp_path)
    other = TAILPolicy(PolicyConfig(**{**TINY, "vision_width": 64, "vision_heads": 4})).eval()
    with pytest.raises(PretrainedError, match="does not fit"):
        load_clip(other, tmp_path)
    with pytest.raises(PretrainedError, match="config.json"):
        load_gpt2(other, tmp_path / "nowhere")


def test_position_embeddings_interpolate_224_to_128():
    pos = torch.randn(1 + 14 * 14, 8)
    out = interpolate_positions(pos, 8 * 8)
    assert out.shape == (65, 8)
    assert torch.equal(out[0], pos[0])


def test_tail_train_init_from_clip_folder(tmp_path):
    """`tail-train init --clip DIR` writes a base whose vision tower is the checkpoint's."""
    from policy.checkpoint import load_base
    from trainer.cli import main

    hf = _tiny_clip(tmp_path / "clip")
    clip_vision = {"vision_stem": "patch", "vision_pool": "cls"}  # the small preset's own stem is convolutional
    sets = [x for k, v in {**TINY, **clip_vision}.items() for x in ("--set", f"{k}={v}")]
    out = tmp_path / "base.safetensors"
    assert main(["init", "--preset", "small", *sets, "--clip", str(tmp_path / "clip"), "--out", str(out)]) == 0
    model, _ = load_base(out)
    pixels = torch.randn(2, 3, 32, 32)
    with torch.no_grad():
        ref = _features(hf.get_image_features(pixel_values=pixels))
        assert (ref - model.vision(pixels, normalise=False)).abs().max().item() <= 1e-5
    assert main(["init", "--preset", "small", "--clip", str(tmp_path / "clip"), "--out", str(tmp_path / "x.safetensors")]) == 2
