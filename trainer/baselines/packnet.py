"""PackNet (Mallya & Lazebnik 2018, as LIBERO runs it): per-task ownership of weights.

Every Linear/Conv weight element has an owner: the stage that kept it, or FREE. In
stage k the FREE elements train (owned ones are held fixed, weight decay included);
after training, 75% of the FREE elements of each layer (the smallest by magnitude) are
released (set to 0, stay FREE) and the rest become stage k's; then those are fine-tuned
alone. Biases, norms and embeddings train in stage 0 only. Suite i is evaluated with the
elements owned by stages <= i and everything else zeroed.
"""
from __future__ import annotations

import torch
import torch.nn as nn

FREE = 255


class PackNet:
    def __init__(self, model: nn.Module, prune_fraction: float = 0.75):
        if not 0.0 < prune_fraction < 1.0:
            raise ValueError(f"prune fraction must be in (0, 1), got {prune_fraction}")
        self.prune_fraction = prune_fraction
        self.names = [f"{mn}.weight" for mn, m in model.named_modules() if isinstance(m, (nn.Linear, nn.Conv2d))]
        params = dict(model.named_parameters())
        self.owner = {n: torch.full(params[n].shape, FREE, dtype=torch.uint8) for n in self.names}
        self.stage, self.phase = 0, "train"
        self._held: dict[str, torch.Tensor] = {}

    def begin(self, model: nn.Module, stage: int, phase: str = "train") -> list[nn.Parameter]:
        """Mark what trains in (stage, phase) and remember the values that must not move."""
        if stage >= FREE:
            raise ValueError(f"PackNet supports at most {FREE} stages")
        self.stage, self.phase = stage, phase
        params = dict(model.named_parameters())
        trainable = []
        for n, p in params.items():
            on = n in self.owner or (stage == 0 and phase == "train")
            p.requires_grad_(on)
            if on:
                trainable.append(p)
        self._held = {n: params[n].detach().clone() for n in self.names}
        return trainable

    def _mask(self, name: str) -> torch.Tensor:
        return self.owner[name] == (FREE if self.phase == "train" else self.stage)

    @torch.no_grad()
    def after_backward(self, model: nn.Module) -> None:
        params = dict(model.named_parameters())
        for n in self.names:
            g = params[n].grad
            if g is not None:
                g.mul_(self._mask(n).to(g.device, g.dtype))

    @torch.no_grad()
    def after_step(self, model: nn.Module) -> None:
        """Undo whatever the optimizer (weight decay, momentum) did to held elements."""
        params = dict(model.named_parameters())
        for n in self.names:
            p = params[n]
            p.copy_(torch.where(self._mask(n).to(p.device), p, self._held[n].to(p.device)))

    @torch.no_grad()
    def prune(self, model: nn.Module) -> dict[str, float]:
        """Keep the largest (1 - fraction) of each layer's FREE elements for this stage."""
        params = dict(model.named_parameters())
        kept = total = 0
        for n in self.names:
            p, own = params[n], self.owner[n]
            free = own == FREE
            n_free = int(free.sum())
            if n_free == 0:
                continue
            mag = p.detach().abs().float().cpu()
            n_keep = max(1, int(round(n_free * (1 - self.prune_fraction))))
            threshold = torch.topk(mag[free], n_keep).values.min()
            keep = free & (mag >= threshold)
            own[keep] = self.stage
            p.masked_fill_((free & ~keep).to(p.device), 0.0)
            kept += int(keep.sum())
            total += n_free
        return {"kept": kept, "free_before": total}

    @torch.no_grad()
    def weights_for(self, state: dict[str, torch.Tensor], suite_stage: int) -> dict[str, torch.Tensor]:
        """A copy of `state` as suite `suite_stage` sees it: later stages' elements zeroed."""
        out = dict(state)
        for n in self.names:
            visible = self.owner[n] <= suite_stage  # FREE (255) is never visible
            out[n] = state[n] * visible.to(state[n].device, state[n].dtype)
        return out

    def state_tensors(self) -> dict[str, torch.Tensor]:
        return {f"owner.{n}": t for n, t in self.owner.items()}

    def load_state_tensors(self, tensors: dict[str, torch.Tensor]) -> None:
        for k, v in tensors.items():
            if k.startswith("owner."):
                self.owner[k[len("owner."):]] = v.to(torch.uint8)
