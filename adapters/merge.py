"""Merging a LoRA adapter into the base weights (W <- W + scale * (A B)^T).

Pretraining trains LoRA adapters inside the frozen CLIP towers; merging them afterwards
keeps the base checkpoint a plain TAILPolicy, so the server needs no pretraining adapter.
"""
from __future__ import annotations

import torch

from adapters.weights import AdapterWeights

_TOWER_MODULES = {"vision": ("vision", "layers"), "text": ("text", "layers"), "decoder": ("decoder", "h")}


@torch.no_grad()
def merge_lora(model, weights: AdapterWeights) -> int:
    """Add every LoRA delta of `weights` into `model` in place; returns how many sites merged."""
    if weights.batched:
        raise ValueError("merge_lora takes one unbatched adapter")
    merged = 0
    for site, kinds in weights.sites.items():
        if "lora" not in kinds:
            continue
        tower, layer, point = site.split(".")
        owner, blocks = _TOWER_MODULES[tower]
        attn = getattr(getattr(model, owner), blocks)[int(layer)].self_attn
        proj = attn.q_proj if point == "q" else attn.v_proj
        p = kinds["lora"]
        delta = (p["A"] @ p["B"]) * p["scale"]  # (d_in, d_out)
        proj.weight.add_(delta.T.to(proj.weight.dtype))
        merged += 1
    return merged
