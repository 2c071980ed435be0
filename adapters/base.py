"""What every adapter kind provides, and the registry the shared mechanism reads.

A kind is three things, as in PEFT's tuners: its config (a dataclass), its layer (the
tensors it adds at one site and the function that applies them), and how it is
injected (which sites of which towers it attaches to). Everything else, creating the
tensors, batching many adapters in one forward, saving, is shared code.

Sites are named `<tower>.<layer>.<point>`; the points every transformer block offers:
  q, v          inputs to the parallel style (LoRA adds a delta to the projection)
  attn_out      output of attention, before the residual add (sequential style)
  ffn_out       output of the feed-forward, before the residual add (sequential style)
  attn          the attention itself (prefix style: extra keys and values)
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, ClassVar

import torch

TOWERS = ("vision", "text", "decoder")


@dataclass(frozen=True)
class Site:
    tower: str
    layer: int
    point: str
    width: int

    @property
    def name(self) -> str:
        return f"{self.tower}.{self.layer}.{self.point}"


class AdapterKind:
    """One adapter kind. Subclasses set `name`, `style`, `config_cls`."""

    name: ClassVar[str]
    style: ClassVar[str]  # "parallel" | "sequential" | "prefix"
    config_cls: ClassVar[type]

    @staticmethod
    def for_decoder(cfg, multiplier: int):
        """The decoder gets `multiplier` times the rank/size of the encoders (paper B.2)."""
        raise NotImplementedError

    @staticmethod
    def points(cfg) -> tuple[str, ...]:
        raise NotImplementedError

    @staticmethod
    def layers(cfg, n_layers: int) -> list[int]:
        return list(range(n_layers))

    @staticmethod
    def tensor_shapes(cfg, site: Site) -> dict[str, tuple[int, ...]]:
        raise NotImplementedError

    @staticmethod
    def init_tensor(name: str, t: torch.Tensor) -> None:
        raise NotImplementedError


KINDS: dict[str, type[AdapterKind]] = {}


def register(kind: type[AdapterKind]) -> type[AdapterKind]:
    KINDS[kind.name] = kind
    return kind


def get_kind(name: str) -> type[AdapterKind]:
    if name not in KINDS:
        raise ValueError(f"unknown adapter kind {name!r}; known kinds: {', '.join(sorted(KINDS))}")
    return KINDS[name]


InitFn = Callable[[str, torch.Tensor], None]
