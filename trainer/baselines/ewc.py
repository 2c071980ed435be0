"""Online elastic weight consolidation (paper B.1; LIBERO's hyperparameters).

Loss for stage k: L_BC + sum_i lambda/2 * F_i (theta_i - theta*_i)^2, with the Fisher
diagonal estimated from squared batch gradients of the BC loss on the finished stage and
accumulated online: F~_k = gamma F~_{k-1} + (1 - gamma) F_k (the first stage: F~_0 = F_0).
"""
from __future__ import annotations

from typing import Callable, Iterable

import torch
import torch.nn as nn


class OnlineEWC:
    def __init__(self, lam: float = 5e4, gamma: float = 0.9):
        self.lam, self.gamma = lam, gamma
        self.fisher: dict[str, torch.Tensor] = {}
        self.anchor: dict[str, torch.Tensor] = {}

    @property
    def active(self) -> bool:
        return bool(self.fisher)

    def penalty(self, model: nn.Module) -> torch.Tensor:
        total = None
        for name, p in model.named_parameters():
            if name in self.fisher and p.requires_grad:
                if self.fisher[name].device != p.device:  # loaded from a file: move once
                    self.fisher[name], self.anchor[name] = self.fisher[name].to(p.device), self.anchor[name].to(p.device)
                term = (self.fisher[name] * (p - self.anchor[name]) ** 2).sum()
                total = term if total is None else total + term
        if total is None:
            return torch.zeros(())
        return 0.5 * self.lam * total

    def consolidate(self, model: nn.Module, batches: Iterable, loss_fn: Callable[[object], torch.Tensor],
                    reduce_grads: Callable[[list[nn.Parameter]], None] | None = None) -> int:
        """Estimate this stage's Fisher at the current weights and fold it in; returns batches used."""
        params = {n: p for n, p in model.named_parameters() if p.requires_grad}
        new = {n: torch.zeros_like(p, dtype=torch.float32) for n, p in params.items()}
        count = 0
        for batch in batches:
            model.zero_grad(set_to_none=True)
            loss_fn(batch).backward()
            if reduce_grads is not None:
                reduce_grads(list(params.values()))
            for n, p in params.items():
                if p.grad is not None:
                    new[n] += p.grad.detach().float() ** 2
            count += 1
        model.zero_grad(set_to_none=True)
        if count == 0:
            raise ValueError("EWC needs at least one batch to estimate the Fisher information")
        for n in new:
            new[n] /= count
            self.fisher[n] = (self.gamma * self.fisher[n] + (1 - self.gamma) * new[n]) if n in self.fisher else new[n]
            self.anchor[n] = params[n].detach().clone().float()
        return count

    def state_tensors(self) -> dict[str, torch.Tensor]:
        out = {f"fisher.{n}": t for n, t in self.fisher.items()}
        out.update({f"anchor.{n}": t for n, t in self.anchor.items()})
        return out

    def load_state_tensors(self, tensors: dict[str, torch.Tensor]) -> None:
        self.fisher = {k[len("fisher."):]: v for k, v in tensors.items() if k.startswith("fisher.")}
        self.anchor = {k[len("anchor."):]: v for k, v in tensors.items() if k.startswith("anchor.")}
