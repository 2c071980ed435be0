"""Merging an adapter's parallel deltas (LoRA) into the base weights: W <- W + (a b)^T.

Pretraining trains LoRA adapters inside the frozen CLIP towers; merging them afterwards
keeps the base checkpoint a plain TAILPolicy, so the server needs no pretraining adapter.
The sum is `adapters.base.merged_weight`, the same one serving's merged view uses.
"""
from __future__ import annotations

import torch

from adapters.base import kinds_of_style, merged_weight
from adapters.weights import AdapterWeights

_TOWER_MODULES = {"vision": ("vision", "layers"), "text": ("text", "layers"), "decoder": ("decoder", "h")}


@torch.no_grad()
def merge_lora(model, weights: AdapterWeights) -> int:
    """Add every parallel delta of `weights` into `model` in place; returns how many sites merged."""
    if weights.batched:
        raise ValueError("merge_lora takes one unbatched adapter")
    merged = 0
    for site, kinds in weights.sites.items():
        tower, layer, point = site.split(".")
        for name, kind in kinds_of_style(kinds, "parallel"):
            owner, blocks = _TOWER_MODULES[tower]
            attn = getattr(getattr(model, owner), blocks)[int(layer)].self_attn
            proj = attn.q_proj if point == "q" else attn.v_proj
            proj.weight.copy_(merged_weight(proj.weight, *kind.factors(kinds[name])))
            merged += 1
    return merged
