"""Loading real CLIP and GPT-2 weights from a local Hugging Face-style folder.

A folder holds config.json and model.safetensors (or several model-*.safetensors shards),
as `save_pretrained` writes them. Names map one to one (our modules mirror Hugging Face's);
GPT-2's fused c_attn is split into q/k/v and its Conv1D weights are transposed; CLIP's
224-px position embeddings are interpolated to the 128-px patch grid. Every copy checks
the shape, and a folder that does not fit the config is refused with the reason.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import torch
import torch.nn.functional as F
from safetensors.torch import load_file

from policy.model import TAILPolicy


class PretrainedError(ValueError):
    pass


def _read_folder(folder: Path) -> tuple[dict, dict[str, torch.Tensor]]:
    folder = Path(folder)
    if not (folder / "config.json").is_file():
        raise PretrainedError(f"{folder}: no config.json (expected a Hugging Face model folder)")
    files = sorted(folder.glob("model*.safetensors"))
    if not files:
        raise PretrainedError(f"{folder}: no model*.safetensors (only safetensors weights are loaded, never pickles)")
    tensors: dict[str, torch.Tensor] = {}
    for f in files:
        tensors.update(load_file(str(f)))
    return json.loads((folder / "config.json").read_text()), tensors


def _copy(dst: torch.Tensor, src: torch.Tensor, name: str) -> None:
    if tuple(dst.shape) != tuple(src.shape):
        raise PretrainedError(f"{name}: checkpoint shape {tuple(src.shape)} does not fit the model's {tuple(dst.shape)}")
    with torch.no_grad():
        dst.copy_(src.to(dst.dtype))


def interpolate_positions(pos: torch.Tensor, n_patches: int) -> torch.Tensor:
    """(1 + g*g, w) class + grid position embeddings -> (1 + n_patches, w), bicubic on the grid."""
    old = int(math.isqrt(pos.shape[0] - 1))
    new = int(math.isqrt(n_patches))
    if old == new:
        return pos
    grid = pos[1:].reshape(1, old, old, -1).permute(0, 3, 1, 2).float()
    grid = F.interpolate(grid, size=(new, new), mode="bicubic", align_corners=False)
    return torch.cat([pos[:1], grid.permute(0, 2, 3, 1).reshape(new * new, -1).to(pos.dtype)])


def _load_blocks(blocks, src: dict[str, torch.Tensor], prefix: str) -> None:
    for i, block in enumerate(blocks):
        p = f"{prefix}.{i}"
        for ours, theirs in (("layer_norm1", "layer_norm1"), ("layer_norm2", "layer_norm2"),
                             ("self_attn.q_proj", "self_attn.q_proj"), ("self_attn.k_proj", "self_attn.k_proj"),
                             ("self_attn.v_proj", "self_attn.v_proj"), ("self_attn.out_proj", "self_attn.out_proj"),
                             ("fc1", "mlp.fc1"), ("fc2", "mlp.fc2")):
            mod = block.get_submodule(ours)
            for t in ("weight", "bias"):
                _copy(getattr(mod, t), src[f"{p}.{theirs}.{t}"], f"{p}.{theirs}.{t}")


def load_clip(model: TAILPolicy, folder: str | Path) -> list[str]:
    """Copy a CLIP checkpoint's vision and/or text towers into `model`; returns the towers loaded."""
    _, src = _read_folder(Path(folder))
    loaded = []
    try:
        if "vision_model.embeddings.patch_embedding.weight" in src:
            if model.cfg.vision_stem != "patch" or model.cfg.vision_pool != "cls":
                raise PretrainedError(f"{folder}: CLIP's vision tower needs vision_stem=patch and vision_pool=cls "
                                      f"(this config has {model.cfg.vision_stem} / {model.cfg.vision_pool})")
            v, e = model.vision, "vision_model.embeddings"
            _copy(v.patch_embedding.weight, src[f"{e}.patch_embedding.weight"], "patch_embedding")
            _copy(v.class_embedding, src[f"{e}.class_embedding"], "class_embedding")
            pos = interpolate_positions(src[f"{e}.position_embedding.weight"], model.cfg.n_patches)
            _copy(v.position_embedding, pos, "vision position_embedding")
            for ours, theirs in (("pre_layrnorm", "pre_layrnorm"), ("post_layernorm", "post_layernorm")):
                for t in ("weight", "bias"):
                    _copy(getattr(getattr(v, ours), t), src[f"vision_model.{theirs}.{t}"], f"vision_model.{theirs}.{t}")
            _load_blocks(v.layers, src, "vision_model.encoder.layers")
            if "visual_projection.weight" in src:
                _copy(v.visual_projection.weight, src["visual_projection.weight"], "visual_projection")
            loaded.append("vision")
        if "text_model.embeddings.token_embedding.weight" in src:
            t_, e = model.text, "text_model.embeddings"
            _copy(t_.token_embedding.weight, src[f"{e}.token_embedding.weight"], "token_embedding")
            _copy(t_.position_embedding, src[f"{e}.position_embedding.weight"], "text position_embedding")
            for t in ("weight", "bias"):
                _copy(getattr(t_.final_layer_norm, t), src[f"text_model.final_layer_norm.{t}"], "final_layer_norm")
            _load_blocks(t_.layers, src, "text_model.encoder.layers")
            if "text_projection.weight" in src:
                _copy(t_.text_projection.weight, src["text_projection.weight"], "text_projection")
            loaded.append("text")
    except KeyError as exc:
        raise PretrainedError(f"{folder}: checkpoint lacks tensor {exc.args[0]}") from None
    if not loaded:
        raise PretrainedError(f"{folder}: no CLIP vision or text tower found")
    return loaded


def load_gpt2(model: TAILPolicy, folder: str | Path) -> None:
    """Copy a GPT-2 checkpoint's blocks, ln_f and the first `context` position embeddings."""
    _, src = _read_folder(Path(folder))
    pre = "transformer." if "transformer.h.0.ln_1.weight" in src else ""
    d = model.decoder
    try:
        _copy(d.wpe, src[f"{pre}wpe.weight"][: model.cfg.context], "wpe")
        for t in ("weight", "bias"):
            _copy(getattr(d.ln_f, t), src[f"{pre}ln_f.{t}"], f"ln_f.{t}")
        n = sum(1 for k in src if k.startswith(f"{pre}h.") and k.endswith(".ln_1.weight"))
        if n != len(d.h):
            raise PretrainedError(f"{folder}: checkpoint has {n} GPT-2 blocks, the model has {len(d.h)}")
        for i, block in enumerate(d.h):
            p = f"{pre}h.{i}"
            for ours, theirs in (("layer_norm1", "ln_1"), ("layer_norm2", "ln_2")):
                for t in ("weight", "bias"):
                    _copy(getattr(getattr(block, ours), t), src[f"{p}.{theirs}.{t}"], f"{p}.{theirs}.{t}")
            w, b = src[f"{p}.attn.c_attn.weight"].T, src[f"{p}.attn.c_attn.bias"]  # Conv1D: (in, out)
            for j, proj in enumerate(("q_proj", "k_proj", "v_proj")):
                mod = getattr(block.self_attn, proj)
                width = mod.weight.shape[0]
                _copy(mod.weight, w[j * width:(j + 1) * width], f"{p}.attn.c_attn[{proj}]")
                _copy(mod.bias, b[j * width:(j + 1) * width], f"{p}.attn.c_attn[{proj}].bias")
            for mod, theirs in ((block.self_attn.out_proj, "attn.c_proj"), (block.fc1, "mlp.c_fc"), (block.fc2, "mlp.c_proj")):
                _copy(mod.weight, src[f"{p}.{theirs}.weight"].T, f"{p}.{theirs}.weight")
                _copy(mod.bias, src[f"{p}.{theirs}.bias"], f"{p}.{theirs}.bias")
    except KeyError as exc:
        raise PretrainedError(f"{folder}: checkpoint lacks tensor {exc.args[0]}") from None
