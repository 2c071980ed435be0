"""TaskEnv on a real LIBERO env: layout, determinism, state get/set and BDDL success."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

from sim_client.env import EVAL_INIT, TRAIN_INIT, EnvError, TaskEnv
from sim_client.suites import get_task

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def env():
    e = TaskEnv(get_task("spatial", 0), cameras=True, camera_size=128)
    yield e
    e.close()


def test_init_split():
    assert list(TRAIN_INIT) == list(range(40)) and list(EVAL_INIT) == list(range(40, 50))
    assert not set(TRAIN_INIT) & set(EVAL_INIT)


def test_reset_step_layout(env):
    obs = env.reset(0)
    assert obs.images.shape == (2, 128, 128, 3) and obs.images.dtype == np.uint8
    assert obs.state.shape == (9,) and obs.state.dtype == np.float32
    ld = env.low_dim()
    assert ld["joint_states"].shape == (7,) and ld["gripper_states"].shape == (2,)
    assert ld["ee_states"].shape == (6,)
    np.testing.assert_allclose(ld["ee_states"][:3], obs.raw["robot0_eef_pos"], atol=1e-3)
    obs2, success = env.step(np.zeros(7))
    assert not success and obs2.images.shape == (2, 128, 128, 3)
    # Right side up: in agentview the table (bright, lower half) is below the robot base.
    agent = obs.images[0].astype(float).mean(axis=(1, 2))
    assert agent[64:].mean() > agent[:20].mean()


def test_render_views_match_observation(env):
    obs = env.reset(1)
    np.testing.assert_array_equal(env.render_views(), obs.images)


def test_replay_is_deterministic_and_states_roundtrip(env):
    rng = np.random.default_rng(0)
    actions = rng.uniform(-0.5, 0.5, size=(8, 7))
    ends = []
    for _ in range(2):
        env.reset(2)
        for a in actions:
            env.step(a)
        ends.append(env.get_sim_state())
    np.testing.assert_array_equal(ends[0], ends[1])
    # fixture placements (model body_pos, outside the flattened state) are fixed per init
    env.reset(2)
    layout = env.sim.model._model.body_pos.copy()
    env.reset(3)
    env.reset(2)
    np.testing.assert_array_equal(env.sim.model._model.body_pos, layout)
    env.reset(4)
    env.set_sim_state(ends[0])
    np.testing.assert_array_equal(env.get_sim_state(), ends[0])


def test_success_follows_bddl_goal(env):
    """Teleport the bowl onto the plate: the BDDL goal (on bowl plate) must then hold."""
    env.reset(0)
    assert not env.check_success()
    sim = env.sim
    plate = sim.data.body_xpos[sim.model.body_name2id("plate_1_main")].copy()
    joint = sim.model.get_joint_qpos_addr("akita_black_bowl_1_joint0")
    sim.data.qpos[joint[0]:joint[0] + 3] = plate + np.array([0.0, 0.0, 0.03])
    sim.data.qvel[:] = 0.0
    sim.forward()
    success = False
    for _ in range(15):
        _, success = env.step(np.array([0, 0, 0, 0, 0, 0, -1.0]))
    assert success and env.check_success()


def test_bad_input(env):
    with pytest.raises(EnvError, match="7 values"):
        env.step(np.zeros(6))
    with pytest.raises(EnvError, match="init_index"):
        env.reset(50)
    with pytest.raises(EnvError, match="sim state"):
        env.set_sim_state(np.zeros(3))


def test_camera_less_env_refuses_render():
    e = TaskEnv(get_task("goal", 7), cameras=False)
    try:
        obs = e.reset(0)
        assert obs.images is None and obs.state.shape == (9,)
        with pytest.raises(EnvError, match="without cameras"):
            e.render_views()
    finally:
        e.close()


def _object_positions(env) -> np.ndarray:
    """World positions of the task's movable objects (not fixtures, not the robot)."""
    sim = env.sim
    names = sorted(env.libero_env.objects_dict)
    return np.stack([sim.data.body_xpos[sim.model.body_name2id(env.libero_env.objects_dict[n].root_body)]
                     for n in names])


def test_sampled_placements_are_fresh_seeded_layouts():
    """--placements sampled: reproducible per seed, different across seeds, and never one of
    the task's 50 fixed init states (the 40 the demonstrations start from included)."""
    e = TaskEnv(get_task("spatial", 0), cameras=False)
    try:
        fixed = []
        for i in range(e.n_init_states):
            e.reset(i)
            fixed.append(_object_positions(e))
        sampled = []
        for seed in range(4):
            e.reset_sampled(seed)
            sampled.append(_object_positions(e))
        e.reset_sampled(2)
        np.testing.assert_allclose(_object_positions(e), sampled[2], atol=1e-9)  # seeded: the same layout
        for i, a in enumerate(sampled):
            for b in sampled[i + 1:]:
                assert np.abs(a - b).max() > 0.01
            nearest = min(np.abs(a - f).max() for f in fixed)
            assert nearest > 0.005, f"placement {i} reproduces a fixed init state ({nearest:.4f} m)"
        # fixed states still reset as before: the sampler's stream does not leak into them
        e.reset(3)
        np.testing.assert_allclose(_object_positions(e), fixed[3], atol=1e-9)
        with pytest.raises(EnvError, match="seed"):
            e.reset_sampled(-1)
    finally:
        e.close()
