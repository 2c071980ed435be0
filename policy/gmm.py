"""Gaussian-mixture action distribution: NLL for training, the most likely mode's mean for acting."""
from __future__ import annotations

from typing import NamedTuple

import torch


class GMMParams(NamedTuple):
    means: torch.Tensor   # (B, T, K, A) in [-1, 1]
    scales: torch.Tensor  # (B, T, K, A) >= min_std
    logits: torch.Tensor  # (B, T, K)


def gmm_log_prob(dist: GMMParams, actions: torch.Tensor) -> torch.Tensor:
    """actions (B, T, A) -> log p (B, T) under the mixture of diagonal Gaussians."""
    a = actions.float()[:, :, None, :]
    comp = torch.distributions.Normal(dist.means, dist.scales).log_prob(a).sum(-1)  # (B, T, K)
    return torch.logsumexp(comp + torch.log_softmax(dist.logits, dim=-1), dim=-1)


def gmm_nll(dist: GMMParams, actions: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    nll = -gmm_log_prob(dist, actions)
    if mask is None:
        return nll.mean()
    m = mask.to(nll.dtype)
    return (nll * m).sum() / m.sum().clamp_min(1.0)


def gmm_mode_mean(dist: GMMParams) -> torch.Tensor:
    """(B, T, A): mean of the mixture component with the highest weight."""
    k = dist.logits.argmax(dim=-1)  # (B, T)
    idx = k[..., None, None].expand(*k.shape, 1, dist.means.shape[-1])
    return dist.means.gather(2, idx).squeeze(2)


def gmm_mode_l1(dist: GMMParams, actions: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Mean |action - mean of the most probable mode| over dimensions and (valid) steps.

    The NLL alone is dominated by near-constant dimensions (rotations, the +-1 gripper): an
    L1 on the mode the policy acts with weighs every dimension by its error in action units."""
    err = (gmm_mode_mean(dist) - actions.float()).abs().mean(-1)  # (B, T)
    if mask is None:
        return err.mean()
    m = mask.to(err.dtype)
    return (err * m).sum() / m.sum().clamp_min(1.0)
