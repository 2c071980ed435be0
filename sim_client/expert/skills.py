"""Skills of the scripted expert, one per BDDL goal predicate family.

pick_place: `on` / `in` / stacking (lift the object, carry, set it down or drop it in)
push:       `on` for objects marked `push` in grasp_params.json (e.g. a plate)
drag:       the fallback when a push has no room (pinch the object's edge and slide it)
Fixtures (drawers, doors, knobs) are in sim_client/expert/fixtures.py, grasps in
sim_client/expert/grasp.py. Each skill reads privileged state through Scene and acts
through Motion.
"""

from __future__ import annotations

import numpy as np

from sim_client.expert.geometry import Clearance, Scene, path_top
from sim_client.expert.motion import CLOSE, OPEN, Motion, yaw_rotation
from sim_client.expert.fixtures import open_sign
from sim_client.expert.grasp import SkillFailed, grasp_params, grasp_pose, grasp_securely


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
            pull = open_sign(fixture) * scene.joint_axis_world(joints[0])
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
    pull = open_sign(scene.le.get_object(site.parent_name)) * scene.joint_axis_world(site.joints[0])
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
    box = grasp_securely(scene, motion, obj, p)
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
    point, axis, box, _ = grasp_pose(scene, motion, obj, p)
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


