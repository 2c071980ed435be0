"""Privileged geometry for the scripted expert: object boxes, sites, joints, from MuJoCo."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_CORNERS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)


@dataclass
class Box:
    lo: np.ndarray  # world-frame axis-aligned bounds
    hi: np.ndarray

    @property
    def center(self) -> np.ndarray:
        return (self.lo + self.hi) / 2

    @property
    def half(self) -> np.ndarray:
        return (self.hi - self.lo) / 2


class Scene:
    """Read-only queries on the live MuJoCo model of a LIBERO task."""

    def __init__(self, libero_env):
        self.le = libero_env
        self.sim = libero_env.sim
        self.m = self.sim.model._model
        self.d = self.sim.data._data
        self._children: dict[int, list[int]] = {}
        for b in range(1, self.m.nbody):
            self._children.setdefault(int(self.m.body_parentid[b]), []).append(b)

    # -- bodies and geoms -----------------------------------------------------------------
    def subtree(self, body_id: int) -> list[int]:
        out, todo = [], [body_id]
        while todo:
            b = todo.pop()
            out.append(b)
            todo.extend(self._children.get(b, []))
        return out

    def collision_geoms(self, body_ids) -> list[int]:
        body_ids = set(body_ids)
        return [
            g for g in range(self.m.ngeom)
            if self.m.geom_bodyid[g] in body_ids and self.collides(g)
        ]

    def collides(self, g: int) -> bool:
        # MuJoCo pairs geoms by contype/conaffinity bits; some LIBERO assets (microwave)
        # collide through conaffinity only. Pure visual geoms have both at zero.
        return self.m.geom_contype[g] != 0 or self.m.geom_conaffinity[g] != 0

    def geom_box(self, geoms) -> Box:
        lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
        for g in geoms:
            c, h = self.m.geom_aabb[g][:3], self.m.geom_aabb[g][3:]
            rot = self.d.geom_xmat[g].reshape(3, 3)
            pts = (_CORNERS * h + c) @ rot.T + self.d.geom_xpos[g]
            lo, hi = np.minimum(lo, pts.min(0)), np.maximum(hi, pts.max(0))
        return Box(lo, hi)

    def object_body(self, name: str) -> int:
        return int(self.le.obj_body_id[name])

    def object_pos(self, name: str) -> np.ndarray:
        return np.array(self.d.xpos[self.object_body(name)])

    def object_rot(self, name: str) -> np.ndarray:
        return np.array(self.d.xmat[self.object_body(name)]).reshape(3, 3)

    def object_box(self, name: str) -> Box:
        return self.geom_box(self.collision_geoms(self.subtree(self.object_body(name))))

    def local_extents(self, name: str) -> np.ndarray:
        """Half extents of the object along its own x, y, z axes."""
        rot = self.object_rot(name)
        pos = self.object_pos(name)
        lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
        for g in self.collision_geoms(self.subtree(self.object_body(name))):
            c, h = self.m.geom_aabb[g][:3], self.m.geom_aabb[g][3:]
            grot = self.d.geom_xmat[g].reshape(3, 3)
            pts = ((_CORNERS * h + c) @ grot.T + self.d.geom_xpos[g] - pos) @ rot
            lo, hi = np.minimum(lo, pts.min(0)), np.maximum(hi, pts.max(0))
        return (hi - lo) / 2, (hi + lo) / 2

    # -- sites and joints ------------------------------------------------------------------
    def site_pos(self, name: str) -> np.ndarray:
        return np.array(self.sim.data.get_site_xpos(name))

    def site_mat(self, name: str) -> np.ndarray:
        return np.array(self.sim.data.get_site_xmat(name)).reshape(3, 3)

    def site_size(self, name: str) -> np.ndarray:
        return np.asarray(self.le.object_sites_dict[name].size, dtype=float)

    def is_site(self, name: str) -> bool:
        return name in self.le.object_sites_dict

    def joint_qpos(self, joint: str) -> float:
        return float(self.sim.data.qpos[self.sim.model.get_joint_qpos_addr(joint)])

    def joint_axis_world(self, joint: str) -> np.ndarray:
        j = self.m.joint(joint).id
        b = self.m.jnt_bodyid[j]
        return self.d.xmat[b].reshape(3, 3) @ self.m.jnt_axis[j]

    def joint_anchor(self, joint: str) -> np.ndarray:
        return np.array(self.d.xanchor[self.m.joint(joint).id])

    def joint_range(self, joint: str) -> np.ndarray:
        return np.array(self.m.jnt_range[self.m.joint(joint).id])

    def joint_body(self, joint: str) -> int:
        return int(self.m.jnt_bodyid[self.m.joint(joint).id])

    def robot_base(self) -> np.ndarray:
        return np.array(self.d.xpos[self.m.body("robot0_base").id])

    def robot_blocked_by(self, obj: str) -> list[str]:
        """Bodies other than `obj` (and the robot) that the robot is touching now."""
        own = set(self.subtree(self.object_body(obj)))
        out = set()
        for i in range(self.d.ncon):
            c = self.d.contact[i]
            b1, b2 = int(self.m.geom_bodyid[c.geom1]), int(self.m.geom_bodyid[c.geom2])
            r1, r2 = (self.m.body(b).name.startswith(("robot0", "gripper0")) for b in (b1, b2))
            if r1 == r2:
                continue
            other = b2 if r1 else b1
            if other not in own:
                out.add(self.m.body(other).name)
        return sorted(out)

    def holds(self, predicate: list[str]) -> bool:
        return bool(self.le._eval_predicate(predicate))


def category(object_name: str) -> str:
    """'akita_black_bowl_1' -> 'akita_black_bowl'."""
    head, _, tail = object_name.rpartition("_")
    return head if tail.isdigit() else object_name


class Clearance:
    """How much free space the open hand has around a candidate grasp.

    Obstacles are the collision geoms of everything except the robot and the object being
    grasped, treated as oriented boxes; geoms lying wholly below the fingertips (table,
    drawer floor, the plate under a bowl) do not count.
    """

    def __init__(self, scene: Scene, ignore_bodies: set[int]):
        self.scene = scene
        m = scene.m
        robot_root = {b for b in range(m.nbody) if m.body(b).name.startswith(("robot0", "gripper0"))}
        skip = set(ignore_bodies) | robot_root
        self.geoms = [g for g in range(m.ngeom) if scene.collides(g) and m.geom_bodyid[g] not in skip]

    def score(self, point: np.ndarray, axis: np.ndarray, opening: float = 0.045) -> float:
        """Sum over hand sample points of the free distance (capped at 5 cm)."""
        return float(self._distances(point, axis, opening).sum())

    def collisions(self, point: np.ndarray, axis: np.ndarray, opening: float = 0.045) -> int:
        """How many hand sample points lie inside (or within 5 mm of) an obstacle."""
        return int((self._distances(point, axis, opening) < 0.005).sum())

    def _distances(self, point: np.ndarray, axis: np.ndarray, opening: float) -> np.ndarray:
        m, d = self.scene.m, self.scene.d
        across = np.array([-axis[1], axis[0], 0.0])
        samples = []
        for side in (-1.0, 1.0):
            for dz in (0.0, 0.03, 0.06):
                for da in (-0.01, 0.01):
                    samples.append(point + side * opening * axis + da * across + [0, 0, dz])
        for t in np.linspace(-0.1, 0.1, 7):  # the hand is ~20 cm long along the axis
            for dz in (0.04, 0.08, 0.12, 0.18, 0.24):  # hand, then wrist above it
                for da in (-0.035, 0.0, 0.035):  # the hand is ~7 cm thick across
                    samples.append(point + t * axis + da * across + [0, 0, dz])
        pts = np.array(samples)
        best = np.full(len(pts), 0.05)
        for g in self.geoms:
            c, h = m.geom_aabb[g][:3], m.geom_aabb[g][3:]
            rot = d.geom_xmat[g].reshape(3, 3)
            local = (pts - d.geom_xpos[g]) @ rot - c
            top = (d.geom_xpos[g] + rot @ c)[2] + np.abs(rot @ h)[2]
            if top < point[2] - 0.002:
                continue
            out = np.maximum(np.abs(local) - h, 0.0)
            best = np.minimum(best, np.linalg.norm(out, axis=1))
        return best


def path_top(scene: Scene, start_xy, end_xy, radius: float, ignore_bodies: set[int]) -> float:
    """Highest collision surface within `radius` of the straight path start_xy -> end_xy.

    Used to carry a held object over fixtures (a cabinet between the table and a drawer).
    The robot and the held object are ignored.
    """
    m = scene.m
    start, end = np.asarray(start_xy, float), np.asarray(end_xy, float)
    pts = start + np.linspace(0, 1, 12)[:, None] * (end - start)
    top = -np.inf
    for g in range(m.ngeom):
        b = m.geom_bodyid[g]
        if not scene.collides(g) or b in ignore_bodies or m.body(b).name.startswith(("robot0", "gripper0")):
            continue
        box = scene.geom_box([g])
        gap = np.maximum(np.maximum(box.lo[:2] - pts, pts - box.hi[:2]), 0.0)
        if np.min(np.linalg.norm(gap, axis=1)) < radius:
            top = max(top, box.hi[2])
    return float(top)
