"""Articulated fixtures for the scripted expert, from BDDL `open` / `close` / `turnon` / `turnoff`.

drawer:     `open` / `close` of a sliding drawer region (pull its handle / push its front)
hinge_door: `close` (and `open`) of a microwave door (push the door round its hinge)
knob:       `turnon` / `turnoff` of a stove (pinch the knob and turn the wrist)
"""

from __future__ import annotations

import numpy as np

from sim_client.expert.geometry import Scene
from sim_client.expert.motion import CLOSE, OPEN, Motion, rotation_error, yaw_rotation


def fixture_of(scene: Scene, region_or_fixture: str):
    sites = scene.le.object_sites_dict
    if region_or_fixture in sites:
        site = sites[region_or_fixture]
        return scene.le.get_object(site.parent_name), list(site.joints or [])
    obj = scene.le.get_object(region_or_fixture)
    return obj, list(obj.joints)


def _hinge_of(scene: Scene, fixture_name: str):
    """A revolute fixture's first joint, its opening sign, world axis and anchor."""
    fixture, joints = fixture_of(scene, fixture_name)
    joint = joints[0]
    return joint, open_sign(fixture), scene.joint_axis_world(joint), scene.joint_anchor(joint)


def open_sign(fixture) -> float:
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


def blocking_drawer(scene: Scene, obj: str):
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
        closed = hi if open_sign(fixture) < 0 else lo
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
    pull = open_sign(fixture) * scene.joint_axis_world(joint)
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
    fixture, joints = fixture_of(scene, region)
    joint = joints[0]
    sign = open_sign(fixture)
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
