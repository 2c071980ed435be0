"""What Foxglove's 3D and Image panels need of a LIBERO scene, as official Foxglove messages.

Frames (`foxglove.FrameTransforms` on /tf, one message per step):
  world -> robot0_base -> end_effector -> eye_in_hand     (eye_in_hand rides on the hand)
  world -> agentview
Camera frames are optical frames (z forward, x right, y down), the convention of
`foxglove.CameraCalibration`; MuJoCo cameras look down -z with y up, so their rotation is
turned by 180 degrees about x. Calibrations are pinhole, from MuJoCo's vertical field of
view (`cam_fovy`) and the image size: fy = fx = (H / 2) / tan(fovy / 2), centre (W / 2, H / 2).
"""
from __future__ import annotations

import math
from typing import Any

import mujoco
import numpy as np
from foxglove.messages import CameraCalibration, FrameTransform, FrameTransforms, Quaternion, Timestamp, Vector3

WORLD, BASE, EEF = "world", "robot0_base", "end_effector"
BASE_BODY, EEF_SITE = "robot0_base", "gripper0_grip_site"
# image frame id -> (MuJoCo camera, parent frame)
CAMERAS = {"agentview": ("agentview", WORLD), "eye_in_hand": ("robot0_eye_in_hand", EEF)}
_OPTICAL = np.diag([1.0, -1.0, -1.0])


def stamp(ns: int) -> Timestamp:
    return Timestamp(sec=int(ns // 1_000_000_000), nsec=int(ns % 1_000_000_000))


def physics(sim: Any) -> tuple[mujoco.MjModel, mujoco.MjData]:
    """The raw MuJoCo model and data behind robosuite's MjSim (or a (model, data) pair)."""
    if isinstance(sim, tuple):
        return sim
    return getattr(sim.model, "_model", sim.model), getattr(sim.data, "_data", sim.data)


def _id(model, kind, name: str) -> int:
    i = mujoco.mj_name2id(model, kind, name)
    if i < 0:
        raise KeyError(f"the scene has no {kind.name[6:].lower()} named {name!r}")
    return i


def world_poses(sim: Any) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """frame -> (position (3,), rotation (3, 3)) in the world, for every frame above."""
    model, data = physics(sim)
    body, site = _id(model, mujoco.mjtObj.mjOBJ_BODY, BASE_BODY), _id(model, mujoco.mjtObj.mjOBJ_SITE, EEF_SITE)
    poses = {BASE: (data.xpos[body].copy(), data.xmat[body].reshape(3, 3).copy()),
             EEF: (data.site_xpos[site].copy(), data.site_xmat[site].reshape(3, 3).copy())}
    for frame, (camera, _) in CAMERAS.items():
        c = _id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        poses[frame] = (data.cam_xpos[c].copy(), data.cam_xmat[c].reshape(3, 3) @ _OPTICAL)
    return poses


def _quaternion(rot: np.ndarray) -> Quaternion:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(rot, dtype=np.float64).reshape(-1))  # w, x, y, z
    return Quaternion(x=float(q[1]), y=float(q[2]), z=float(q[3]), w=float(q[0]))


def _transform(t_ns: int, parent: str, child: str, poses: dict) -> FrameTransform:
    pos, rot = poses[child]
    if parent != WORLD:  # child in its parent's frame
        ppos, prot = poses[parent]
        pos, rot = prot.T @ (pos - ppos), prot.T @ rot
    return FrameTransform(timestamp=stamp(t_ns), parent_frame_id=parent, child_frame_id=child,
                          translation=Vector3(x=float(pos[0]), y=float(pos[1]), z=float(pos[2])),
                          rotation=_quaternion(rot))


def transforms(sim: Any, t_ns: int) -> FrameTransforms:
    poses = world_poses(sim)
    edges = [(WORLD, BASE), (BASE, EEF)] + [(parent, frame) for frame, (_, parent) in CAMERAS.items()]
    return FrameTransforms(transforms=[_transform(t_ns, p, c, poses) for p, c in edges])


def calibration(sim: Any, frame: str, width: int, height: int, t_ns: int) -> CameraCalibration:
    model, _ = physics(sim)
    fovy = float(model.cam_fovy[_id(model, mujoco.mjtObj.mjOBJ_CAMERA, CAMERAS[frame][0])])
    f = (height / 2) / math.tan(math.radians(fovy) / 2)
    cx, cy = width / 2, height / 2
    return CameraCalibration(timestamp=stamp(t_ns), frame_id=frame, width=width, height=height,
                             distortion_model="plumb_bob", D=[0.0] * 5,
                             K=[f, 0.0, cx, 0.0, f, cy, 0.0, 0.0, 1.0],
                             R=[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                             P=[f, 0.0, cx, 0.0, 0.0, f, cy, 0.0, 0.0, 0.0, 1.0, 0.0])
