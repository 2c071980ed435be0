"""LoRA, the parallel style: W x + (alpha / r) * B A x on the query and value projections."""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch

from adapters.base import ParallelKind, Site, register


@dataclass(frozen=True)
class LoRAConfig:
    r: int = 8
    alpha: float = 8.0
    targets: tuple[str, ...] = ("q", "v")

    def __post_init__(self) -> None:
        if self.r < 1:
            raise ValueError(f"LoRA rank must be >= 1, got {self.r}")
        bad = set(self.targets) - {"q", "v"}
        if bad:
            raise ValueError(f"LoRA targets must be among q, v; got {sorted(bad)}")


@register
class LoRA(ParallelKind):
    name = "lora"
    config_cls = LoRAConfig
    frozen = ("scale",)  # alpha / r, fixed by the config

    @staticmethod
    def for_decoder(cfg: LoRAConfig, multiplier: int) -> LoRAConfig:
        return dataclasses.replace(cfg, r=cfg.r * multiplier, alpha=cfg.alpha * multiplier)

    @staticmethod
    def points(cfg: LoRAConfig) -> tuple[str, ...]:
        return tuple(cfg.targets)

    @staticmethod
    def tensor_shapes(cfg: LoRAConfig, site: Site) -> dict[str, tuple[int, ...]]:
        # A: (d_in, r), B: (r, d_out); stored input-major so x @ A @ B needs no transpose.
        return {"A": (site.width, cfg.r), "B": (cfg.r, site.width), "scale": ()}

    @staticmethod
    def init_tensor(name: str, t: torch.Tensor, cfg: LoRAConfig | None = None) -> None:
        if name == "A":  # PEFT's default: kaiming-uniform A, zero B, so the delta starts at 0
            bound = 1.0 / math.sqrt(t.shape[0])
            torch.nn.init.uniform_(t, -bound, bound)
        elif name == "B":
            torch.nn.init.zeros_(t)
        elif name == "scale":
            t.fill_(cfg.alpha / cfg.r)

    @staticmethod
    def delta(x: torch.Tensor, params: dict) -> torch.Tensor:
        return lora_delta(x, params["A"], params["B"], params["scale"])

    @staticmethod
    def factors(params: dict) -> tuple[torch.Tensor, torch.Tensor]:
        scale = params["scale"]
        return params["A"], params["B"] * (scale[..., None, None] if scale.dim() else scale)


def lora_delta(x: torch.Tensor, a: torch.Tensor, b: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """x (G, N, d_in); a (d_in, r) or (G, d_in, r); b likewise; scale () or (G,) -> (G, N, d_out)."""
    if scale.dim() == 1:
        scale = scale[:, None, None]
    return torch.matmul(torch.matmul(x, a), b) * scale
