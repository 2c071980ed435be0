"""AdapterSet: injection. Creates one adapter's tensors at the sites its kinds attach to.

Injection never edits the base model: the model's blocks ask `AdapterWeights` for what
applies at each site, so the same base serves any number of adapters, and training one
adapter leaves every base tensor untouched.
"""
from __future__ import annotations

import copy

import torch
import torch.nn as nn

from adapters.base import Site, get_kind
from adapters.config import AdapterConfig
from adapters.weights import AdapterWeights, split_name


def tower_shapes(policy_cfg) -> dict[str, tuple[int, int]]:
    """tower -> (layers, width) of the base model."""
    return {"vision": (policy_cfg.vision_layers, policy_cfg.vision_width),
            "text": (policy_cfg.text_layers, policy_cfg.text_width),
            "decoder": (policy_cfg.n_layer, policy_cfg.n_embd)}


def adapter_tensor_shapes(policy_cfg, cfg: AdapterConfig) -> dict[str, tuple[int, ...]]:
    """Every site tensor an adapter of `cfg` has on a base of `policy_cfg`, with its shape."""
    shapes: dict[str, tuple[int, ...]] = {}
    towers = tower_shapes(policy_cfg)
    for kind_name in cfg.kinds:
        kind = get_kind(kind_name)
        for tower in cfg.towers:
            n_layers, width = towers[tower]
            kcfg = cfg.kind_config(kind_name, tower)
            for layer in kind.layers(kcfg, n_layers):
                for point in kind.points(kcfg):
                    site = Site(tower, layer, point, width)
                    for pname, shape in kind.tensor_shapes(kcfg, site).items():
                        shapes[f"{site.name}.{kind_name}.{pname}"] = shape
    return shapes


class AdapterSet(nn.Module):
    """One adapter's trainable tensors (+ its copies of the base's fusion module and head)."""

    def __init__(self, model, cfg: AdapterConfig):
        super().__init__()
        self.cfg = cfg
        self.policy_cfg = model.cfg
        self.site_params = nn.ParameterDict()
        self.names: list[str] = []  # real names; ParameterDict keys cannot hold dots
        for name, shape in adapter_tensor_shapes(model.cfg, cfg).items():
            site, kind_name, pname = split_name(name)
            kind, tower = get_kind(kind_name), site.split(".")[0]
            t = torch.empty(shape)
            kind.init_tensor(pname, t, cfg.kind_config(kind_name, tower))
            self.site_params[self._key(name)] = nn.Parameter(t, requires_grad=pname not in kind.frozen)
            self.names.append(name)
        # each suite's own fusion module and policy head, initialised from the base
        self.fusion = copy.deepcopy(model.fusion) if cfg.train_fusion_head else None
        self.head = copy.deepcopy(model.head) if cfg.train_fusion_head else None
        for mod in (self.fusion, self.head):
            if mod is not None:
                mod.requires_grad_(True)

    @staticmethod
    def _key(name: str) -> str:
        return name.replace(".", "__")

    def named_tensors(self) -> dict[str, torch.Tensor]:
        """Flat name -> tensor, as written to the adapter file (prefixes as A, B factors)."""
        out = {name: self.site_params[self._key(name)] for name in self.names}
        for mod_name in ("fusion", "head"):
            mod = getattr(self, mod_name)
            if mod is not None:
                out.update({f"{mod_name}.{k}": v for k, v in mod.named_parameters()})
        return out

    def weights(self) -> AdapterWeights:
        """Live view for the model (gradients flow into this set's parameters)."""
        return AdapterWeights.from_tensors(self.named_tensors())

    def load_tensors(self, tensors: dict[str, torch.Tensor]) -> None:
        """Copy tensors in (e.g. the previous stage's adapter)."""
        own = self.named_tensors()
        missing = sorted(set(own) - set(tensors))
        extra = sorted(set(tensors) - set(own))
        if missing or extra:
            raise ValueError(f"adapter tensors do not match: missing {missing[:3]}, extra {extra[:3]}")
        with torch.no_grad():
            for name, t in own.items():
                src = tensors[name].to(t.dtype)
                if tuple(src.shape) != tuple(t.shape):
                    raise ValueError(f"adapter tensor {name} has shape {tuple(src.shape)}, expected {tuple(t.shape)}")
                t.copy_(src)

    def trainable_parameters(self) -> list[nn.Parameter]:
        return [p for p in self.parameters() if p.requires_grad]

    def num_trainable(self) -> int:
        return sum(p.numel() for p in self.trainable_parameters())
