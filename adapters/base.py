"""What every adapter kind provides, and the registry the shared mechanism reads.

A kind is three things, as in PEFT's tuners: its config (a dataclass), its layer (the
tensors it adds at one site and how they apply) and how it is injected (which sites of
which towers it attaches to). Everything else, creating the tensors, batching many
adapters in one forward, saving, is shared code that asks the kind through the registry.

Sites are named `<tower>.<layer>.<point>`; the points every transformer block offers, and
the style of kind that answers there:
  q, v          parallel: a low-rank delta added to the projection's output (LoRA)
  attn_out      sequential: a transform of the attention output, before the residual add
  ffn_out       sequential: the same after the feed-forward
  attn          prefix: extra keys and values prepended in the attention

Each style is a base class below with the functions the shared code calls; a kind
subclasses one of them. Adding a kind: docs/INTERFACES.md, "Adding an adapter kind".
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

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
    """One adapter kind. Subclasses (through a style below) set `name` and `config_cls`."""

    name: ClassVar[str]
    style: ClassVar[str]              # "parallel" | "sequential" | "prefix", set by the style class
    config_cls: ClassVar[type]        # its config dataclass (AdapterConfig.from_dict builds it)
    frozen: ClassVar[tuple[str, ...]] = ()  # tensors stored in the file but not trained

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
    def init_tensor(name: str, t: torch.Tensor, cfg=None) -> None:
        raise NotImplementedError

    @staticmethod
    def applied(params: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """The stored (trainable) tensors of one site -> the form the forward applies."""
        return params


class ParallelKind(AdapterKind):
    """Adds x a b to a projection's output: a low-rank delta, which can also be merged."""

    style = "parallel"

    @staticmethod
    def delta(x: torch.Tensor, params: dict) -> torch.Tensor:
        """x (G, N, d_in) -> the delta (G, N, d_out); params unbatched or with a leading G."""
        raise NotImplementedError

    @staticmethod
    def factors(params: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """(a, b) with delta = x a b, any scale folded into b (the fused q/k/v path and merging)."""
        raise NotImplementedError


class SequentialKind(AdapterKind):
    """Transforms a block's attention or feed-forward output before the residual add."""

    style = "sequential"

    @staticmethod
    def apply(h: torch.Tensor, params: dict) -> torch.Tensor:
        """h (G, N, d) -> (G, N, d); params unbatched or with a leading G. Zero params: h."""
        raise NotImplementedError


class PrefixKind(AdapterKind):
    """Prepends keys and values in the attention; `applied` must give "kv" (n, 2 * width)."""

    style = "prefix"


def merged_weight(dense: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """dense (out, in) + (a b)^T, a (in, r), b (r, out): summed in float32, rounded once to
    dense's dtype. The one merge of a parallel delta into a weight (serving's merged view
    and the pretraining merge both call it)."""
    return (dense.float() + (a.float() @ b.float()).t()).to(dense.dtype)


KINDS: dict[str, type[AdapterKind]] = {}


def register(kind: type[AdapterKind]) -> type[AdapterKind]:
    KINDS[kind.name] = kind
    return kind


def get_kind(name: str) -> type[AdapterKind]:
    if name not in KINDS:
        raise ValueError(f"unknown adapter kind {name!r}; known kinds: {', '.join(sorted(KINDS))}")
    return KINDS[name]


def kinds_of_style(present, style: str) -> list[tuple[str, type[AdapterKind]]]:
    """The kinds among `present` (names) of one style, in name order: the order in which
    several sequential kinds at one site apply (bottleneck before roboadapter)."""
    return [(name, KINDS[name]) for name in sorted(present) if KINDS[name].style == style]
