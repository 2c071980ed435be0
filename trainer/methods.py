"""What each method trains, and the extra logic some of them need (paper section 5.2, B.1).

Adapter methods write one adapter file per suite:
  TAIL ("lora", "prefix", "bottleneck", "roboadapter", '+' combinations): the base is
       frozen; adapter tensors + the suite's own fusion module and head train. The next
       stage starts from the previous stage's adapter plus N(0, 0.001^2) noise.
  fpf  frozen pretrained features: the adapter with no kinds (fusion + head per suite).
Whole-model baselines write a base-format checkpoint per stage:
  fft      every base parameter trains
  er       fft on 50/50 batches of the new suite and a buffer of every earlier trajectory
  ewc      fft + the online-EWC penalty (trainer/baselines/ewc.py)
  packnet  fft under per-task weight ownership (trainer/baselines/packnet.py)
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn

from adapters import AdapterConfig, AdapterSet
from adapters.config import TAIL_KINDS, method_kinds, method_name
from trainer.baselines.ewc import OnlineEWC
from trainer.baselines.packnet import PackNet

WHOLE_MODEL = ("fft", "er", "ewc", "packnet")
BASELINES = ("fft", "fpf", "er", "ewc", "packnet")
CLIP_TOWERS = ("vision", "text")
INIT_NOISE_STD = 1e-3  # paper B.2


class MethodError(ValueError):
    """Unknown or malformed method name (one-line message)."""


@dataclass(frozen=True)
class MethodSpec:
    name: str

    @property
    def uses_adapter(self) -> bool:  # TAIL kinds and FPF: an adapter file per suite
        return self.name not in WHOLE_MODEL

    def adapter_config(self) -> AdapterConfig:
        return AdapterConfig.from_method(self.name)


def parse_method(name: str) -> MethodSpec:
    name = name.strip().lower()
    if name in BASELINES:
        return MethodSpec(name)
    kinds = method_kinds(name)
    bad = [k for k in kinds if k not in TAIL_KINDS]
    if not name or bad:
        raise MethodError(f"unknown method {name!r}; choose from {', '.join(TAIL_KINDS + BASELINES)} "
                          "or a '+' combination of adapter kinds (e.g. lora+prefix+bottleneck)")
    if len(set(kinds)) != len(kinds):
        raise MethodError(f"method {name!r} repeats an adapter kind")
    return MethodSpec(method_name(kinds))


def frozen_base(method: str) -> bool:
    """Whether a learner's method keeps the base frozen (TAIL kinds and FPF; not pretraining
    or the whole-model baselines): those train a few small tensors and take `adapter_lr`."""
    return method != "pretrain" and method not in WHOLE_MODEL


def parse_methods(text: str) -> list[MethodSpec]:
    specs = [parse_method(m) for m in text.split(",") if m.strip()]
    if not specs:
        raise MethodError("no methods given")
    if len({s.name for s in specs}) != len(specs):
        raise MethodError(f"methods repeat in {text!r}")
    return specs


# -- which parameters a method trains (the paper's table 4 counts exactly these) ----------
def fft_parameters(model) -> list[nn.Parameter]:
    """fft, and the whole-model baselines built on it (ER, EWC, PackNet): every base parameter."""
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
    """TAIL adaptation and FPF: the base is frozen, the adapter set (tensors + its own fusion
    module and head) trains."""
    model.requires_grad_(False)
    return adapter_set.trainable_parameters()


def pretrain_adapter_config() -> AdapterConfig:
    """Pretraining: LoRA inside the two CLIP towers; decoder, fusion and head learn directly."""
    return AdapterConfig.from_method("lora", towers=("vision", "text"), train_fusion_head=False)


@dataclass
class Learner:
    """One stage's trainable state for a method, and its per-step hooks."""
    method: str
    params: list[nn.Parameter]
    aset: AdapterSet | None = None
    ewc: OnlineEWC | None = None
    packnet: PackNet | None = None

    def adapter(self):
        return self.aset.weights() if self.aset is not None else None

    def penalty(self, model: nn.Module) -> torch.Tensor | None:
        if self.ewc is not None and self.ewc.active:
            return self.ewc.penalty(model)
        return None

    def after_backward(self, model: nn.Module) -> None:
        if self.packnet is not None:
            self.packnet.after_backward(model)

    def after_step(self, model: nn.Module) -> None:
        if self.packnet is not None:
            self.packnet.after_step(model)

    def trainable_state(self, model: nn.Module) -> dict[str, torch.Tensor]:
        """What a resume needs to restore the trained weights."""
        if self.aset is not None and self.method != "pretrain":
            return {k: v.detach() for k, v in self.aset.named_tensors().items()}
        out = {f"model.{k}": v for k, v in model.state_dict().items()}
        if self.aset is not None:
            out.update({f"aset.{k}": v.detach() for k, v in self.aset.named_tensors().items()})
        return out

    def load_trainable_state(self, model: nn.Module, tensors: dict[str, torch.Tensor]) -> None:
        if self.aset is not None and self.method != "pretrain":
            self.aset.load_tensors(tensors)
            return
        model.load_state_dict({k[len("model."):]: v for k, v in tensors.items() if k.startswith("model.")})
        if self.aset is not None:
            self.aset.load_tensors({k[len("aset."):]: v for k, v in tensors.items() if k.startswith("aset.")})


def pretrain_learner(model: nn.Module, train_towers: bool = False) -> Learner:
    aset = AdapterSet(model, pretrain_adapter_config()).to(next(model.parameters()).device)
    return Learner("pretrain", pretrain_parameters(model, aset, train_towers), aset=aset)


def stage_learner(spec: MethodSpec, model: nn.Module, stage: int, prev_adapter: dict | None,
                  generator: torch.Generator, ewc: OnlineEWC | None = None,
                  packnet: PackNet | None = None) -> Learner:
    """The learner for `stage` of a curriculum (the model already holds the previous stage's
    weights, on its device; an adapter set is created on the same device)."""
    if spec.uses_adapter:
        aset = AdapterSet(model, spec.adapter_config()).to(next(model.parameters()).device)
        if prev_adapter is not None:
            aset.load_tensors(prev_adapter)
            with torch.no_grad():  # seeded noise: a resumed run draws the same
                for p in aset.trainable_parameters():
                    p.add_((torch.randn(p.shape, generator=generator) * INIT_NOISE_STD).to(p))
        return Learner(spec.name, adapter_parameters(model, aset), aset=aset)
    if spec.name == "packnet":
        if packnet is None:
            raise ValueError("packnet learner needs its PackNet state")
        return Learner(spec.name, packnet.begin(model, stage), packnet=packnet)
    params = fft_parameters(model)
    return Learner(spec.name, params, ewc=ewc if spec.name == "ewc" else None)
