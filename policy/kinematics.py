"""Forward kinematics of the Franka Panda: the end-effector pose from the 7 joint angles.

The scripted and human demonstrations move the hand in Cartesian space (OSC deltas), so
the action is a simple function of where the hand is; the 9-D state carries only joint
angles, from which a small network would have to learn the arm's kinematics. The `small`
preset (`PolicyConfig.state_fk`) appends the flange pose computed here to the state
instead. The wire format and the demonstration files keep the paper's 9-D state.

Modified Denavit-Hartenberg parameters from Franka's documentation (robosuite's Panda
model has the same link offsets): T_i = RotX(alpha) TransX(a) RotZ(q_i) TransZ(d).
"""
from __future__ import annotations

import math

import torch

#            a        d       alpha
PANDA_DH = ((0.0,     0.333,  0.0),
            (0.0,     0.0,    -math.pi / 2),
            (0.0,     0.316,  math.pi / 2),
            (0.0825,  0.0,    math.pi / 2),
            (-0.0825, 0.384,  -math.pi / 2),
            (0.0,     0.0,    math.pi / 2),
            (0.088,   0.0,    math.pi / 2))
FLANGE_D = 0.107
FK_FEATURES = 12  # flange position (3) + rotation matrix (9), in the robot base frame
FK_POSITION_FEATURES = 3


_A = torch.tensor([a for a, _, _ in PANDA_DH], dtype=torch.float64)
_D = torch.tensor([d for _, d, _ in PANDA_DH], dtype=torch.float64)
_CA = torch.tensor([math.cos(alpha) for _, _, alpha in PANDA_DH], dtype=torch.float64)
_SA = torch.tensor([math.sin(alpha) for _, _, alpha in PANDA_DH], dtype=torch.float64)


def _links(q: torch.Tensor) -> torch.Tensor:
    """(N, 7) joint angles -> (N, 7, 4, 4) modified-DH link transforms, all in one go (a
    served step computes this for one state: per-link small ops cost about 1 ms of a 9 ms step)."""
    c, s = torch.cos(q), torch.sin(q)
    a, d, ca, sa = (t.to(q) for t in (_A, _D, _CA, _SA))   # q's dtype and device (a state on the GPU)
    zero, one = torch.zeros_like(q), torch.ones_like(q)
    return torch.stack([c, -s, zero, zero + a,
                        s * ca, c * ca, zero - sa, zero - d * sa,
                        s * sa, c * sa, zero + ca, zero + d * ca,
                        zero, zero, zero, one], -1).view(*q.shape, 4, 4)


def panda_flange_pose(joints: torch.Tensor) -> torch.Tensor:
    """joints (..., 7) radians -> (..., 4, 4) flange pose in the robot base frame."""
    shape = joints.shape[:-1]
    q = joints.reshape(-1, 7).to(torch.float64 if joints.dtype == torch.float64 else torch.float32)
    links = _links(q)
    pose = torch.eye(4, dtype=q.dtype, device=q.device).expand(q.shape[0], 4, 4)
    for i in range(len(PANDA_DH)):
        pose = pose @ links[:, i]
    flange = torch.eye(4, dtype=q.dtype, device=q.device)
    flange[2, 3] = FLANGE_D
    return (pose @ flange).reshape(*shape, 4, 4)


def panda_fk_features(joints: torch.Tensor, rotation: bool = True) -> torch.Tensor:
    """joints (..., 7) -> (..., 12): flange position and flattened rotation matrix, or with
    rotation=False (..., 3): the position alone."""
    pose = panda_flange_pose(joints)
    if not rotation:
        return pose[..., :3, 3].to(joints.dtype)
    feats = torch.cat([pose[..., :3, 3], pose[..., :3, :3].flatten(-2)], dim=-1)
    return feats.to(joints.dtype)
