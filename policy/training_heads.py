"""The training-only heads of a TAILPolicy: they shape what the base's features carry and
are never adapted or served (the policy acts from its GMM head alone).

FutureHead: from the decoder's output at a step, the next `future_steps` actions.
WaypointHead: from one frame's image features and the task embedding, where the hand will be
when the gripper next closes and next opens.
"""
from __future__ import annotations

import torch
import torch.nn as nn

from policy.config import PolicyConfig


class FutureHead(nn.Module):
    """Training only: the next `future_steps` actions from the decoder's output at a step,
    h (..., n_embd) -> (..., future_steps, action_dim) in [-1, 1]. Base weights, never adapted
    and never served: it exists to make the features say where the approach goes."""

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        self.cfg = cfg
        self.mlp = nn.Sequential(nn.Linear(cfg.n_embd, cfg.head_hidden), nn.ReLU(),
                                 nn.Linear(cfg.head_hidden, cfg.future_steps * cfg.action_dim))

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.mlp(h.float())).view(*h.shape[:-1], self.cfg.future_steps, self.cfg.action_dim)


class WaypointHead(nn.Module):
    """Training only: from one frame's image features (every view, no state) and the task
    embedding (which of two alike bowls is meant), where the hand will be at the next grasp and
    the next release: img (..., n_views * embed_dim), task (..., embed_dim) -> (..., 2, 3), the
    two flange positions in decimetres. Base weights, never adapted and never served."""

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear((cfg.n_views + 1) * cfg.embed_dim, cfg.head_hidden), nn.ReLU(),
                                 nn.Linear(cfg.head_hidden, 6))

    def forward(self, img: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        out = self.mlp(torch.cat([img.float(), task.float().expand(*img.shape[:-1], -1)], dim=-1))
        return out.view(*img.shape[:-1], 2, 3)  # (..., event, xyz)


def masked_l1(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean |pred - target| over the last axis, averaged over the places `mask` (pred.shape[:-1]) marks."""
    err = (pred.float() - target.float()).abs().mean(-1)
    m = mask.to(err.dtype)
    return (err * m).sum() / m.sum().clamp_min(1.0)
