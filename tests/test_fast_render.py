"""Fast render path: mesh simplification, culling, and the real LIBERO views vs stock."""
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np
import pytest

from sim_client.render.fast_render import FastRenderConfig, FastRenderer, frustum_visible
from sim_client.render.mesh_simplify import (MeshData, SimplifyConfig, cached_simplify, crease_normals, simplify_mesh,
                                      target_faces)

MAX_MEAN_ABS_DIFF = 8.0  # fast against stock views, mean |difference| per pixel channel, 0-255 scale


def uv_sphere(n: int = 40, radius: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    theta, phi = np.meshgrid(np.linspace(0, np.pi, n), np.linspace(0, 2 * np.pi, 2 * n, endpoint=False), indexing="ij")
    vert = radius * np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1)
    vert = vert.reshape(-1, 3)
    idx = np.arange(n * 2 * n).reshape(n, 2 * n)
    a, b = idx[:-1], np.roll(idx, -1, axis=1)[:-1]
    c, d = idx[1:], np.roll(idx, -1, axis=1)[1:]
    face = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)])
    # Unshared corners, as many LIBERO .obj meshes store them.
    flat_vert = vert[face].reshape(-1, 3).astype(np.float32)
    flat_face = np.arange(len(flat_vert), dtype=np.int32).reshape(-1, 3)
    return flat_vert, flat_face


def mesh_data(vert, face) -> MeshData:
    normal = vert / np.linalg.norm(vert, axis=1, keepdims=True)
    return MeshData(vert, face, normal.astype(np.float32), face, np.zeros((0, 2), np.float32), np.zeros((0, 3), np.int32))


def test_simplify_keeps_the_shape_of_a_sphere():
    vert, face = uv_sphere()
    mesh = simplify_mesh(mesh_data(vert, face), target=300, textured=False, weld_tol_m=1e-6)
    assert len(face) > 5000 and 150 <= len(mesh.face) <= 330
    radii = np.linalg.norm(mesh.vert, axis=1)
    assert np.abs(radii - 0.05).max() < 0.004
    # Crease normals of a smooth sphere point outwards.
    corner_normals = mesh.normal[mesh.facenormal].reshape(-1, 3)
    corner_pos = mesh.vert[mesh.face].reshape(-1, 3)
    outward = (corner_normals * corner_pos).sum(axis=1) / np.linalg.norm(corner_pos, axis=1)
    assert np.mean(outward > 0.8) > 0.98 and outward.mean() > 0.95


def test_crease_normals_keep_cube_edges_sharp():
    vert = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=np.float32)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    face = np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))], dtype=np.int32)
    normal, facenormal = crease_normals(vert, face)
    assert len(normal) == 6  # one per side: no smoothing across the 90 degree edges
    axis_aligned = np.abs(normal).max(axis=1)
    assert np.allclose(axis_aligned, 1.0, atol=1e-5)


def test_target_faces_and_disk_cache(tmp_path):
    vert, face = uv_sphere()
    source = mesh_data(vert, face)
    cfg = SimplifyConfig(edge_m=0.01, min_fraction=0.0, max_fraction=1.0, min_faces=48)
    assert 280 < target_faces(source, cfg) < 320  # sphere area 4 pi r^2 over edge^2 = 314
    first, hit1 = cached_simplify(source, cfg, False, tmp_path)
    second, hit2 = cached_simplify(source, cfg, False, tmp_path)
    assert (hit1, hit2) == (False, True)
    assert np.array_equal(first.face, second.face) and np.array_equal(first.vert, second.vert)
    assert len(list(tmp_path.glob("*.npz"))) == 1
    with pytest.raises(ValueError):
        SimplifyConfig(edge_m=0)


TINY_SCENE = """
<mujoco>
  <asset>
    <mesh name="tetra" vertex="0 0 0  0.2 0 0  0 0.2 0  0 0 0.2"/>
  </asset>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1" castshadow="false"/>
    <camera name="top" pos="0 0 2" xyaxes="1 0 0 0 1 0" fovy="45"/>
    <geom name="red_box" type="box" pos="0 0.3 0" size="0.2 0.1 0.05" rgba="1 0 0 1" group="1"/>
    <geom name="green_floor" type="box" pos="0 0 -0.2" size="2 2 0.01" rgba="0 1 0 1" group="1"/>
    <geom name="mesh" type="mesh" mesh="tetra" pos="-0.4 -0.3 0" rgba="0 0 1 1" group="1"/>
    <geom name="behind" type="sphere" pos="0 0 3" size="0.1" group="1"/>
  </worldbody>
</mujoco>
"""


def test_tiny_scene_right_side_up_and_culled(tmp_path):
    model = mujoco.MjModel.from_xml_string(TINY_SCENE)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    seen = frustum_visible(model, data, 0)
    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) for g in range(model.ngeom)]
    assert dict(zip(names, seen.tolist())) == {"red_box": True, "green_floor": True, "mesh": True, "behind": False}
    with FastRenderer((model, data), ["top"], size=64, config=FastRenderConfig(cache_dir=str(tmp_path))) as r:
        image = r.render()
        assert image.shape == (1, 64, 64, 3) and image.dtype == np.uint8
        # The red box sits at +y, which is up in the camera's image: red rows are on top.
        red_rows = np.nonzero((image[0, ..., 0] > 150) & (image[0, ..., 1] < 80))[0]
        assert len(red_rows) > 20 and red_rows.max() < 32
        with pytest.raises(ValueError):
            r.render(np.zeros(3))
    culled = FastRenderConfig(cache_dir=str(tmp_path), cull=True)
    with FastRenderer((model, data), ["top"], size=64, config=culled) as r:
        # Culling never changes a pixel as long as no light casts shadows (LIBERO's don't).
        assert np.array_equal(r.render(), image)
        assert r.profile()["top"]["scene_geoms"] == 3
    with pytest.raises(ValueError, match="unknown camera"):
        FastRenderer((model, data), ["nope"], size=64)


@pytest.fixture(scope="module")
def libero_env():
    from sim_client.env import TaskEnv
    from sim_client.suites import get_task

    env = TaskEnv(get_task("spatial", 0), cameras=True, camera_size=128)
    yield env
    env.close()


@pytest.fixture(scope="module")
def render_cache(tmp_path_factory):
    return tmp_path_factory.mktemp("render_cache")


@pytest.mark.slow
def test_fast_views_match_stock_on_real_states(libero_env, render_cache):
    env = libero_env
    cache = render_cache
    env.reset(0)
    states = [env.get_sim_state()]
    for _ in range(6):
        env.step([0.6, -0.4, -0.5, 0, 0, 0, -1])
    states.append(env.get_sim_state())
    renderer = FastRenderer(env.libero_env, config=FastRenderConfig(cache_dir=str(cache)))
    try:
        for state in states:
            env.set_sim_state(state)
            stock = env.render_views()
            fast = renderer.render()
            assert fast.shape == (2, 128, 128, 3) and fast.dtype == np.uint8
            diff = np.abs(stock.astype(np.int16) - fast.astype(np.int16)).mean()
            upside_down = np.abs(stock.astype(np.int16) - fast[:, ::-1].astype(np.int16)).mean()
            assert diff <= MAX_MEAN_ABS_DIFF, diff
            assert upside_down > 2 * diff  # same orientation as the stock (right side up) views
        assert renderer.stats["agentview"].faces_after < renderer.stats["agentview"].faces_before / 4
        # A flat state is drawn without touching the physics.
        other = renderer.render(states[0])
        assert np.array_equal(env.get_sim_state(), states[1])
        env.set_sim_state(states[0])
        assert np.array_equal(renderer.render(), other)
    finally:
        renderer.close()
    # Closing ours must leave robosuite's own renderer working (GL objects are per context).
    env.set_sim_state(states[1])
    assert np.array_equal(env.render_views(), stock)


@pytest.mark.slow
def test_taskenv_fast_renderer(libero_env, render_cache, monkeypatch):
    env = libero_env
    monkeypatch.setenv("TAIL_RENDER_CACHE", str(render_cache))  # keep the test out of ~/.cache
    env.reset(1)
    renderer = env._attach_fast_renderer()  # what TaskEnv(fast_render=True) renders with
    try:
        views = renderer.render_views()
        assert views.shape == (2, env.camera_size, env.camera_size, 3) and views.dtype == np.uint8
        state = env.get_sim_state()
        # A flat state row draws the same scene; after a physics step MuJoCo's poses lag
        # qpos by that step (robosuite does not re-run forward), so allow a sliver.
        from_state = renderer.render(state)
        assert np.abs(from_state.astype(np.int16) - views.astype(np.int16)).mean() < 1.0
        stock = env.render_views()
        assert np.abs(stock.astype(np.int16) - views.astype(np.int16)).mean() <= MAX_MEAN_ABS_DIFF
    finally:
        renderer.close()


@pytest.mark.slow
def test_follows_a_hard_reset_and_keeps_stock_rendering_intact(libero_env, render_cache):
    """robosuite's default hard reset compiles a new model and MjSim (and GL context)."""
    env = libero_env
    robosuite_env = env.libero_env
    renderer = FastRenderer(robosuite_env, config=FastRenderConfig(cache_dir=str(render_cache)))
    try:
        renderer.render()
        old_model = renderer.model
        robosuite_env.hard_reset = True
        try:
            robosuite_env.reset()
        finally:
            robosuite_env.hard_reset = False
        assert robosuite_env.sim.model._model is not old_model
        fast = renderer.render()
        assert renderer.model is robosuite_env.sim.model._model
        stock = env.render_views()
        assert np.abs(stock.astype(np.int16) - fast.astype(np.int16)).mean() <= MAX_MEAN_ABS_DIFF
    finally:
        renderer.close()
    assert np.array_equal(env.render_views(), stock)
