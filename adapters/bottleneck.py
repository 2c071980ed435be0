"""Sequential style: a bottleneck MLP with a residual, h + up(relu(down(h))).

Two kinds share this layer: the Houlsby bottleneck adapter (size 32, after the attention
output and after the feed-forward, every layer) and RoboAdapter (size 64, after the
feed-forward only, in layers 0, 1, 5, 6, 10, 11; in the 6-layer decoder the ones that
exist, 0, 1 and 5).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch

from adapters.base import SequentialKind, Site, register
from policy.blocks import bmm_linear


@dataclass(frozen=True)
class BottleneckConfig:
    size: int = 32
    placements: tuple[str, ...] = ("attn_out", "ffn_out")
    layers: tuple[int, ...] | None = None  # None = every layer

    def __post_init__(self) -> None:
        if self.size < 1:
            raise ValueError(f"bottleneck size must be >= 1, got {self.size}")
        bad = set(self.placements) - {"attn_out", "ffn_out"}
        if bad:
            raise ValueError(f"bottleneck placements must be among attn_out, ffn_out; got {sorted(bad)}")
        if self.layers is not None:
            # a negative or repeated index would name a site no block asks for: tensors saved, never applied
            if not self.layers or any(type(i) is not int or i < 0 for i in self.layers):
                raise ValueError(f"bottleneck layers must be layer indices >= 0 (or None for every layer); "
                                 f"got {list(self.layers)}")
            if len(set(self.layers)) != len(self.layers):
                raise ValueError(f"bottleneck layers repeat: {list(self.layers)}")


class _Bottleneck(SequentialKind):
    config_cls = BottleneckConfig

    @staticmethod
    def for_decoder(cfg: BottleneckConfig, multiplier: int) -> BottleneckConfig:
        return dataclasses.replace(cfg, size=cfg.size * multiplier)

    @staticmethod
    def points(cfg: BottleneckConfig) -> tuple[str, ...]:
        return tuple(cfg.placements)

    @staticmethod
    def layers(cfg: BottleneckConfig, n_layers: int) -> list[int]:
        if cfg.layers is None:
            return list(range(n_layers))
        return [i for i in cfg.layers if i < n_layers]

    @staticmethod
    def tensor_shapes(cfg: BottleneckConfig, site: Site) -> dict[str, tuple[int, ...]]:
        return {"down_w": (cfg.size, site.width), "down_b": (cfg.size,),
                "up_w": (site.width, cfg.size), "up_b": (site.width,)}

    @staticmethod
    def init_tensor(name: str, t: torch.Tensor, cfg: BottleneckConfig | None = None) -> None:
        if name == "down_w":
            torch.nn.init.normal_(t, std=0.02)
        else:  # zero up-projection: the adapter starts as the identity
            torch.nn.init.zeros_(t)

    @staticmethod
    def apply(h: torch.Tensor, params: dict) -> torch.Tensor:
        return bottleneck_apply(h, params["down_w"], params["down_b"], params["up_w"], params["up_b"])


@register
class Bottleneck(_Bottleneck):
    name = "bottleneck"


@register
class RoboAdapter(_Bottleneck):
    name = "roboadapter"


def roboadapter_config() -> BottleneckConfig:
    return BottleneckConfig(size=64, placements=("ffn_out",), layers=(0, 1, 5, 6, 10, 11))


def bottleneck_apply(h, down_w, down_b, up_w, up_b) -> torch.Tensor:
    """h (G, N, d) -> h + up(relu(down(h)))."""
    return h + bmm_linear(torch.relu(bmm_linear(h, down_w, down_b)), up_w, up_b)
