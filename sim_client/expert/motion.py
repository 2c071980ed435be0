"""Low-level motion for the scripted expert: smooth OSC_POSE delta actions with a little noise.

The arm is driven toward Cartesian waypoints with a saturated proportional law whose
output is low-pass filtered (a demonstrator does not jerk), plus an Ornstein-Uhlenbeck
wobble that fades as the hand nears its waypoint, so demonstrations differ but precise
phases (grasp, place) stay precise. Every executed step is recorded for the episode.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sim_client.env import TaskEnv

ROT_SCALE = 0.5    # radians per unit action
OPEN, CLOSE = -1.0, 1.0
STALL_STEPS, STALL_DIST = 8, 0.003  # move_to gives up when the hand moved < 3 mm in 8 steps
TURN_FIRST_RAD, TURN_FIRST_STEPS = 0.4, 20  # transit turns the wrist in place down to this


class EpisodeOver(Exception):
    """Raised inside a skill when the step budget is spent or the goal already holds."""


@dataclass
class MotionStyle:
    """Per-episode demonstrator style, drawn from the expert's seeded RNG."""

    gain: float = 10.0          # action per metre of error
    vmax: float = 0.9           # max translation action (fraction of 5 cm/step)
    smooth: float = 0.35        # low-pass weight on the previous action (0 = none)
    noise: float = 0.12         # OU noise amplitude (action units) far from a waypoint
    noise_theta: float = 0.25   # OU mean reversion per step

    @classmethod
    def sample(cls, rng: np.random.Generator) -> "MotionStyle":
        return cls(
            gain=float(rng.uniform(12.0, 16.0)),
            vmax=float(rng.uniform(0.85, 1.0)),
            smooth=float(rng.uniform(0.2, 0.45)),
            noise=float(rng.uniform(0.06, 0.16)),
        )


@dataclass
class Recorder:
    actions: list = field(default_factory=list)
    sim_states: list = field(default_factory=list)
    joint_states: list = field(default_factory=list)
    gripper_states: list = field(default_factory=list)
    ee_states: list = field(default_factory=list)
    rewards: list = field(default_factory=list)


def yaw_rotation(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_error(target: np.ndarray, current: np.ndarray) -> np.ndarray:
    """Axis-angle vector (world frame) rotating `current` onto `target`."""
    from robosuite.utils.transform_utils import mat2quat, quat2axisangle

    return quat2axisangle(mat2quat(target @ current.T))


class Motion:
    """Drives the arm of one TaskEnv episode and records what it did."""

    def __init__(self, env: TaskEnv, rng: np.random.Generator, max_steps: int):
        self.env = env
        self.rng = rng
        self.max_steps = max_steps
        self.style = MotionStyle.sample(rng)
        self.rec = Recorder()
        self.success = False
        self.failed_grasps: dict[str, set] = {}  # object -> keys of grasps that failed
        self.grip = OPEN
        self._prev = np.zeros(6)
        self._ou = np.zeros(3)
        robot = env.libero_env.robots[0]
        self._eef_site = robot.eef_site_id
        self.down = self.eef_rot().copy()  # pointing down at the reset yaw
        self.target_rot = self.down.copy()

    # -- state ----------------------------------------------------------------------------
    def eef_pos(self) -> np.ndarray:
        return np.array(self.env.sim.data.site_xpos[self._eef_site])

    def eef_rot(self) -> np.ndarray:
        return np.array(self.env.sim.data.site_xmat[self._eef_site]).reshape(3, 3)

    def closing_axis(self) -> np.ndarray:
        """World direction the fingers close along (unit, horizontal)."""
        sim = self.env.sim
        left = sim.data.body_xpos[sim.model.body_name2id("gripper0_leftfinger")]
        right = sim.data.body_xpos[sim.model.body_name2id("gripper0_rightfinger")]
        v = np.array(left - right)
        v[2] = 0.0
        return v / max(np.linalg.norm(v), 1e-9)

    def finger_gap(self) -> float:
        g = self.env.low_dim()["gripper_states"]
        return float(g[0] - g[1])

    def set_yaw_for_axis(self, axis_xy: np.ndarray) -> None:
        """Choose the hand yaw whose closing axis is along `axis_xy` (smallest turn)."""
        base = self._closing_axis_at(self.down)
        a = np.arctan2(axis_xy[1], axis_xy[0]) - np.arctan2(base[1], base[0])
        a = (a + np.pi / 2) % np.pi - np.pi / 2  # closing axis is sign-free
        if a < -1.1:
            a += np.pi  # turning the hand the other way keeps joint 7 off its upper limit
        self.target_rot = yaw_rotation(a) @ self.down

    def facing_rotation(self, approach: np.ndarray) -> np.ndarray:
        """Hand orientation pointing along `approach`, fingers closing in the vertical
        plane that contains it (vertically for a horizontal approach)."""
        local_close = self.eef_rot().T @ self._finger_axis_3d()
        # hand frame: column 2 is the approach axis; the closing axis is fixed in the hand
        z = np.asarray(approach, float) / np.linalg.norm(approach)
        best = None
        for up in (np.array([0, 0, 1.0]), np.array([0, 0, -1.0])):
            x_close = up - (up @ z) * z
            x_close /= np.linalg.norm(x_close)
            # build a frame whose closing axis (in hand coords local_close) maps to `up`
            # and whose approach axis (hand z) maps to z
            y = np.cross(z, x_close)
            frame_world = np.column_stack([x_close, y, z])
            lc = local_close / np.linalg.norm(local_close)
            frame_local = np.column_stack([lc, np.cross([0, 0, 1.0], lc), [0, 0, 1.0]])
            rot = frame_world @ frame_local.T
            turn = np.linalg.norm(rotation_error(rot, self.eef_rot()))
            if best is None or turn < best[0]:
                best = (turn, rot)
        return best[1]

    def _finger_axis_3d(self) -> np.ndarray:
        sim = self.env.sim
        left = sim.data.body_xpos[sim.model.body_name2id("gripper0_leftfinger")]
        right = sim.data.body_xpos[sim.model.body_name2id("gripper0_rightfinger")]
        v = np.array(left - right)
        return v / max(np.linalg.norm(v), 1e-9)

    def _closing_axis_at(self, rot: np.ndarray) -> np.ndarray:
        # The closing axis is fixed in the hand frame; express it via the current hand pose.
        local = self.eef_rot().T @ self.closing_axis()
        v = rot @ local
        v[2] = 0.0
        return v / max(np.linalg.norm(v), 1e-9)

    # -- stepping ---------------------------------------------------------------------------
    def step(self, action: np.ndarray) -> None:
        if len(self.rec.actions) >= self.max_steps:
            raise EpisodeOver("step budget spent")
        env = self.env
        ld = env.low_dim()
        self.rec.sim_states.append(env.get_sim_state())
        self.rec.joint_states.append(ld["joint_states"])
        self.rec.gripper_states.append(ld["gripper_states"])
        self.rec.ee_states.append(ld["ee_states"])
        # Execute exactly what is recorded (float32), so replaying the stored actions
        # reproduces the episode bit for bit.
        a32 = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0).astype(np.float32)
        self.rec.actions.append(a32)
        _, success = env.step(a32.astype(np.float64))
        self.rec.rewards.append(1.0 if success else 0.0)
        if success:
            self.success = True
            raise EpisodeOver("goal reached")

    def _arm_action(self, target: np.ndarray, precise: bool) -> np.ndarray:
        st = self.style
        err = target - self.eef_pos()
        dist = float(np.linalg.norm(err))
        v = st.gain * err
        n = np.linalg.norm(v)
        if n > st.vmax:
            v *= st.vmax / n
        elif 1e-6 < n < 0.15 and dist > 0.004:
            v *= 0.15 / n  # the OSC lags small commands; keep closing the last centimetre
        # OU wobble, fading within ~8 cm of the waypoint and off in precise phases.
        self._ou += -st.noise_theta * self._ou + st.noise * self.rng.normal(size=3)
        fade = 0.0 if precise else min(1.0, dist / 0.08)
        v = v + fade * self._ou * 0.5
        rot = rotation_error(self.target_rot, self.eef_rot()) / ROT_SCALE * 2.0
        rot = np.clip(rot, -0.7, 0.7)
        cmd = np.concatenate([v, rot])
        k = 0.0 if precise else st.smooth
        cmd = k * self._prev + (1 - k) * cmd
        self._prev = cmd
        return cmd

    def move_to(self, target, tol: float = 0.01, max_steps: int = 80, precise: bool = False):
        """Move the hand to `target` (world xyz) keeping the gripper command."""
        target = np.asarray(target, dtype=np.float64)
        trail = []
        for _ in range(max_steps):
            here = self.eef_pos()
            near = np.linalg.norm(target - here) < tol
            if near and self._rot_ok():
                return True
            # stalled: pressed against something (or at the edge of the workspace) for
            # STALL_STEPS steps short of the target; waiting longer only spends the
            # episode's step budget (turning the wrist in place is not a stall)
            trail.append(here)
            if (not near and len(trail) > STALL_STEPS
                    and np.linalg.norm(here - trail[-1 - STALL_STEPS]) < STALL_DIST):
                return False
            self.step(np.concatenate([self._arm_action(target, precise), [self.grip]]))
        return False

    def transit(self, target, tol: float = 0.015, max_steps: int = 90, clearance: float = 0.0) -> bool:
        """Go to `target` through free space: up first, across, then down onto it.

        The hand never descends while moving sideways, so it does not sweep through a
        drawer it just opened or an object next to the goal.
        """
        target = np.asarray(target, dtype=np.float64)
        here = self.eef_pos()
        if np.linalg.norm(target[:2] - here[:2]) > 0.05:
            hz = max(here[2], target[2]) + clearance
            if hz - here[2] > 0.02:
                self.move_to([here[0], here[1], hz], tol=0.02, max_steps=30)
            self.move_to([target[0], target[1], hz], tol=0.02, max_steps=max_steps)
        else:
            # already above it: turn the wrist (most of the way) before going down;
            # turning on the way down, the open fingers can catch on something beside
            # the goal (the front of an open drawer) and then cannot turn
            for _ in range(TURN_FIRST_STEPS):
                if np.linalg.norm(rotation_error(self.target_rot, self.eef_rot())) < TURN_FIRST_RAD:
                    break
                self.step(np.concatenate([self._arm_action(here, precise=False), [self.grip]]))
        return self.move_to(target, tol=tol, max_steps=max_steps)

    def _rot_ok(self) -> bool:
        return np.linalg.norm(rotation_error(self.target_rot, self.eef_rot())) < 0.12

    def wait_until_still(self, max_steps: int = 20, speed: float = 0.02) -> None:
        """Pause (gripper unchanged) until free objects stop moving, e.g. after a reset."""
        qvel = self.env.sim.data.qvel
        free = self._free_dofs()
        for _ in range(max_steps):
            if len(free) == 0 or np.max(np.abs(qvel[free])) < speed:
                return
            self.hold(1)

    def _free_dofs(self) -> np.ndarray:
        m = self.env.sim.model._model
        dofs = [m.jnt_dofadr[j] + k for j in range(m.njnt) if m.jnt_type[j] == 0 for k in range(3)]
        return np.asarray(dofs, dtype=int)

    def hold(self, steps: int, grip: float | None = None) -> None:
        """Stay put for `steps` steps while commanding the gripper."""
        if grip is not None:
            self.grip = grip
        target = self.eef_pos()
        for _ in range(steps):
            self.step(np.concatenate([self._arm_action(target, precise=True), [self.grip]]))

    def close_gripper(self, steps: int = 10) -> None:
        self.hold(steps, CLOSE)

    def grip_firmly(self, min_steps: int = 8, max_steps: int = 24, extra: int = 3) -> None:
        """Close the gripper until the fingers stop moving (they have met the object and
        the grip force has built up), then a few steps more. A fixed short close can
        still be mid-travel when the lift starts, and a thin wall then slips out."""
        self.hold(min_steps, CLOSE)
        prev = self.finger_gap()
        for _ in range(max_steps - min_steps):
            self.hold(1, CLOSE)
            gap = self.finger_gap()
            if abs(prev - gap) < 0.0005:
                break
            prev = gap
        self.hold(extra, CLOSE)

    def open_gripper(self, steps: int = 8) -> None:
        self.hold(steps, OPEN)
