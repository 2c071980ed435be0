"""TaskEnv: the one LIBERO environment wrapper used by everything that runs the simulation.

Demo generation, the trainer's evaluation and `tail-sim` all build their envs here, so
every part sees the same observation layout:

  images  uint8 (2, H, W, 3): (agentview, eye_in_hand), right side up (robosuite renders in
          the OpenGL convention, bottom row first; we flip rows once, here)
  state   float32 (9,): joint positions (7) + gripper finger positions (2)

Reset practice: `reset(i)` resets the MuJoCo data (which also clears the solver's warm
start, so a reset is deterministic), loads fixed init state `i`, then takes
SETTLE_STEPS zero-motion steps with the gripper open, as LIBERO's own evaluation does
(5 zero-action steps after `set_init_state`) so objects settle before anyone acts. The
settle steps are part of the reset: they are not returned as episode steps, and a replay
of recorded actions from `reset(i)` sees exactly the state the recorder saw.

Fixture layout: LIBERO also re-draws fixture positions (not part of the MuJoCo state) at
every reset; `reset(i)` seeds that draw with `i`, so reset(i) is identical in every
process (see reset_to_state).

Init-state split: TRAIN_INIT (the first 40 of a task's 50 fixed states) for
demonstrations, EVAL_INIT (the last 10) held out for evaluation only. For evaluations of
any size, `reset_sampled(seed)` draws a fresh object layout from the benchmark's own
placement samplers (the BDDL regions LIBERO drew its 50 fixed states from), seeded from
PLACEMENT_SEED_BASE + seed: a stream no reset of a fixed state draws from, and never one
of the fixed states a demonstration started from.
"""

from __future__ import annotations

import contextlib
import io
from dataclasses import dataclass, field

import numpy as np

from sim_client.suites import TaskSpec

TRAIN_INIT = range(0, 40)
EVAL_INIT = range(40, 50)
SETTLE_STEPS = 5
LAYOUT_SEED_BASE = 7919  # fixture-layout seed = base + init index (see reset_to_state)
PLACEMENT_SEED_BASE = 1_000_003  # sampled placements: numpy seed = base + placement seed
CAMERA_NAMES = ("agentview", "robot0_eye_in_hand")
SETTLE_ACTION = np.array([0, 0, 0, 0, 0, 0, -1], dtype=np.float64)
MAX_LAYOUT_DRAWS = 20  # wide placements: draws per seed until no object was thrown from its region


class EnvError(ValueError):
    """Bad use of TaskEnv (message is one line, meant for the user)."""


@dataclass
class Observation:
    images: np.ndarray | None  # uint8 (2, H, W, 3), or None for a camera-less env
    state: np.ndarray          # float32 (9,)
    raw: dict = field(repr=False, default_factory=dict)  # robosuite's observation dict


class TaskEnv:
    """A LIBERO task env with or without cameras (camera-less runs ~20x faster)."""

    def __init__(
        self,
        task: TaskSpec,
        cameras: bool = True,
        camera_size: int = 128,
        fast_render: bool = False,
    ):
        if camera_size < 8:
            raise EnvError(f"camera_size must be >= 8, got {camera_size}")
        self.task = task
        self.cameras = cameras
        self.camera_size = camera_size
        self.fast_render = fast_render and cameras
        self._init_states = task.init_states()
        self._env = self._make_libero_env(with_renderer=cameras and not self.fast_render)
        self._renderer = None
        if self.fast_render:
            self._renderer = self._attach_fast_renderer()
        self.steps = 0
        self.layout_draws = 0  # draws the last wide reset_sampled needed (sim_client.placements.displaced)

    # -- construction -------------------------------------------------------------------
    def _make_libero_env(self, with_renderer: bool):
        from libero.libero.envs import OffScreenRenderEnv  # noqa: F401 (registers tasks)
        from libero.libero.envs.env_wrapper import ControlEnv

        # Camera images come from render_views() (one render path for reset, step and
        # replay), so robosuite's own camera observables stay off.
        with contextlib.redirect_stdout(io.StringIO()):
            return ControlEnv(
                bddl_file_name=self.task.bddl_file,
                use_camera_obs=False,
                has_renderer=False,
                has_offscreen_renderer=with_renderer,
                camera_heights=self.camera_size,
                camera_widths=self.camera_size,
                ignore_done=True,     # episode limits are the caller's business
                horizon=100_000,
                hard_reset=False,     # keep one MjSim: resets cost ms, not a model rebuild
            )

    def _attach_fast_renderer(self):
        try:
            from sim_client.render.fast_render import FastRenderer
        except ImportError:
            raise EnvError("fast_render requested but sim_client.render.fast_render is not available") from None
        # The robosuite env, not its MjSim: a hard reset swaps the MjSim, the env stays.
        return FastRenderer(self.libero_env, camera_names=CAMERA_NAMES, size=self.camera_size)

    # -- privileged access (expert, renderers) ---------------------------------------------
    @property
    def libero_env(self):
        """The underlying LIBERO/robosuite task environment (privileged state)."""
        return self._env.env

    @property
    def sim(self):
        return self._env.env.sim

    @property
    def n_init_states(self) -> int:
        return len(self._init_states)

    # -- episode API ------------------------------------------------------------------------
    def reset(self, init_index: int) -> Observation:
        if not 0 <= init_index < len(self._init_states):
            raise EnvError(
                f"init_index must be in 0-{len(self._init_states) - 1}, got {init_index}"
            )
        return self.reset_to_state(self._init_states[init_index], layout_seed=init_index)

    def reset_sampled(self, seed: int, scale: float = 1.0) -> Observation:
        """A fresh object layout from the task's placement samplers (seeded), then settle.

        scale > 1: every movable object's region widened about its centre by that factor
        (sim_client.placements.widen; the sampler's own collision checks still apply)."""
        from sim_client.placements import displaced, scale_problem, widen

        if seed < 0:
            raise EnvError(f"placement seed must be >= 0, got {seed}")
        if problem := scale_problem(scale):
            raise EnvError(problem)
        # The sampler's collision check takes every object as a 2.5 cm disc; the benchmark's
        # regions lie far enough apart for that not to matter, widened ones do not (a bowl drawn
        # against the ramekin was thrown 13 cm when the contacts resolved). So a wide layout whose
        # objects did not stay where they were drawn is drawn again, from the next stream of
        # the same seed: still a pure function of (seed, scale).
        for draw in range(MAX_LAYOUT_DRAWS if scale > 1.0 else 1):
            saved = np.random.get_state()
            try:
                np.random.seed((PLACEMENT_SEED_BASE + int(seed)) % 2**32 if draw == 0
                               else [(PLACEMENT_SEED_BASE + int(seed)) % 2**32, draw])
                with contextlib.redirect_stdout(io.StringIO()), widen(self.libero_env, scale) as regions:
                    raw = self._env.reset()
            finally:
                np.random.set_state(saved)
            for robot in self.libero_env.robots:
                robot.gripper.current_action = np.zeros_like(robot.gripper.current_action)
            for _ in range(SETTLE_STEPS):
                raw, _, _, _ = self._env.step(SETTLE_ACTION)
            self.layout_draws = draw + 1
            if not displaced(self.libero_env, regions):
                break
        else:
            raise EnvError(f"placement seed {seed} x{scale:g}: no layout in {MAX_LAYOUT_DRAWS} draws kept "
                           f"its objects where they were drawn")
        self.steps = 0
        return self._observation(raw)

    def reset_start(self, start) -> Observation:
        """Reset to a `sim_client.placements.Start`: a fixed init state or a sampled layout."""
        if start.placement_seed is None:
            return self.reset(start.init_index)
        return self.reset_sampled(start.placement_seed, start.placement_scale)

    def reset_to_state(self, flat_state: np.ndarray, layout_seed: int = 0) -> Observation:
        """Reset to any flattened MuJoCo state (e.g. a randomised extra start), then settle.

        LIBERO re-samples fixture placements (cabinet, stove, ... body positions in the
        model, which are not part of the flattened state) from numpy's global RNG on every
        reset. We seed that draw with `layout_seed` (the init index for `reset(i)`) and put
        the caller's global RNG state back, so a reset is a pure function of its arguments
        and replays reproduce their episodes in any process.
        """
        saved = np.random.get_state()
        try:
            np.random.seed(LAYOUT_SEED_BASE + int(layout_seed))
            with contextlib.redirect_stdout(io.StringIO()):
                self._env.reset()
        finally:
            np.random.set_state(saved)
        # robosuite keeps the Panda gripper's rate-limited command across soft resets; a
        # fresh model starts it at zero, so do the same or replays would diverge.
        for robot in self.libero_env.robots:
            robot.gripper.current_action = np.zeros_like(robot.gripper.current_action)
        self._env.set_init_state(np.asarray(flat_state, dtype=np.float64))
        for _ in range(SETTLE_STEPS):
            raw, _, _, _ = self._env.step(SETTLE_ACTION)
        self.steps = 0
        return self._observation(raw)

    def step(self, action) -> tuple[Observation, bool]:
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (7,):
            raise EnvError(f"action must have 7 values, got {a.shape[0]}")
        if not np.all(np.isfinite(a)):
            raise EnvError("action contains NaN or inf")
        raw, _, done, _ = self._env.step(np.clip(a, -1.0, 1.0))
        self.steps += 1
        return self._observation(raw), bool(done)

    def check_success(self) -> bool:
        """Whether the task's BDDL goal holds in the current state."""
        return bool(self.libero_env._check_success())

    # -- states and rendering -----------------------------------------------------------------
    def get_sim_state(self) -> np.ndarray:
        return np.asarray(self.sim.get_state().flatten(), dtype=np.float64)

    def set_sim_state(self, flat: np.ndarray) -> None:
        """Set the full MuJoCo state (used to render recorded demonstrations)."""
        flat = np.asarray(flat, dtype=np.float64)
        expected = self.get_sim_state().shape[0]
        if flat.shape != (expected,):
            raise EnvError(f"sim state must have {expected} values, got {flat.shape}")
        self._env.regenerate_obs_from_state(flat)

    def render_views(self) -> np.ndarray:
        """(agentview, eye_in_hand) of the current state, uint8 (2, H, W, 3), right side up."""
        if not self.cameras:
            raise EnvError("this TaskEnv was built without cameras (cameras=False)")
        if self._renderer is not None:
            return self._renderer.render_views()
        self._make_render_context_current()
        s = self.camera_size
        views = [self.sim.render(width=s, height=s, camera_name=c)[::-1] for c in CAMERA_NAMES]
        return np.ascontiguousarray(np.stack(views)).astype(np.uint8, copy=False)

    def _make_render_context_current(self) -> None:
        """robosuite's offscreen render does not make its own GL context current, so with two
        envs in one process the second env's context stays current and the first env renders
        wrong images (measured: mean pixel difference 59 / 255). Bind this env's first."""
        ctx = getattr(self.sim, "_render_context_offscreen", None)
        if ctx is not None and getattr(ctx, "gl_ctx", None) is not None:
            ctx.gl_ctx.make_current()

    def low_dim(self) -> dict[str, np.ndarray]:
        """LIBERO's low-dimensional observations of the current state."""
        from robosuite.utils.transform_utils import quat2axisangle

        robot = self.libero_env.robots[0]
        sim = self.sim
        joints = np.array([sim.data.qpos[i] for i in robot._ref_joint_pos_indexes])
        grip = np.array([sim.data.qpos[i] for i in robot._ref_gripper_joint_pos_indexes])
        eef_site = robot.eef_site_id
        pos = np.array(sim.data.site_xpos[eef_site])
        # Same as robosuite's robot0_eef_quat observable: the hand body's orientation.
        quat = np.array(sim.data.body_xquat[sim.model.body_name2id(robot.robot_model.eef_name)])
        quat = quat[[1, 2, 3, 0]]  # MuJoCo wxyz -> robosuite xyzw
        ee = np.concatenate([pos, quat2axisangle(quat)])
        return {
            "joint_states": joints.astype(np.float64),
            "gripper_states": grip.astype(np.float64),
            "ee_states": ee.astype(np.float64),
        }

    def _observation(self, raw: dict) -> Observation:
        # From the current MuJoCo data (robosuite's observables may lag by a substep), so
        # obs.state always equals low_dim()'s joint_states + gripper_states.
        ld = self.low_dim()
        state = np.concatenate([ld["joint_states"], ld["gripper_states"]])
        images = self.render_views() if self.cameras else None
        return Observation(images=images, state=state.astype(np.float32), raw=raw)

    def close(self) -> None:
        if self._renderer is not None:
            close = getattr(self._renderer, "close", None)
            if close:
                close()
            self._renderer = None
        if getattr(self, "_env", None) is not None:
            self._env.close()
            self._env = None

    def __enter__(self) -> "TaskEnv":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

