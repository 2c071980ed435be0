"""Fast camera images for LIBERO scenes: the same views from simplified render meshes.

The stock path (robosuite's `sim.render`) draws every visual mesh triangle of the scene
(~293k for a LIBERO-Spatial scene) on the CPU rasteriser, ~0.1 s per 128x128 view.
`FastRenderer` draws from a copy of the compiled model whose visible meshes are
decimated (`sim_client.mesh_simplify`), with one `mujoco.Renderer` for all cameras,
reading body and camera poses from the physics model's MjData (or a flat LIBERO
`states` row). Physics is unchanged; only the pictures get cheaper.

    renderer = FastRenderer(raw_env)                  # OffScreenRenderEnv, robosuite env or MjSim
    images = renderer.render()                        # uint8 (2, 128, 128, 3), right side up
    images = renderer.render(flat_state)              # a LIBERO `states` row, physics untouched
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np

from sim_client.mesh_simplify import SimplifyConfig, SimplifyStats, default_cache_dir, simplified_render_model

# Same order as TaskEnv.render_views: (agentview, eye_in_hand).
DEFAULT_CAMERAS = ("agentview", "robot0_eye_in_hand")


@dataclass(frozen=True)
class FastRenderConfig:
    """geom_groups: groups drawn; robosuite shows 1 and 2 (visual) and hides 0 (collision).
    cache_dir: where simplified meshes are kept ('' = $TAIL_RENDER_CACHE or
    ~/.cache/tail/render_meshes); use_cache=False recomputes them every time."""

    simplify: SimplifyConfig = field(default_factory=SimplifyConfig)
    geom_groups: tuple[int, ...] = (1, 2)
    cache_dir: str = ""
    use_cache: bool = True

    def __post_init__(self) -> None:
        if not self.geom_groups or any(not 0 <= g < mujoco.mjNGROUP for g in self.geom_groups):
            raise ValueError(f"geom_groups must be in 0..{mujoco.mjNGROUP - 1}, got {self.geom_groups}")

    def resolved_cache_dir(self) -> Path | None:
        if not self.use_cache:
            return None
        return Path(self.cache_dir) if self.cache_dir else default_cache_dir()


def physics_of(source) -> tuple[mujoco.MjModel, mujoco.MjData, object | None]:
    """(model, data, robosuite offscreen render context or None) of an env or sim.

    Accepts a LIBERO env (OffScreenRenderEnv / ControlEnv: `.env.sim`), a robosuite
    env (`.sim`), a robosuite MjSim (`.model._model`) or a (MjModel, MjData) pair."""
    if isinstance(source, tuple) and len(source) == 2 and isinstance(source[0], mujoco.MjModel):
        return source[0], source[1], None
    sim = source
    if hasattr(sim, "env") and hasattr(sim.env, "sim"):
        sim = sim.env.sim
    elif hasattr(sim, "sim"):
        sim = sim.sim
    model = getattr(getattr(sim, "model", None), "_model", None)
    data = getattr(getattr(sim, "data", None), "_data", None)
    if not isinstance(model, mujoco.MjModel) or not isinstance(data, mujoco.MjData):
        raise TypeError(f"FastRenderer needs a LIBERO/robosuite env, an MjSim or (MjModel, MjData); got {type(source).__name__}")
    return model, data, getattr(sim, "_render_context_offscreen", None)


class FastRenderer:
    """Renders `camera_names` at `size`x`size` from simplified meshes.

    render() returns uint8 (len(camera_names), size, size, 3), right side up, in the
    order given (default: agentview, eye_in_hand, as TaskEnv.render_views)."""

    def __init__(self, source, camera_names: tuple[str, ...] | list[str] = DEFAULT_CAMERAS, size: int = 128,
                 config: FastRenderConfig | None = None):
        self.config = config or FastRenderConfig()
        self.model, self.data, self._stock_context = physics_of(source)
        if not 16 <= size <= min(self.model.vis.global_.offwidth, self.model.vis.global_.offheight):
            raise ValueError(f"size must be in 16..{self.model.vis.global_.offwidth}, got {size}")
        missing = [c for c in camera_names if mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, c) < 0]
        if missing or not camera_names:
            known = [mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(self.model.ncam)]
            raise ValueError(f"unknown camera(s) {missing or '(none given)'}; the model has {known}")
        self.camera_names = tuple(camera_names)
        self.size = size
        self._source = source
        self._option = mujoco.MjvOption()
        self._option.geomgroup[:] = 0
        for g in self.config.geom_groups:
            self._option.geomgroup[g] = 1
        self._renderer: mujoco.Renderer | None = None
        self._build()

    def _build(self) -> None:
        """Simplified copy of the current physics model and a renderer for it."""
        if self._renderer is not None:
            self._renderer.close()
        self.render_model, self.stats = simplified_render_model(
            self.model, self.config.simplify, self.config.geom_groups, self.config.resolved_cache_dir())
        self._renderer = mujoco.Renderer(self.render_model, self.size, self.size)
        self._state_data: mujoco.MjData | None = None  # for flat states, so physics is not touched
        self._restore_stock_context()

    def _follow_source(self) -> None:
        # A hard reset (robosuite's default) compiles a new model and MjSim: rebuild from it
        # (cheap once its meshes are cached) rather than draw a stale scene.
        model, data, context = physics_of(self._source)
        if model is not self.model:
            self.model, self.data, self._stock_context = model, data, context
            self._build()
        self.data = data

    @property
    def stats_line(self) -> str:
        s: SimplifyStats = self.stats
        return (f"{s.meshes} meshes, {s.faces_before} -> {s.faces_after} triangles per frame, "
                f"{s.cache_hits} cached, {s.seconds:.2f} s")

    def render(self, state: np.ndarray | mujoco.MjData | None = None, out: np.ndarray | None = None) -> np.ndarray:
        """Images of the current physics state, of a flat LIBERO state row, or of an MjData."""
        if self._renderer is None:
            raise RuntimeError("FastRenderer is closed")
        self._follow_source()
        data = self._data_for(state)
        n, s = len(self.camera_names), self.size
        if out is None:
            out = np.empty((n, s, s, 3), dtype=np.uint8)
        elif out.shape != (n, s, s, 3) or out.dtype != np.uint8:
            raise ValueError(f"out must be uint8 {(n, s, s, 3)}, got {out.dtype} {out.shape}")
        for i, camera in enumerate(self.camera_names):
            self._renderer.update_scene(data, camera=camera, scene_option=self._option)
            self._renderer.render(out=out[i])  # mujoco.Renderer flips to right side up
        self._restore_stock_context()
        return out

    def render_views(self) -> np.ndarray:
        """TaskEnv's hook: the views of the env's current state."""
        return self.render()

    def _data_for(self, state) -> mujoco.MjData:
        if state is None:
            return self.data
        if isinstance(state, mujoco.MjData):
            return state
        flat = np.asarray(state, dtype=np.float64).reshape(-1)
        nq, nv = self.model.nq, self.model.nv
        if flat.shape[0] != 1 + nq + nv:
            raise ValueError(f"flat state must have 1 + nq + nv = {1 + nq + nv} values, got {flat.shape[0]}")
        if self._state_data is None:
            self._state_data = mujoco.MjData(self.model)
        d = self._state_data
        d.time, d.qpos[:], d.qvel[:] = flat[0], flat[1:1 + nq], flat[1 + nq:]
        d.mocap_pos[:], d.mocap_quat[:] = self.data.mocap_pos, self.data.mocap_quat
        # Poses only: kinematics plus camera/light placement is all a picture needs.
        mujoco.mj_kinematics(self.model, d)
        mujoco.mj_comPos(self.model, d)
        mujoco.mj_camlight(self.model, d)
        return d

    def _restore_stock_context(self) -> None:
        # robosuite's sim.render does not make its own GL context current; leave it current
        # so stock rendering in the same process keeps working after ours.
        if self._stock_context is not None:
            self._stock_context.gl_ctx.make_current()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
            self._restore_stock_context()

    def __enter__(self) -> "FastRenderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass


def attach(task_env) -> FastRenderer:
    """TaskEnv(fast_render=True) calls this: a FastRenderer on the env's sim."""
    from sim_client.env import CAMERA_NAMES

    # The robosuite env, not its MjSim: a hard reset swaps the MjSim, the env stays.
    return FastRenderer(task_env.libero_env, camera_names=CAMERA_NAMES, size=task_env.camera_size)


def stock_render(source, camera_names=DEFAULT_CAMERAS, size: int = 128) -> np.ndarray:
    """robosuite's own path (what LIBERO observations use), right side up, for comparison."""
    _, _, context = physics_of(source)
    sim = source.env.sim if hasattr(source, "env") else getattr(source, "sim", source)
    if context is not None:
        context.gl_ctx.make_current()
    return np.stack([sim.render(size, size, camera_name=c)[::-1] for c in camera_names])


__all__ = ["DEFAULT_CAMERAS", "FastRenderConfig", "FastRenderer", "attach", "SimplifyConfig", "physics_of", "stock_render"]
