"""Prefix tuning, the prefix style: learned keys and values prepended in every attention.

The 30 prefix tokens of a layer are reparameterised by a rank-16 factorisation,
P = A @ B with A (30, 16) and B (16, 2 * width), which the paper uses for training
stability; serving materialises P once per adapter version.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch

from adapters.base import PrefixKind, Site, register


@dataclass(frozen=True)
class PrefixConfig:
    n_tokens: int = 30
    rank: int = 16

    def __post_init__(self) -> None:
        if self.n_tokens < 1 or self.rank < 1:
            raise ValueError(f"prefix n_tokens and rank must be >= 1, got {self.n_tokens}, {self.rank}")


@register
class Prefix(PrefixKind):
    name = "prefix"
    config_cls = PrefixConfig

    @staticmethod
    def for_decoder(cfg: PrefixConfig, multiplier: int) -> PrefixConfig:
        return dataclasses.replace(cfg, rank=cfg.rank * multiplier)

    @staticmethod
    def points(cfg: PrefixConfig) -> tuple[str, ...]:
        return ("attn",)

    @staticmethod
    def tensor_shapes(cfg: PrefixConfig, site: Site) -> dict[str, tuple[int, ...]]:
        return {"A": (cfg.n_tokens, cfg.rank), "B": (cfg.rank, 2 * site.width)}

    @staticmethod
    def init_tensor(name: str, t: torch.Tensor, cfg: PrefixConfig | None = None) -> None:
        if name == "A":
            torch.nn.init.normal_(t, std=1.0 / math.sqrt(t.shape[1]))
        else:  # prefix keys/values start small, so the base's attention is barely disturbed
            torch.nn.init.normal_(t, std=0.02)

    @staticmethod
    def applied(params: dict) -> dict:
        return {"kv": materialise(params["A"], params["B"])}


def materialise(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(n, r) @ (r, 2d) -> (n, 2d) prefix keys and values."""
    return a @ b
