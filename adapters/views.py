"""Which parameters a method trains (the paper's table 4 counts exactly these).

  pretrain   CLIP towers frozen with trainable adapters; everything else learnable
  fft        every base parameter (full fine-tuning; ER, EWC and PackNet train this view too)
  fpf        the fusion module and policy head only (an AdapterSet with no kinds)
  TAIL       adapter tensors + the adapter's own fusion module and head; the base frozen
"""
from __future__ import annotations

import torch.nn as nn

BASELINES = ("fft", "fpf", "er", "ewc", "packnet")
WHOLE_MODEL = ("fft", "er", "ewc", "packnet")
CLIP_TOWERS = ("vision", "text")


def freeze(model: nn.Module) -> None:
    model.requires_grad_(False)


def fft_parameters(model) -> list[nn.Parameter]:
    model.requires_grad_(True)
    return list(model.parameters())


def pretrain_parameters(model, adapter_set, train_towers: bool = False) -> list[nn.Parameter]:
    """Pretraining: CLIP towers frozen (their adapters train), every other module learnable.
    `train_towers`: the towers learn too (they were not initialised from CLIP: frozen random
    towers would leave a random image encoder under every adapter)."""
    model.requires_grad_(True)
    for tower in CLIP_TOWERS:
        getattr(model, tower).requires_grad_(train_towers)
    own = [p for n, p in model.named_parameters() if p.requires_grad]
    return own + adapter_set.trainable_parameters()


def adapter_parameters(model, adapter_set) -> list[nn.Parameter]:
    """TAIL adaptation and FPF: the base is frozen, the adapter set trains."""
    freeze(model)
    return adapter_set.trainable_parameters()


def count(params) -> int:
    return sum(p.numel() for p in params)
