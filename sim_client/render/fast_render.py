"""Fast camera images for LIBERO scenes: the same views from simplified render meshes.

The stock path (robosuite's `sim.render`) draws every visual mesh triangle of the scene
(~293k for a LIBERO-Spatial scene) on the CPU rasteriser, ~0.1 s per 128x128 view.
`FastRenderer` draws each camera from a copy of the compiled model whose visible meshes
are decimated (`sim_client.render.mesh_simplify`) to a level of detail chosen per camera (the
agent view sees the table from ~1 m, the wrist camera sees objects from a few cm, and
the gripper it rides on from closer still) and, by default, without multisampling. Poses come from the physics model's MjData
(or a flat LIBERO `states` row); physics is unchanged, only the pictures get cheaper.

    renderer = FastRenderer(raw_env)                  # OffScreenRenderEnv, robosuite env or MjSim
    images = renderer.render()                        # uint8 (2, 128, 128, 3), right side up
    images = renderer.render(flat_state)              # a LIBERO `states` row, physics untouched
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import mujoco
import numpy as np

from sim_client.render.mesh_simplify import (SimplifyConfig, SimplifyStats, default_cache_dir, meshes_on_subtree,
                                     simplified_render_model)

# Same order as TaskEnv.render_views: (agentview, eye_in_hand).
DEFAULT_CAMERAS = ("agentview", "robot0_eye_in_hand")


@dataclass(frozen=True)
class FastRenderConfig:
    """Settings of the fast path.

    simplify: mesh decimation for cameras not named in camera_edge_m.
    camera_edge_m: (camera, target triangle side in metres) pairs: a per-camera level of
        detail. Cameras with the same settings share one simplified model.
    attached_edge_m: triangle side for meshes carried by a camera's own body (the
        gripper under the wrist camera): always seen from centimetres away.
    msaa_samples: multisampling of the fast path. 0 (default) halves its cost for about
        +1 mean abs diff against the stock images, which use the model's 4 samples;
        None keeps the model's setting.
    cull: skip geoms whose bounding sphere lies outside the camera's view frustum. Exact
        only while no light casts shadows (LIBERO's lights don't): a geom outside the
        view can still shadow it. Off by default: measured, llvmpipe discards off-screen
        triangles about as fast as the numpy test costs.
    geom_groups: groups drawn; robosuite shows 1 and 2 (visual) and hides 0 (collision).
    cache_dir: where simplified meshes are kept ('' = $TAIL_RENDER_CACHE or
        ~/.cache/tail/render_meshes); use_cache=False recomputes them every time.
    """

    simplify: SimplifyConfig = field(default_factory=SimplifyConfig)
    camera_edge_m: tuple[tuple[str, float], ...] = (("agentview", 0.015), ("robot0_eye_in_hand", 0.012))
    attached_edge_m: float = 0.003
    msaa_samples: int | None = 0
    cull: bool = False
    geom_groups: tuple[int, ...] = (1, 2)
    cache_dir: str = ""
    use_cache: bool = True

    def __post_init__(self) -> None:
        if not self.geom_groups or any(not 0 <= g < mujoco.mjNGROUP for g in self.geom_groups):
            raise ValueError(f"geom_groups must be in 0..{mujoco.mjNGROUP - 1}, got {self.geom_groups}")
        for _, edge in (*self.camera_edge_m, ("attached", self.attached_edge_m)):
            SimplifyConfig(edge_m=edge)  # validates the value
        if self.msaa_samples is not None and not 0 <= self.msaa_samples <= 16:
            raise ValueError(f"msaa_samples must be in 0..16 or None, got {self.msaa_samples}")

    def simplify_for(self, camera: str, edge_m: float | None = None) -> SimplifyConfig:
        """Decimation settings of `camera` (or of an explicit edge length)."""
        if edge_m is None:
            edge_m = dict(self.camera_edge_m).get(camera, self.simplify.edge_m)
        return replace(self.simplify, edge_m=edge_m)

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


class _GLView:
    """One offscreen GL context + MuJoCo render context for one (simplified) model."""

    def __init__(self, model: mujoco.MjModel, size: int):
        from mujoco.gl_context import GLContext

        self.model = model
        self.gl = GLContext(size, size)
        self.gl.make_current()
        self.con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)  # uploads meshes, textures
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self.con)
        self.scene = mujoco.MjvScene(model, maxgeom=max(1000, 2 * model.ngeom))
        self.camera = mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self.rect = mujoco.MjrRect(0, 0, size, size)
        self.base_alpha = model.geom_rgba[:, 3].copy()

    def update(self, data: mujoco.MjData, camera_id: int, option: mujoco.MjvOption, cull: bool) -> None:
        """Build the scene of one camera (CPU side)."""
        if cull:
            # A geom with alpha 0 is left out of the scene by mjv_updateScene.
            seen = frustum_visible(self.model, data, camera_id)
            self.model.geom_rgba[:, 3] = np.where(seen, self.base_alpha, 0.0)
        self.camera.fixedcamid = camera_id
        mujoco.mjv_updateScene(self.model, data, option, None, self.camera, mujoco.mjtCatBit.mjCAT_ALL, self.scene)

    def draw(self, out: np.ndarray) -> None:
        """Rasterise the scene and read it back, right side up."""
        self.gl.make_current()
        mujoco.mjr_render(self.rect, self.scene, self.con)
        mujoco.mjr_readPixels(out, None, self.rect, self.con)
        out[:] = out[::-1]  # OpenGL reads bottom row first

    def close(self) -> None:
        # Free GL objects with *this* context current: freeing them while another
        # context (e.g. robosuite's) is current deletes that context's objects instead.
        if self.con is not None:
            self.gl.make_current()
            self.con.free()
            self.con = None  # the binding's destructor frees again: let it run in our context too
            self.gl.free()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass


def frustum_visible(model: mujoco.MjModel, data: mujoco.MjData, camera_id: int, aspect: float = 1.0) -> np.ndarray:
    """bool (ngeom,): geoms whose bounding sphere may reach the camera's image."""
    rot = data.cam_xmat[camera_id].reshape(3, 3)  # columns: camera x, y, z (looks along -z)
    local = (data.geom_xpos - data.cam_xpos[camera_id]) @ rot
    depth = -local[:, 2]
    tan_y = np.tan(np.deg2rad(model.cam_fovy[camera_id]) / 2)
    tan_x = tan_y * aspect
    radius = model.geom_rbound * 1.01 + 1e-3
    visible = depth > -radius
    visible &= np.abs(local[:, 0]) - tan_x * depth <= radius * np.sqrt(1 + tan_x**2)
    visible &= np.abs(local[:, 1]) - tan_y * depth <= radius * np.sqrt(1 + tan_y**2)
    # Planes (and anything without a bound) are unbounded: always drawn.
    visible |= (model.geom_type == mujoco.mjtGeom.mjGEOM_PLANE) | (model.geom_rbound <= 0)
    return visible


class FastRenderer:
    """Renders `camera_names` at `size`x`size` from simplified meshes.

    render() returns uint8 (len(camera_names), size, size, 3), right side up, in the
    order given (default: agentview, eye_in_hand, as TaskEnv.render_views)."""

    def __init__(self, source, camera_names: tuple[str, ...] | list[str] = DEFAULT_CAMERAS, size: int = 128,
                 config: FastRenderConfig | None = None):
        self.config = config or FastRenderConfig()
        self._source = source
        self.model, self.data, _ = physics_of(source)
        limit = min(self.model.vis.global_.offwidth, self.model.vis.global_.offheight)
        if not 16 <= size <= limit:
            raise ValueError(f"size must be in 16..{limit}, got {size}")
        self.camera_names = tuple(camera_names)
        self.size = size
        self._option = mujoco.MjvOption()
        self._option.geomgroup[:] = 0
        for g in self.config.geom_groups:
            self._option.geomgroup[g] = 1
        self._views: dict[tuple, _GLView] = {}           # (SimplifyConfig, attached mesh ids) -> view
        self._view_stats: dict[tuple, SimplifyStats] = {}
        self._state_data: mujoco.MjData | None = None
        self._build()

    def _build(self) -> None:
        """Simplified copies of the current physics model, one per level of detail."""
        self._close_views()
        ids = [mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, c) for c in self.camera_names]
        if not self.camera_names or min(ids) < 0:
            known = [mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(self.model.ncam)]
            missing = [c for c, i in zip(self.camera_names, ids) if i < 0] or "(none given)"
            raise ValueError(f"unknown camera(s) {missing}; the model has {known}")
        self._camera_ids = ids
        self.stats: dict[str, SimplifyStats] = {}
        self._camera_views = []
        # No cap on what the camera's own body keeps: it fills a good part of that view.
        attached_cfg = replace(self.config.simplify_for("", self.config.attached_edge_m), max_fraction=1.0)
        try:
            for camera, camera_id in zip(self.camera_names, ids):
                cfg = self.config.simplify_for(camera)
                body = int(self.model.cam_bodyid[camera_id])
                attached = tuple(sorted(meshes_on_subtree(self.model, body))) if body > 0 else ()
                key = (cfg, attached)
                if key not in self._views:
                    model, stats = simplified_render_model(
                        self.model, cfg, self.config.geom_groups, self.config.resolved_cache_dir(),
                        overrides={mesh_id: attached_cfg for mesh_id in attached})
                    if self.config.msaa_samples is not None:
                        model.vis.quality.offsamples = self.config.msaa_samples
                    self._views[key] = _GLView(model, self.size)
                    self._view_stats[key] = stats
                self.stats[camera] = self._view_stats[key]
                self._camera_views.append(self._views[key])
        finally:
            self._restore_stock_context()
        self._state_data = None  # for flat states, so physics is not touched

    @property
    def stats_line(self) -> str:
        parts = [f"{cam}: {s.faces_before} -> {s.faces_after} triangles ({s.meshes} meshes, {s.kept} left as they were, "
                 f"{s.cache_hits} cached, {s.seconds:.2f} s)" for cam, s in self.stats.items()]
        return "; ".join(parts)

    def render(self, state: np.ndarray | mujoco.MjData | None = None, out: np.ndarray | None = None) -> np.ndarray:
        """Images of the current physics state, of a flat LIBERO state row, or of an MjData."""
        if not self._views:
            raise RuntimeError("FastRenderer is closed")
        self._follow_source()
        data = self._data_for(state)
        n, s = len(self.camera_names), self.size
        if out is None:
            out = np.empty((n, s, s, 3), dtype=np.uint8)
        elif out.shape != (n, s, s, 3) or out.dtype != np.uint8:
            raise ValueError(f"out must be uint8 {(n, s, s, 3)}, got {out.dtype} {out.shape}")
        try:
            for i, (camera_id, view) in enumerate(zip(self._camera_ids, self._camera_views)):
                view.update(data, camera_id, self._option, self.config.cull)
                view.draw(out[i])
        finally:
            self._restore_stock_context()
        return out

    def profile(self, repeats: int = 10) -> dict[str, dict[str, float]]:
        """ms per view of the current state, split into scene building and draw + read-back."""
        import time

        self._follow_source()
        result = {}
        image = np.empty((self.size, self.size, 3), dtype=np.uint8)
        try:
            for camera, camera_id, view in zip(self.camera_names, self._camera_ids, self._camera_views):
                scene_s = draw_s = 0.0
                for _ in range(repeats):
                    t0 = time.perf_counter()
                    view.update(self.data, camera_id, self._option, self.config.cull)
                    t1 = time.perf_counter()
                    view.draw(image)
                    draw_s += time.perf_counter() - t1
                    scene_s += t1 - t0
                result[camera] = {"scene_ms": 1000 * scene_s / repeats, "draw_read_ms": 1000 * draw_s / repeats,
                                  "scene_geoms": int(view.scene.ngeom)}
        finally:
            self._restore_stock_context()
        return result

    def render_views(self) -> np.ndarray:
        """TaskEnv's hook: the views of the env's current state."""
        return self.render()

    def _follow_source(self) -> None:
        # A hard reset (robosuite's default) compiles a new model and MjSim: rebuild from it
        # (cheap once its meshes are cached) rather than draw a stale scene.
        model, data, _ = physics_of(self._source)
        if model is not self.model:
            self.model, self.data = model, data
            self._build()
        self.data = data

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
        # so stock rendering in the same process keeps working after ours. It is looked up
        # each time, never kept: holding robosuite's render context past a hard reset would
        # let it be freed later, while the new one is current, deleting the new one's objects.
        context = physics_of(self._source)[2]
        if context is not None:
            context.gl_ctx.make_current()

    def _close_views(self) -> None:
        for view in self._views.values():
            view.close()
        self._views = {}

    def close(self) -> None:
        self._close_views()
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


__all__ = ["DEFAULT_CAMERAS", "FastRenderConfig", "FastRenderer", "SimplifyConfig", "frustum_visible",
           "physics_of"]
