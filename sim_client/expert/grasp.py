"""Grasping for the scripted expert: per-object grasp parameters (grasp_params.json) and
ranked grasp candidates that respect each object's geometry (a bowl's rim, a pot's handle,
a book's spine), tried in turn until one holds through a slow test lift.
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

import numpy as np

from sim_client.expert.geometry import Clearance, Scene, category
from sim_client.expert.motion import OPEN, Motion
from sim_client.expert.fixtures import blocking_drawer, nudge_drawer

GRASP_PARAMS_FILE = Path(__file__).with_name("grasp_params.json")
MAX_OPENING_HALF = 0.036  # the Panda hand opens to ~8 cm


class SkillFailed(Exception):
    """A skill could not complete (the message says why)."""


@lru_cache(maxsize=1)
def _all_params() -> dict:
    return json.loads(GRASP_PARAMS_FILE.read_text())


def grasp_params(object_name: str) -> dict:
    table = _all_params()
    return {**table["default"], **table.get(category(object_name), {})}


def grasp_candidates(scene: Scene, motion: Motion, obj: str, p: dict):
    """Grasps for `obj`, best first: (key, world point, closing axis, box) each.

    `key` names the candidate (a rim angle, a side and slide) so a grasp that failed
    (blocked on the way down, or slipped) can be skipped on the next try.
    """
    box = scene.object_box(obj)
    rot = scene.object_rot(obj)
    ext, mid = scene.local_extents(obj)
    center = scene.object_pos(obj) + rot @ mid
    clear = Clearance(scene, set(scene.subtree(scene.object_body(obj))))
    z = max(box.hi[2] - p["depth"], box.lo[2] + 0.008)
    out = []
    if p["mode"] == "rim":
        # Pinch the wall with a radial closing axis, on the side with most free space.
        # The rim is a circle in the object's own xy plane: a bowl that fell over
        # (leaning on the ramekin it slid off) is pinched where its wall is upright,
        # at the two rim points level with the rim's centre, never on its low side.
        radius = float(np.mean(ext[:2]))
        tilt = float(np.degrees(np.arccos(np.clip(rot[2, 2], -1.0, 1.0))))
        rim_center = center + rot[:, 2] * ext[2]
        tilted = tilt > 15.0
        n_ang = 16 if tilted else 8
        for k, ang in enumerate(np.linspace(0, 2 * np.pi, n_ang, endpoint=False)):
            u = np.array([np.cos(ang), np.sin(ang), 0.0])
            if tilted:
                u = rot @ u
                if abs(u[2]) > 0.35:
                    continue  # the wall slopes there: a horizontal pinch would squeeze it out
                cand = rim_center + u * (radius - p["rim_inset"])
                cand[2] = max(cand[2] - p["depth"], box.lo[2] + 0.008)
            else:
                cand = center + u * (float(np.mean(box.half[:2])) - p["rim_inset"])
                cand[2] = z
            flat = np.array([u[0], u[1], 0.0]) / max(np.linalg.norm(u[:2]), 1e-9)
            reach = -0.2 * np.linalg.norm(cand[:2] - motion.eef_pos()[:2]) + _reach_penalty(scene, cand)
            score = clear.score(cand, flat, opening=0.042) + reach
            out.append((score, ("rim", k), cand, flat))
    elif p["mode"] == "handle":
        point = scene.object_pos(obj) + rot @ np.asarray(p["handle_offset"])
        axis = rot @ np.asarray(p.get("handle_axis", [0.0, 1.0, 0.0]))
        out.append((0.0, ("handle",), point, axis))
        # further along the handle (handle_slides, metres along handle_length_axis):
        # only tried once the grasp at the handle point failed (a moka pot beside the
        # handle blocks the open fingers), the one with most room for the hand first
        length_axis = rot @ np.asarray(p.get("handle_length_axis", [1.0, 0.0, 0.0]))
        flat = np.array([axis[0], axis[1], 0.0]) / max(np.linalg.norm(axis[:2]), 1e-9)
        for n, t in enumerate(p.get("handle_slides", [])):
            cand = point + float(t) * length_axis
            score = -10.0 + clear.score(cand, flat, opening=0.042) - 2.0 * abs(t) - 1e-6 * n
            out.append((score, ("handle", n), cand, axis))
    else:
        # Close across a horizontal side the hand can span (the narrower one if none),
        # sliding the grasp along the other side to where the hand has most room.
        horiz = [i for i in range(3) if abs(rot[2, i]) < 0.7]
        horiz = horiz if len(horiz) >= 2 else [0, 1]
        fits = [i for i in horiz if ext[i] <= MAX_OPENING_HALF] or [min(horiz, key=lambda i: ext[i])]
        for i in fits:
            u = rot[:, i].copy()
            along = rot[:, [j for j in horiz if j != i][0]].copy()
            slide = min(0.4 * ext[[j for j in horiz if j != i][0]], 0.03)
            for n, t in enumerate((0.0, -slide, slide)):
                cand = center + t * along
                cand[2] = z
                flat_u = np.array([u[0], u[1], 0.0]) / max(np.linalg.norm(u[:2]), 1e-9)
                score = (clear.score(cand, flat_u, opening=ext[i] + 0.02) - 2.0 * abs(t)
                         + _reach_penalty(scene, cand) - 1e-6 * n)
                out.append((score, ("side", i, n), cand, u))
    out.sort(key=lambda c: -c[0])
    result = []
    for _, key, point, axis in out:
        axis = np.array([axis[0], axis[1], 0.0])
        axis /= max(np.linalg.norm(axis), 1e-9)
        point = np.array([point[0], point[1], point[2] if p["mode"] == "rim" else z])
        result.append((key, point, axis, box))
    return result


COMFORT_REACH = 0.72  # metres from the robot base (horizontal) the hand reaches easily


def _reach_penalty(scene: Scene, point: np.ndarray) -> float:
    """Negative score for grasps near the edge of the arm's workspace (a far-side rim
    point of a bowl at the back of the table is out of reach; its near side is not)."""
    dist = float(np.linalg.norm(np.asarray(point)[:2] - scene.robot_base()[:2]))
    return -20.0 * max(0.0, dist - COMFORT_REACH)


def grasp_pose(scene: Scene, motion: Motion, obj: str, p: dict, skip=()):
    """The best grasp not in `skip`: world point, closing axis, box and its key."""
    cands = grasp_candidates(scene, motion, obj, p)
    for key, point, axis, box in cands:
        if key not in skip:
            return point, axis, box, key
    key, point, axis, box = cands[0]
    return point, axis, box, key


GRASP_TRIES = 3


def grasp_securely(scene: Scene, motion: Motion, obj: str, p: dict):
    """Take hold of `obj`, trying the next-best grasp when one fails, and return the
    object's box before the grasp.

    A grasp fails when the hand cannot get down to it (the forearm or hand meets a
    fixture next to the object) or when a short, slow test lift leaves the object
    behind (a thin wall pinched at a bad spot). The failed grasp is remembered for the
    episode (motion.failed_grasps), so a retry of the whole skill also skips it.
    """
    rng = motion.rng
    failed = motion.failed_grasps.setdefault(obj, set())
    last = ""
    nudged = False
    for _ in range(GRASP_TRIES):
        point, axis, box, key = grasp_pose(scene, motion, obj, p, failed)
        motion.set_yaw_for_axis(axis)
        above = point + np.array([0, 0, rng.uniform(0.08, 0.12)])
        motion.grip = OPEN
        motion.transit(above, tol=0.015, max_steps=70)
        # re-aim from above: the object may have moved (settling, nudged by the approach)
        point, axis, box, key = grasp_pose(scene, motion, obj, p, failed)
        motion.set_yaw_for_axis(axis)
        motion.move_to(point + [0, 0, 0.02], tol=0.01, max_steps=30, precise=True)
        motion.move_to(point, tol=0.008, max_steps=25, precise=True)
        if motion.eef_pos()[2] > point[2] + 0.015 and scene.robot_blocked_by(obj):
            last = f"the hand could not get down to {obj}"
            blocker = None if nudged else blocking_drawer(scene, obj)
            motion.move_to(motion.eef_pos() + [0, 0, 0.05], tol=0.02, max_steps=15)
            if blocker is not None:
                # an open drawer is in the way (its handle above the object): push it
                # back a little and try the same grasp again
                nudged = True
                nudge_drawer(scene, motion, *blocker)
            else:
                failed.add(key)
            continue
        motion.grip_firmly(min_steps=int(rng.integers(8, 11)))
        if motion.finger_gap() < 0.004:
            failed.add(key)
            last = f"grasp of {obj} closed on nothing"
            motion.open_gripper(5)
            motion.move_to(motion.eef_pos() + [0, 0, 0.05], tol=0.02, max_steps=15)
            continue
        # a held object rises with the hand (a rim-pinched bowl tilts as it comes up, so
        # its centre rises less than the hand); a lost one stays put, fingers shut
        z0, hand0 = scene.object_box(obj).center[2], motion.eef_pos()[2]
        motion.move_to(motion.eef_pos() + [0, 0, 0.04], tol=0.01, max_steps=15, precise=True)
        rise = motion.eef_pos()[2] - hand0
        if motion.finger_gap() < 0.003 or scene.object_box(obj).center[2] - z0 < 0.3 * rise:
            failed.add(key)
            last = f"{obj} slipped out of the grasp"
            motion.open_gripper(5)
            motion.move_to(motion.eef_pos() + [0, 0, 0.04], tol=0.02, max_steps=15)
            continue
        return box
    raise SkillFailed(last)
