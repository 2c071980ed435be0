"""Every training method as one registered object (paper section 5.2, B.1).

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

A `Method` says which parameters train, what it replays, its penalty, its hooks around an
optimizer step, how a stage finishes and what state it carries to the next stage. The
registered objects hold no run's state: what lives across stages (EWC's Fisher and
anchor, PackNet's owners) is made by `new_state` and handed to each hook, so one object
serves every run, and callers never ask a method's name what to do.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch
import torch.nn as nn

from adapters import AdapterConfig, AdapterSet
from adapters.config import TAIL_KINDS, method_kinds, method_name
from trainer.baselines.ewc import OnlineEWC
from trainer.baselines.packnet import PackNet
from trainer.data import collate, training_data
from trainer.distributed import all_reduce_grads
from trainer.loop import plan_epoch, rank_slice, to_model_batch

CLIP_TOWERS = ("vision", "text")
INIT_NOISE_STD = 1e-3  # paper B.2


class MethodError(ValueError):
    """Unknown or malformed method name (one-line message)."""


@dataclass(frozen=True)
class Method:
    """What a method does at each point of a stage; every hook's default is "nothing".
    `state`, handed to the hooks, is the run's cross-stage state (`new_state`; None for most)."""
    name: str
    uses_adapter: ClassVar[bool] = False   # base frozen, an adapter file per suite (and `adapter_lr`)
    replays: ClassVar[bool] = False        # batches mix in earlier suites' demos (replay_data)
    keeps_last: ClassVar[bool] = False     # the kept model is the stage's last evaluation, not its best
    masks_per_suite: ClassVar[bool] = False  # suite i is evaluated with weights the method state picks
    first_stage_of: ClassVar[str | None] = None  # the method whose first stage this one's repeats exactly

    # -- which parameters train ----------------------------------------------------------
    def learner(self, model: nn.Module, stage: int, prev_adapter: dict | None, generator: torch.Generator,
                state=None) -> Learner:
        """The learner for `stage` of a curriculum (the model already holds the previous
        stage's weights, on its device)."""
        raise NotImplementedError(f"{self.name} has no stage learner")

    # -- replay data ---------------------------------------------------------------------
    def replay_data(self, tasks, data_cfg, path: str, task_offset: int):
        """The dataset mixed into every batch (ER), indexed after the new tasks; None: none."""
        return None

    # -- penalty and hooks around a step -------------------------------------------------
    def penalty(self, state, model: nn.Module) -> torch.Tensor | None:
        return None

    def after_backward(self, state, model: nn.Module) -> None:
        pass

    def after_step(self, state, model: nn.Module) -> None:
        pass

    # -- how a stage finishes --------------------------------------------------------------
    def finetune_epochs(self, epochs: int) -> int:
        """Epochs of a second training phase after the stage's `epochs` (0: none)."""
        return 0

    def finetune_learner(self, state, model: nn.Module, stage: int) -> Learner:
        raise NotImplementedError(f"{self.name} has no fine-tuning phase")

    def finish(self, state, model: nn.Module, loop, stage: int, n_batches: int = 20) -> None:
        """Fold the finished stage into the state, at the model's current weights."""

    # -- the state it carries to the next stage (and saves) -------------------------------
    def new_state(self, model: nn.Module):
        """The state a run carries from stage to stage (with `state_tensors` and
        `load_state_tensors`, what a finished stage saves); None: none."""
        return None


def parse_method(name: str) -> Method:
    name = name.strip().lower()
    if name in REGISTRY:
        return REGISTRY[name]
    kinds = method_kinds(name)
    bad = [k for k in kinds if k not in TAIL_KINDS]
    if not name or bad:
        raise MethodError(f"unknown method {name!r}; choose from {', '.join(TAIL_KINDS + BASELINES)} "
                          "or a '+' combination of adapter kinds (e.g. lora+prefix+bottleneck)")
    if len(set(kinds)) != len(kinds):
        raise MethodError(f"method {name!r} repeats an adapter kind")
    return AdapterMethod(method_name(kinds))


def parse_methods(text: str) -> list[Method]:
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
    """One stage's trainable state for a method; the loop's per-step hooks go to the method."""
    method: Method
    params: list[nn.Parameter]
    aset: AdapterSet | None = None
    state: object = None  # the method's cross-stage state (Method.new_state)

    def adapter(self):
        return self.aset.weights() if self.aset is not None else None

    def penalty(self, model: nn.Module) -> torch.Tensor | None:
        return self.method.penalty(self.state, model)

    def after_backward(self, model: nn.Module) -> None:
        self.method.after_backward(self.state, model)

    def after_step(self, model: nn.Module) -> None:
        self.method.after_step(self.state, model)

    def trainable_state(self, model: nn.Module) -> dict[str, torch.Tensor]:
        """What a resume needs to restore the trained weights."""
        if self.method.uses_adapter:
            return {k: v.detach() for k, v in self.aset.named_tensors().items()}
        out = {f"model.{k}": v for k, v in model.state_dict().items()}
        if self.aset is not None:
            out.update({f"aset.{k}": v.detach() for k, v in self.aset.named_tensors().items()})
        return out

    def load_trainable_state(self, model: nn.Module, tensors: dict[str, torch.Tensor]) -> None:
        if self.method.uses_adapter:
            self.aset.load_tensors(tensors)
            return
        model.load_state_dict({k[len("model."):]: v for k, v in tensors.items() if k.startswith("model.")})
        if self.aset is not None:
            self.aset.load_tensors({k[len("aset."):]: v for k, v in tensors.items() if k.startswith("aset.")})


# pretraining is no stage method (no name to parse): its learner trains the model and the towers' LoRA
PRETRAIN = Method("pretrain")


def pretrain_learner(model: nn.Module, train_towers: bool = False) -> Learner:
    aset = AdapterSet(model, pretrain_adapter_config()).to(next(model.parameters()).device)
    return Learner(PRETRAIN, pretrain_parameters(model, aset, train_towers), aset=aset)


# -- the methods -------------------------------------------------------------------------------
@dataclass(frozen=True)
class AdapterMethod(Method):
    """TAIL kinds and FPF: the base frozen, an adapter set trains."""
    uses_adapter: ClassVar[bool] = True

    def adapter_config(self) -> AdapterConfig:
        return AdapterConfig.from_method(self.name)

    def learner(self, model, stage, prev_adapter, generator, state=None) -> Learner:
        aset = AdapterSet(model, self.adapter_config()).to(next(model.parameters()).device)
        if prev_adapter is not None:
            aset.load_tensors(prev_adapter)
            with torch.no_grad():  # seeded noise: a resumed run draws the same
                for p in aset.trainable_parameters():
                    p.add_((torch.randn(p.shape, generator=generator) * INIT_NOISE_STD).to(p))
        return Learner(self, adapter_parameters(model, aset), aset=aset)


@dataclass(frozen=True)
class FFTMethod(Method):
    """Full fine-tuning, and the base of the whole-model baselines built on it."""

    def learner(self, model, stage, prev_adapter, generator, state=None) -> Learner:
        return Learner(self, fft_parameters(model), state=state)


@dataclass(frozen=True)
class ERMethod(FFTMethod):
    """FFT on batches half new suite, half the replay buffer (trainer.loop.plan_epoch)."""
    # its first stage has nothing to replay yet: it trains exactly as FFT's first stage (the
    # same seed, batches, augmentation and recipe; their logged losses match to the last digit)
    first_stage_of: ClassVar[str | None] = "fft"
    replays: ClassVar[bool] = True

    def replay_data(self, tasks, data_cfg, path, task_offset):
        return training_data(list(tasks), "train", data_cfg, path, task_offset=task_offset) if tasks else None


@dataclass(frozen=True)
class EWCMethod(FFTMethod):
    """FFT plus the online-EWC penalty; a finished stage folds its Fisher into the state."""

    def new_state(self, model):
        return OnlineEWC()

    def penalty(self, state, model):
        return state.penalty(model) if state is not None and state.active else None

    def finish(self, state, model, loop, stage, n_batches=20):
        """This stage's Fisher: squared BC-loss gradients of up to n_batches batches."""
        cfg, info = loop.cfg, loop.info
        gen = torch.Generator().manual_seed(cfg.seed + 17 * stage)
        batches = []
        for b in plan_epoch(len(loop.train), cfg.batch_size, cfg.seed + 1, stage)[:n_batches]:
            if len(b) < info.world:
                continue
            mine, _ = rank_slice(b, info)
            batches.append(to_model_batch(collate([loop.train[i] for i in mine]), model, loop.tokens,
                                          info.device, None, gen))

        def loss_fn(batch: dict) -> torch.Tensor:
            dist = model(batch)
            return model.loss(dist, batch["actions"], batch["mask"]) / info.world

        model.eval()
        state.consolidate(model, batches, loss_fn, lambda ps: all_reduce_grads(info, ps))
        model.train()


@dataclass(frozen=True)
class PackNetMethod(FFTMethod):
    """FFT under per-task ownership: the stage trains free weights, then prunes them and
    fine-tunes what it kept for a fifth of its epochs (at least one)."""
    keeps_last: ClassVar[bool] = True       # the pruned, fine-tuned model its owners describe
    masks_per_suite: ClassVar[bool] = True  # suite i sees only the weights of stages <= i

    def new_state(self, model):
        return PackNet(model)

    def learner(self, model, stage, prev_adapter, generator, state=None) -> Learner:
        if state is None:
            raise ValueError("packnet learner needs its PackNet state")
        return Learner(self, state.begin(model, stage), state=state)

    def after_backward(self, state, model):
        state.after_backward(model)

    def after_step(self, state, model):
        state.after_step(model)

    def finetune_epochs(self, epochs):
        return max(1, epochs // 5)

    def finetune_learner(self, state, model, stage):
        state.prune(model)
        return Learner(self, state.begin(model, stage, phase="finetune"), state=state)


REGISTRY: dict[str, Method] = {m.name: m for m in (
    FFTMethod("fft"), AdapterMethod("fpf"), ERMethod("er"), EWCMethod("ewc"), PackNetMethod("packnet"))}
BASELINES = tuple(REGISTRY)
