"""Skills of the scripted expert, one per BDDL goal predicate family.

pick_place: `on` / `in` / stacking (lift the object, carry, set it down or drop it in)
push:       `on` for objects marked `push` in grasp_params.json (e.g. a plate)
drawer:     `open` / `close` of a sliding drawer region (pull its handle / push its front)
hinge_door: `close` (and `open`) of a microwave door (push the door round its hinge)
knob:       `turnon` / `turnoff` of a stove (pinch the knob and turn the wrist)
Each skill reads privileged state through Scene and acts through Motion.
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

import numpy as np

from sim_client.expert_geometry import Clearance, Scene, category, path_top
from sim_client.expert_motion import CLOSE, OPEN, Motion, rotation_error, yaw_rotation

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


# -- pick and place ------------------------------------------------------------------------
def _grasp_candidates(scene: Scene, motion: Motion, obj: str, p: dict):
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


def _grasp_pose(scene: Scene, motion: Motion, obj: str, p: dict, skip=()):
    """The best grasp not in `skip`: world point, closing axis, box and its key."""
    cands = _grasp_candidates(scene, motion, obj, p)
    for key, point, axis, box in cands:
        if key not in skip:
            return point, axis, box, key
    key, point, axis, box = cands[0]
    return point, axis, box, key


def _place_target(scene: Scene, obj: str, target: str, relation: str):
    """Where the object's body origin should end up (xy) and the support height (z)."""
    if scene.is_site(target):
        return _place_in_site(scene, obj, target, relation)
    box = scene.object_box(target)
    return scene.object_pos(target)[:2], box.hi[2], False


FINGER_ROOM = 0.025  # beside a held object, per side, for the fingers to go down with it


def _place_in_site(scene: Scene, obj: str, target: str, relation: str):
    """_place_target for a region site (a drawer's, a container's, a compartment's)."""
    pos = scene.site_pos(target)
    size = scene.site_size(target)
    parent = scene.le.object_sites_dict[target].parent_name
    top = pos[2] + abs(scene.site_mat(target) @ size)[2]
    joints = scene.le.object_sites_dict[target].joints
    half = abs(scene.site_mat(target) @ size)
    ext, _ = scene.local_extents(obj)
    narrow = min(half[:2]) < min(ext[:2]) + FINGER_ROOM
    if _is_compartment(scene, target, relation):
        pos = pos.copy()
        pos[:2] = _between_walls(scene, target)
    if relation == "in" and (parent in scene.le.objects_dict or (not joints and narrow)):
        # a container (basket, tray), or a compartment too narrow for the fingers to
        # go down into with the object (a caddy's book slot): clear its walls, drop
        top = max(top, scene.object_box(parent).hi[2])
    elif relation == "in":
        # a drawer: aim at the part of the region that sticks out of the cabinet
        half = abs(scene.site_mat(target) @ size)
        top = pos[2] - half[2] * 0.5
        joints = scene.le.object_sites_dict[target].joints
        if joints:
            fixture = scene.le.get_object(parent)
            pull = _open_sign(fixture) * scene.joint_axis_world(joints[0])
            pull[2] = 0.0
            pull /= max(np.linalg.norm(pull), 1e-9)
            reach = max(float(abs(pull[:2]) @ half[:2]) - 0.012, 0.0)
            pos = pos + pull * reach
            tip = _tip_plan(scene, obj, target, relation)
            if tip is not None:
                pos = np.array([*tip[0], pos[2]])
    elif relation == "on":
        top = pos[2] + size[2]
    return pos[:2], top, relation == "in"


TIP_MARGIN = 0.012  # gap left between a drawer's wall and an object stood up to be tipped


def _tip_plan(scene: Scene, obj: str, target: str, relation: str):
    """For an upright object going `in` a drawer that it would stand taller than (its
    origin would be above the region's top, so standing it does not count as in: a
    ketchup bottle in a 6 cm deep drawer): where to stand it (xy of its origin: just
    inside the drawer's front wall, at the end of the drawer's width nearer the robot)
    and the horizontal direction to tip it over in, along the width, so that it lies in
    the drawer. None for any other placement."""
    if relation != "in" or not scene.is_site(target):
        return None
    site = scene.le.object_sites_dict[target]
    if not site.joints:
        return None
    pos = scene.site_pos(target)
    half = np.abs(scene.site_mat(target) @ scene.site_size(target))
    box = scene.object_box(obj)
    rise = scene.object_pos(obj)[2] - box.lo[2]          # origin above the object's bottom
    if pos[2] - half[2] + rise < pos[2] + half[2] - 0.005:
        return None
    pull = _open_sign(scene.le.get_object(site.parent_name)) * scene.joint_axis_world(site.joints[0])
    pull = np.array([pull[0], pull[1]]) / max(np.linalg.norm(pull[:2]), 1e-9)
    side = np.array([-pull[1], pull[0]])
    def inset(axis):  # region half-width less the object's, less the margin
        return float(np.abs(axis) @ half[:2]) - float(np.abs(axis) @ box.half[:2]) - TIP_MARGIN

    along = float(pos[:2] @ pull) + inset(pull)
    reach = inset(side)
    ends = [float(pos[:2] @ side) + k * reach for k in (-1.0, 1.0)]
    base = scene.robot_base()[:2]
    k = int(np.argmin([np.linalg.norm(along * pull + e * side - base) for e in ends]))
    xy = along * pull + ends[k] * side
    u = side * (1.0 if k == 0 else -1.0)
    return xy, np.array([u[0], u[1], 0.0])


def _tip_over(scene: Scene, motion: Motion, obj: str, u: np.ndarray) -> None:
    """Push the top of a standing object along `u` with the closed hand so it falls
    over (it lands lying down in the drawer it was stood in)."""
    box = scene.object_box(obj)
    start = box.center - u * (float(np.abs(u) @ box.half) + 0.025)
    start[2] = box.hi[2] - 0.025
    motion.grip = CLOSE
    motion.transit(start + [0, 0, 0.05], tol=0.015, max_steps=40)
    motion.move_to(start, tol=0.01, max_steps=25, precise=True)
    motion.move_to(start + u * 0.10, tol=0.01, max_steps=30, precise=True)
    motion.move_to(motion.eef_pos() + [0, 0, 0.08], tol=0.02, max_steps=20)


def pick_place(scene: Scene, motion: Motion, obj: str, target: str, relation: str) -> None:
    p = grasp_params(obj)
    rng = motion.rng
    box = _grasp_securely(scene, motion, obj, p)
    # lift straight up to the carrying height first (never drag the object sideways
    # into a fixture), then measure how it hangs below the hand
    xy, support_z, drop = _place_target(scene, obj, target, relation)
    tip = _tip_plan(scene, obj, target, relation)  # stood up in a drawer, then tipped over
    below_est = motion.eef_pos()[2] - box.lo[2]
    carry_z = max(motion.eef_pos()[2] + 0.10, support_z + below_est + 0.07)
    here = motion.eef_pos()
    motion.move_to([here[0], here[1], carry_z], tol=0.02, max_steps=50)
    obj_box = scene.object_box(obj)
    if obj_box.lo[2] < box.lo[2] + 0.02:
        raise SkillFailed(f"{obj} slipped out of the grasp")
    turn = _turn_to_fit(scene, obj, target) if relation == "in" else 0.0
    if abs(turn) > 0.05:
        # a book held broadside to a narrow compartment: turn it to line up
        here = motion.eef_pos()
        motion.target_rot = yaw_rotation(turn) @ motion.target_rot
        motion.move_to(here, tol=0.01, max_steps=30)
        obj_box = scene.object_box(obj)
    # hand relative to the body origin, or, going into a fixture's compartment (a caddy
    # slot, a shelf), to the middle of the object's own box: a book's origin sits ~1 cm
    # off its middle, more than the slot leaves it on either side
    ref = scene.object_pos(obj)
    if _is_compartment(scene, target, relation):
        ref = ref + scene.object_rot(obj) @ scene.local_extents(obj)[1]
    hang = motion.eef_pos() - ref
    below = motion.eef_pos()[2] - obj_box.lo[2]            # hand above object bottom
    xy, support_z, drop = _place_target(scene, obj, target, relation)
    goal_xy = np.asarray(xy) + hang[:2]
    held = set(scene.subtree(scene.object_body(obj)))
    radius = float(np.max(obj_box.half[:2])) + 0.02
    obstacles = path_top(scene, scene.object_pos(obj)[:2], xy, radius, held)
    carry_z = max(carry_z, support_z + below + 0.05, obstacles + below + 0.03)
    here = motion.eef_pos()
    if carry_z > here[2] + 0.02:
        motion.move_to([here[0], here[1], carry_z], tol=0.02, max_steps=30)
    motion.move_to([goal_xy[0], goal_xy[1], carry_z], tol=0.02, max_steps=90)
    release_z = support_z + below + (0.03 if drop else p["place_clearance"])
    tol = 0.01
    if _is_compartment(scene, target, relation):
        # a compartment leaves the object ~1 cm a side: lower it in (a book dropped
        # from above the caddy's walls lands tilted across its slot) and let go within
        # a few millimetres of the middle
        release_z = _compartment_release(scene, motion, obj, target, goal_xy, below)
        tol = COMPARTMENT_TOL
        # line up above it first: a book going down at a slant catches on a wall
        motion.move_to([goal_xy[0], goal_xy[1], carry_z], tol=tol, max_steps=30, precise=True)
    motion.move_to([goal_xy[0], goal_xy[1], release_z], tol=tol, max_steps=40, precise=True)
    motion.open_gripper(int(rng.integers(5, 8)))
    motion.move_to(motion.eef_pos() + [0, 0, 0.08], tol=0.02, max_steps=25)
    if tip is not None:
        _tip_over(scene, motion, obj, tip[1])


def _is_compartment(scene: Scene, target: str, relation: str) -> bool:
    """Whether `target` is a fixed region of a fixture to put something in (no drawer,
    no container object): the object has to fit between the fixture's walls."""
    if relation != "in" or not scene.is_site(target):
        return False
    site = scene.le.object_sites_dict[target]
    return not site.joints and site.parent_name not in scene.le.objects_dict


COMPARTMENT_TOL = 0.004  # how close to its release point a compartment's object is let go
WALL_SEARCH = 0.03  # how far outside a compartment's region its walls are looked for
WALL_THICK = 0.03   # a compartment wall is at most this thick


def _compartment_release(scene: Scene, motion: Motion, obj: str, target: str, hand_xy,
                         below: float) -> float:
    """Hand height at which to let go of `obj` in a compartment: its bottom 1 cm above
    the region's floor, unless the fingertips (beside the object, along the closing
    axis) would then meet the compartment's walls; then 1 cm above those."""
    site = scene.le.object_sites_dict[target]
    pos = scene.site_pos(target)
    floor = pos[2] - np.abs(scene.site_mat(target) @ scene.site_size(target))[2]
    axis = motion.closing_axis()
    across = np.array([-axis[1], axis[0], 0.0])
    ext, _ = scene.local_extents(obj)
    span = float(np.abs(scene.object_rot(obj).T @ axis) @ ext) + FINGER_ROOM
    pts = [np.asarray(hand_xy[:2]) + t * axis[:2] + d * across[:2]
           for t in np.linspace(-span, span, 9) for d in (-0.012, 0.0, 0.012)]
    walls = floor
    for g in scene.collision_geoms(scene.subtree(scene.object_body(site.parent_name))):
        b = scene.geom_box([g])
        if b.hi[2] <= walls:
            continue
        if any(np.all(q >= b.lo[:2] - 0.005) and np.all(q <= b.hi[:2] + 0.005) for q in pts):
            walls = b.hi[2]
    return max(floor + 0.01 + below, walls + 0.01)


def _between_walls(scene: Scene, target: str) -> np.ndarray:
    """The xy midway between the walls that bound a fixture's compartment region.

    A region's box need not be centred in its compartment (the caddy's front slot
    region sits 3-4 mm off the middle of its walls, which leave a book ~1 cm a side).
    Per horizontal axis: the nearest wall of the fixture on either side of the region's
    centre, among its collision geoms that are thin along that axis, overlap the region
    across it by 2 cm or more and stand above the region's floor; the region's own edge
    where there is none."""
    site = scene.le.object_sites_dict[target]
    pos = scene.site_pos(target)
    half = np.abs(scene.site_mat(target) @ scene.site_size(target))
    lo_r, hi_r = pos - half, pos + half
    fixture = scene.subtree(scene.object_body(site.parent_name))
    boxes = [scene.geom_box([g]) for g in scene.collision_geoms(fixture)]
    out = pos[:2].copy()
    for a in (0, 1):
        o = 1 - a
        low, high = lo_r[a] - WALL_SEARCH, hi_r[a] + WALL_SEARCH
        found_low = found_high = False
        for b in boxes:
            if b.hi[2] < lo_r[2] + 0.01 or b.hi[a] - b.lo[a] > WALL_THICK:
                continue  # a floor, or not a wall across this axis
            if min(b.hi[o], hi_r[o]) - max(b.lo[o], lo_r[o]) < 0.02:
                continue  # beside the region, not across it
            if b.center[a] < pos[a] and b.hi[a] > low:
                low, found_low = b.hi[a], True
            elif b.center[a] >= pos[a] and b.lo[a] < high:
                high, found_high = b.lo[a], True
        low = low if found_low else lo_r[a]
        high = high if found_high else hi_r[a]
        out[a] = (low + high) / 2
    return out


def _turn_to_fit(scene: Scene, obj: str, target: str) -> float:
    """The yaw turn (radians, 0 for none) that lines the held object's long horizontal
    side up with the long side of the container region it goes into, when it does not
    fit that region as it is turned now but does fit lined up (a book carried broadside
    to a narrow caddy compartment)."""
    if not scene.is_site(target):
        return 0.0
    region = np.abs(scene.site_mat(target) @ scene.site_size(target))[:2]
    if np.all(scene.object_box(obj).half[:2] <= region + 0.005):
        return 0.0
    rot = scene.object_rot(obj)
    ext, _ = scene.local_extents(obj)
    horiz = sorted((i for i in range(3) if abs(rot[2, i]) < 0.7), key=lambda i: -ext[i])
    if len(horiz) < 2:
        return 0.0
    long_i, short_i = horiz[0], horiz[1]
    if ext[long_i] > max(region) + 0.005 or ext[short_i] > min(region) + 0.005:
        return 0.0  # does not fit either way
    obj_yaw = np.arctan2(rot[1, long_i], rot[0, long_i])
    region_yaw = 0.0 if region[0] >= region[1] else np.pi / 2
    return float((region_yaw - obj_yaw + np.pi / 2) % np.pi - np.pi / 2)


GRASP_TRIES = 3


def _grasp_securely(scene: Scene, motion: Motion, obj: str, p: dict):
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
        point, axis, box, key = _grasp_pose(scene, motion, obj, p, failed)
        motion.set_yaw_for_axis(axis)
        above = point + np.array([0, 0, rng.uniform(0.08, 0.12)])
        motion.grip = OPEN
        motion.transit(above, tol=0.015, max_steps=70)
        # re-aim from above: the object may have moved (settling, nudged by the approach)
        point, axis, box, key = _grasp_pose(scene, motion, obj, p, failed)
        motion.set_yaw_for_axis(axis)
        motion.move_to(point + [0, 0, 0.02], tol=0.01, max_steps=30, precise=True)
        motion.move_to(point, tol=0.008, max_steps=25, precise=True)
        if motion.eef_pos()[2] > point[2] + 0.015 and scene.robot_blocked_by(obj):
            last = f"the hand could not get down to {obj}"
            blocker = None if nudged else _blocking_drawer(scene, obj)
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


def push(scene: Scene, motion: Motion, obj: str, target: str) -> None:
    """Slide `obj` across the table until its body is over `target`'s xy.

    The closed hand goes down just behind the object (opposite the goal), with the hand
    turned whichever way leaves it most room, and sweeps along the line to the goal.
    """
    p = grasp_params(obj)
    xy, _, _ = _place_target(scene, obj, target, "on")
    clear = Clearance(scene, set(scene.subtree(scene.object_body(obj))))
    for _ in range(3):
        box = scene.object_box(obj)
        pos = scene.object_pos(obj)
        d = np.asarray(xy) - pos[:2]
        dist = float(np.linalg.norm(d))
        if dist < 0.01:
            return
        u = np.array([d[0], d[1], 0.0]) / dist
        radius = float(np.mean(box.half[:2]))
        start = pos - u * (radius + 0.03)
        start[2] = box.lo[2] + p.get("push_height", 0.012)
        options = [u, np.array([-u[1], u[0], 0.0])]
        axis = max(options, key=lambda a: clear.score(start, a, opening=0.012))
        if clear.collisions(start, axis, opening=0.012) > 0:
            raise SkillFailed(f"no room to push {obj}: the hand is blocked behind it")
        motion.grip = CLOSE
        motion.set_yaw_for_axis(axis)
        motion.transit(start + [0, 0, box.hi[2] - box.lo[2] + 0.06], tol=0.015, max_steps=70)
        motion.move_to(start, tol=0.01, max_steps=30, precise=True)
        if motion.eef_pos()[2] > start[2] + 0.02:
            raise SkillFailed(f"no room to push {obj}: the hand is blocked behind it")
        end = start + u * dist
        motion.move_to(end, tol=0.008, max_steps=60, precise=True)
        motion.move_to(motion.eef_pos() - u * 0.02 + [0, 0, 0.06], tol=0.02, max_steps=20)


def drag(scene: Scene, motion: Motion, obj: str, target: str) -> None:
    """Pinch the object's rim and slide it over the table to `target` (no lift)."""
    p = grasp_params(obj)
    point, axis, box, _ = _grasp_pose(scene, motion, obj, p)
    motion.set_yaw_for_axis(axis)
    motion.grip = OPEN
    motion.transit(point + [0, 0, 0.08], tol=0.015, max_steps=70)
    motion.move_to(point, tol=0.008, max_steps=30, precise=True)
    motion.close_gripper(int(motion.rng.integers(8, 11)))
    if motion.finger_gap() < 0.002:
        raise SkillFailed(f"pinch of {obj} closed on nothing")
    xy, _, _ = _place_target(scene, obj, target, "on")
    for _ in range(2):
        offset = motion.eef_pos()[:2] - scene.object_pos(obj)[:2]
        goal = np.array([*(np.asarray(xy) + offset), point[2] + 0.004])
        motion.move_to(goal, tol=0.008, max_steps=70, precise=True)
        if np.linalg.norm(scene.object_pos(obj)[:2] - xy) < 0.015:
            break
    motion.open_gripper(6)
    motion.move_to(motion.eef_pos() + [0, 0, 0.08], tol=0.02, max_steps=20)


# -- articulated fixtures --------------------------------------------------------------------
def _fixture_of(scene: Scene, region_or_fixture: str):
    sites = scene.le.object_sites_dict
    if region_or_fixture in sites:
        site = sites[region_or_fixture]
        return scene.le.get_object(site.parent_name), list(site.joints or [])
    obj = scene.le.get_object(region_or_fixture)
    return obj, list(obj.joints)


def _hinge_of(scene: Scene, fixture_name: str):
    """A revolute fixture's first joint, its opening sign, world axis and anchor."""
    fixture, joints = _fixture_of(scene, fixture_name)
    joint = joints[0]
    return joint, _open_sign(fixture), scene.joint_axis_world(joint), scene.joint_anchor(joint)


def _open_sign(fixture) -> float:
    art = fixture.object_properties["articulation"]
    opened = np.mean(art.get("default_open_ranges") or art.get("default_turnon_ranges"))
    closed = np.mean(art.get("default_close_ranges") or art.get("default_turnoff_ranges"))
    return 1.0 if opened > closed else -1.0


def _front_geom_point(scene: Scene, joint: str, direction: np.ndarray) -> np.ndarray:
    """Centre of the moving part's collision geom farthest along `direction` (the handle)."""
    geoms = scene.collision_geoms([scene.joint_body(joint)])
    centers = np.array([scene.d.geom_xpos[g] for g in geoms])
    return centers[int(np.argmax(centers @ direction))]


ROOM_MIN_TRAVEL = 0.07   # a drawer opened to make room sticks out at least this far
ROOM_OVERLAP = 0.0       # how far its front may reach over an object in front of it


def _room_travel(scene: Scene, joint: str, pull: np.ndarray) -> float:
    """How far to pull a drawer that is opened only to put something in: as far as it
    goes, unless its front would then overhang an object standing in front of it (the
    hand could no longer reach down to that object past the drawer)."""
    moving = set(scene.subtree(scene.joint_body(joint)))
    geoms = scene.collision_geoms(moving)
    front = max(float(scene.d.geom_xpos[g] @ pull) for g in geoms)
    box = scene.geom_box(geoms)
    side = np.array([-pull[1], pull[0], 0.0])
    lo_s, hi_s = sorted([float(box.lo @ side), float(box.hi @ side)])
    limit = np.inf
    for name in scene.le.objects_dict:
        ob = scene.object_box(name)
        if ob.hi[2] > box.lo[2]:
            continue  # level with or above the drawer: not underneath its sweep
        corners = np.array([[x, y, 0.0] for x in (ob.lo[0], ob.hi[0]) for y in (ob.lo[1], ob.hi[1])])
        along, across = corners @ pull, corners @ side
        if across.max() < lo_s or across.min() > hi_s or along.min() < front - 0.01:
            continue
        limit = min(limit, along.min() - front + ROOM_OVERLAP)
    return max(limit, ROOM_MIN_TRAVEL)


NUDGE = 0.05  # how far an open drawer that blocks a grasp is pushed back in


def _blocking_drawer(scene: Scene, obj: str):
    """The sliding drawer joint whose moving part the robot touches now, if that drawer
    is open far enough to be pushed back NUDGE and still leave room in it."""
    touching = set(scene.robot_blocked_by(obj))
    if not touching:
        return None
    for j in range(scene.m.njnt):
        if scene.m.jnt_type[j] != 2:
            continue
        name = scene.m.joint(j).name
        moving = {scene.m.body(b).name for b in scene.subtree(scene.joint_body(name))}
        if not touching & moving:
            continue
        fixture = _fixture_of_joint(scene, name)
        if fixture is None:
            return None
        lo, hi = scene.joint_range(name)
        closed = hi if _open_sign(fixture) < 0 else lo
        if abs(scene.joint_qpos(name) - closed) > ROOM_MIN_TRAVEL + NUDGE:
            return name, fixture
    return None


def _fixture_of_joint(scene: Scene, joint: str):
    for fixture in scene.le.fixtures_dict.values():
        if joint in list(getattr(fixture, "joints", []) or []):
            return fixture
    for site in scene.le.object_sites_dict.values():
        if site.joints and joint in site.joints:
            return scene.le.get_object(site.parent_name)
    return None


def nudge_drawer(scene: Scene, motion: Motion, joint: str, fixture, distance: float = NUDGE) -> None:
    """Push an open drawer `distance` back in (its front was in the hand's way)."""
    pull = _open_sign(fixture) * scene.joint_axis_world(joint)
    pull[2] = 0
    pull /= np.linalg.norm(pull)
    handle = _front_geom_point(scene, joint, pull)
    _push_drawer(scene, motion, handle, pull, distance)


def _push_drawer(scene: Scene, motion: Motion, handle: np.ndarray, pull: np.ndarray, travel: float) -> None:
    """Push the handle `travel` back with the closed hand level, pointing into the
    cabinet, so the forearm stays out in front instead of hitting the cabinet above low
    drawers."""
    motion.grip = CLOSE
    start = handle + pull * 0.07
    # unwind the wrist to the reset yaw on the way (a hand turned for a grasp first would
    # run joint 7 into its limit when it then turns to face the drawer)
    motion.target_rot = motion.down.copy()
    motion.transit(start + [0, 0, 0.05], tol=0.02, max_steps=70)
    # turn the wrist only once in front of the drawer, clear of nearby fixtures
    motion.target_rot = motion.facing_rotation(-pull)
    motion.move_to(start, tol=0.01, max_steps=30, precise=True)
    motion.move_to(handle - pull * (travel + 0.01), tol=0.008, max_steps=60, precise=True)
    motion.move_to(motion.eef_pos() + pull * 0.08, tol=0.02, max_steps=25)
    motion.target_rot = motion.down.copy()
    motion.move_to(motion.eef_pos() + [0, 0, 0.03], tol=0.02, max_steps=25)


def drawer(scene: Scene, motion: Motion, region: str, want_open: bool, room: bool = False) -> None:
    fixture, joints = _fixture_of(scene, region)
    joint = joints[0]
    sign = _open_sign(fixture)
    pull = sign * scene.joint_axis_world(joint)       # direction the drawer opens
    pull[2] = 0
    pull /= np.linalg.norm(pull)
    handle = _front_geom_point(scene, joint, pull)
    lo, hi = scene.joint_range(joint)
    if want_open:
        # Hand pitched level, pointing into the cabinet, fingers closing vertically
        # around the horizontal handle bar (the drawer above blocks a top-down grasp).
        target_q = lo + 0.01 if sign < 0 else hi - 0.01
        motion.target_rot = motion.facing_rotation(-pull)
        motion.grip = OPEN
        pre = handle + pull * 0.12
        motion.transit(pre + [0, 0, 0.03], tol=0.02, max_steps=70)
        motion.move_to(pre, tol=0.01, max_steps=30, precise=True)
        motion.move_to(handle + pull * 0.005, tol=0.006, max_steps=40, precise=True)
        motion.close_gripper(10)
        travel = abs(target_q - scene.joint_qpos(joint))
        if room:
            travel = min(travel, _room_travel(scene, joint, pull))
        motion.move_to(motion.eef_pos() + pull * (travel + 0.01), tol=0.008, max_steps=60, precise=True)
        motion.open_gripper(6)
        motion.move_to(motion.eef_pos() + pull * 0.06, tol=0.02, max_steps=25)
        motion.target_rot = motion.down.copy()
        motion.move_to(motion.eef_pos() + [0, 0, 0.08], tol=0.02, max_steps=25)
    else:
        travel = abs(scene.joint_qpos(joint) - (hi if sign < 0 else lo))
        _push_drawer(scene, motion, handle, pull, travel)


def hinge_door(scene: Scene, motion: Motion, fixture_name: str, want_open: bool) -> None:
    """Swing a hinged door (microwave): push it shut, or pull it open by its handle."""
    joint, sign, axis, anchor = _hinge_of(scene, fixture_name)
    door = scene.subtree(scene.joint_body(joint))
    goal = ["open" if want_open else "close", fixture_name]

    def free_edge():
        geoms = scene.collision_geoms(door)
        centers = np.array([scene.d.geom_xpos[g] for g in geoms])
        radial = centers - anchor
        radial -= np.outer(radial @ axis, axis)
        k = int(np.argmax(np.linalg.norm(radial, axis=1)))
        return centers[k], radial[k]

    if want_open:
        _pull_door_open(scene, motion, joint, sign, axis, anchor, free_edge, goal)
        return
    turn = -sign                                   # qpos must move toward "closed"
    motion.grip = CLOSE
    for k in range(50):
        if scene.holds(goal):
            break
        edge, r = free_edge()
        tangent = turn * np.cross(axis, r)
        tangent /= max(np.linalg.norm(tangent), 1e-9)
        contact = anchor + r * 0.8
        contact[2] = edge[2]
        if k == 0:
            motion.transit(contact - tangent * 0.06 + [0, 0, 0.08], tol=0.02, max_steps=70)
            motion.move_to(contact - tangent * 0.05, tol=0.012, max_steps=40, precise=True)
        motion.move_to(contact + tangent * 0.04, tol=0.01, max_steps=3, precise=True)
    motion.move_to(motion.eef_pos() - np.cross(axis, r) * turn * 0.3 + [0, 0, 0.05], tol=0.02, max_steps=15)


def _pull_door_open(scene, motion, joint, sign, axis, anchor, free_edge, goal) -> None:
    """Pinch the door's handle (its free edge) with the hand facing the door, then walk
    the hand round the hinge, turning the wrist with the door."""
    edge, r = free_edge()
    turn = sign
    tangent = turn * np.cross(axis, r)
    tangent /= max(np.linalg.norm(tangent), 1e-9)
    # the hand approaches along the pull direction (facing the door's outside face)
    motion.target_rot = motion.facing_rotation(-tangent)
    along = r / max(np.linalg.norm(r), 1e-9)
    # close across the handle: horizontal and parallel to the door face
    motion.target_rot = _rotate_closing_axis_horizontal(motion, -tangent, along)
    motion.grip = OPEN
    motion.transit(edge + tangent * 0.12 + [0, 0, 0.02], tol=0.02, max_steps=80)
    motion.move_to(edge + tangent * 0.10, tol=0.012, max_steps=30, precise=True)
    motion.move_to(edge, tol=0.008, max_steps=40, precise=True)
    motion.close_gripper(10)
    grasp = motion.eef_pos() - anchor
    rot0 = motion.target_rot.copy()
    q0 = scene.joint_qpos(joint)
    for _ in range(40):
        if scene.holds(goal):
            break
        angle = (scene.joint_qpos(joint) - q0) + 0.15 * turn
        spin = _axis_rotation(axis, angle)
        motion.target_rot = spin @ rot0
        motion.move_to(anchor + spin @ grasp, tol=0.01, max_steps=3, precise=True)
    motion.open_gripper(6)
    here = motion.eef_pos()
    motion.move_to(here + (here - anchor) * 0.3 + [0, 0, 0.04], tol=0.02, max_steps=20)
    motion.target_rot = motion.down.copy()


def _axis_rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    from robosuite.utils.transform_utils import quat2mat, axisangle2quat

    return quat2mat(axisangle2quat(np.asarray(axis) * angle))


def _rotate_closing_axis_horizontal(motion: Motion, approach: np.ndarray, close_dir: np.ndarray) -> np.ndarray:
    """Hand pointing along `approach` with its fingers closing along `close_dir`."""
    z = np.asarray(approach, float) / np.linalg.norm(approach)
    x = np.asarray(close_dir, float) - (np.asarray(close_dir, float) @ z) * z
    x /= np.linalg.norm(x)
    local_close = motion.eef_rot().T @ motion._finger_axis_3d()
    lc = local_close / np.linalg.norm(local_close)
    frame_local = np.column_stack([lc, np.cross([0, 0, 1.0], lc), [0, 0, 1.0]])
    best = None
    for sx in (x, -x):
        frame_world = np.column_stack([sx, np.cross(z, sx), z])
        rot = frame_world @ frame_local.T
        turn = np.linalg.norm(rotation_error(rot, motion.eef_rot()))
        if best is None or turn < best[0]:
            best = (turn, rot)
    return best[1]


def knob(scene: Scene, motion: Motion, fixture_name: str, want_on: bool) -> None:
    """Pinch the stove knob over its axis and turn the wrist."""
    joint, sign, axis, anchor = _hinge_of(scene, fixture_name)
    box = scene.geom_box(scene.collision_geoms([scene.joint_body(joint)]))
    ext = box.half
    across = np.array([1.0, 0.0, 0.0]) if ext[0] < ext[1] else np.array([0.0, 1.0, 0.0])
    motion.set_yaw_for_axis(across)
    motion.grip = OPEN
    point = np.array([anchor[0], anchor[1], box.hi[2] - 0.012])
    motion.transit(point + [0, 0, 0.08], tol=0.015, max_steps=70)
    motion.move_to(point, tol=0.006, max_steps=30, precise=True)
    motion.close_gripper(10)
    direction = (sign if want_on else -sign) * np.sign(axis[2] or 1.0)
    goal = ["turnon" if want_on else "turnoff", fixture_name]
    for _ in range(40):
        if scene.holds(goal):
            break
        motion.target_rot = yaw_rotation(0.12 * direction) @ motion.eef_rot()
        motion.hold(1)
    motion.open_gripper(6)
    motion.move_to(motion.eef_pos() + [0, 0, 0.07], tol=0.02, max_steps=20)
