"""AdapterConfig: which kinds an adapter combines, their hyperparameters, where they go."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from adapters.base import TOWERS, get_kind
from adapters.bottleneck import BottleneckConfig, roboadapter_config
from adapters.lora import LoRAConfig
from adapters.prefix import PrefixConfig

# The registered kinds an AdapterConfig has a field for (each field is named as its kind and
# holds its config_cls); adding a kind: docs/INTERFACES.md, "Adding an adapter kind".
TAIL_KINDS = ("lora", "prefix", "bottleneck", "roboadapter")


def method_kinds(method: str) -> tuple[str, ...]:
    """A method name as its adapter kinds: 'lora+prefix' -> ('lora', 'prefix'); 'fpf'
    (frozen pretrained features, the adapter with no kinds) -> (). Parts are stripped and
    kept as written (empty ones too): callers validate."""
    return () if method == "fpf" else tuple(k.strip() for k in method.split("+"))


def method_name(kinds) -> str:
    """The inverse of method_kinds: ('lora', 'prefix') -> 'lora+prefix'; () -> 'fpf'."""
    return "+".join(kinds) or "fpf"


@dataclass(frozen=True)
class AdapterConfig:
    """Defaults are the paper's appendix B.2; the decoder gets `decoder_multiplier` x rank/size."""

    kinds: tuple[str, ...] = ("lora",)
    lora: LoRAConfig = field(default_factory=LoRAConfig)
    prefix: PrefixConfig = field(default_factory=PrefixConfig)
    bottleneck: BottleneckConfig = field(default_factory=BottleneckConfig)
    roboadapter: BottleneckConfig = field(default_factory=roboadapter_config)
    towers: tuple[str, ...] = TOWERS
    decoder_multiplier: int = 2
    train_fusion_head: bool = True  # each suite keeps its own fusion module and policy head

    def __post_init__(self) -> None:
        if not self.kinds and not self.train_fusion_head:
            raise ValueError("an adapter needs at least one kind, or its own fusion module and head (FPF)")
        for k in self.kinds:
            if k not in TAIL_KINDS:
                raise ValueError(f"unknown adapter kind {k!r}; choose from {', '.join(TAIL_KINDS)}")
        if len(set(self.kinds)) != len(self.kinds):
            raise ValueError(f"adapter kinds repeat: {'+'.join(self.kinds)}")
        bad = set(self.towers) - set(TOWERS)
        if bad:
            raise ValueError(f"unknown towers {sorted(bad)}; choose from {', '.join(TOWERS)}")

    @classmethod
    def from_method(cls, method: str, **overrides) -> "AdapterConfig":
        """'lora', 'prefix', 'lora+prefix+bottleneck', ... -> config with the paper's defaults.

        'fpf' (frozen pretrained features) is the adapter with no kinds: only its own
        fusion module and policy head."""
        return cls(kinds=tuple(k for k in method_kinds(method) if k), **overrides)

    @property
    def method(self) -> str:
        return method_name(self.kinds)

    def kind_config(self, kind: str, tower: str):
        cfg = getattr(self, kind)
        if tower == "decoder" and self.decoder_multiplier != 1:
            cfg = get_kind(kind).for_decoder(cfg, self.decoder_multiplier)
        return cfg

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "AdapterConfig":
        d = dict(d)
        for name in TAIL_KINDS:
            if name in d:
                v = {k: tuple(x) if isinstance(x, list) else x for k, x in d[name].items()}
                d[name] = get_kind(name).config_cls(**v)
        for name in ("kinds", "towers"):
            if name in d:
                d[name] = tuple(d[name])
        return cls(**d)
