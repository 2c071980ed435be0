"""Wide placements: seeded, reproducible, on the table, wider than the benchmark's, and never a
demonstration's layout."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from sim_client.demos.task import DEMO_PLACEMENT_BASE, TaskJob, attempt_plan, demo_placement_seed
from sim_client.placements import Start, widen, widened_regions
from sim_client.run_pool import MAX_RUN_SEED, make_jobs, placement_seed


def _fake_env(x_range, radius=0.025, inside=True):
    obj = SimpleNamespace(name="bowl", horizontal_radius=radius)
    sampler = SimpleNamespace(mujoco_objects=[obj], x_ranges=[x_range], y_ranges=[(0.0, 0.02)],
                              ensure_object_boundary_in_range=inside, reference_pos=(0, 0, 0.9))
    fixture = SimpleNamespace(mujoco_objects=[SimpleNamespace(name="cabinet", horizontal_radius=0.05)],
                              x_ranges=[(0.0, 0.02)], y_ranges=[(0.0, 0.02)],
                              ensure_object_boundary_in_range=False, reference_pos=(0, 0, 0.9))
    return SimpleNamespace(placement_initializer=SimpleNamespace(samplers={"bowl": sampler, "cab": fixture}),
                           fixtures_dict={"cabinet": object()}, table_full_size=(1.0, 1.2, 0.05),
                           workspace_offset=(0, 0, 0.9))


def test_widened_interval_is_the_drawn_one_scaled_about_its_centre():
    # LIBERO's region (-0.06, -0.04) with radius 0.025 is drawn uniformly from (-0.065, -0.035)
    (r,) = widened_regions(_fake_env((-0.06, -0.04)), 2.0)
    assert r.object == "bowl" and not r.clipped  # the fixture is left alone
    np.testing.assert_allclose(r.default_x, (-0.065, -0.035))
    np.testing.assert_allclose(r.x, (-0.08, -0.02))


def test_widened_region_is_clipped_at_the_table_edge():
    (r,) = widened_regions(_fake_env((0.40, 0.48), radius=0.02, inside=False), 3.0)
    assert r.clipped and r.x[1] == pytest.approx(0.5 - 0.02)  # centre at least its radius inside


def test_widen_restores_the_samplers_draw():
    env = _fake_env((-0.06, -0.04))
    sampler = env.placement_initializer.samplers["bowl"]
    with widen(env, 2.0):
        xs = [sampler._sample_x(0.025) for _ in range(200)]
    assert min(xs) >= -0.08 and max(xs) <= -0.02 and np.ptp(xs) > 0.04
    assert not hasattr(sampler, "_sample_x")  # the class's own draw is back


def test_start_is_one_thing_or_the_other():
    assert Start(init_index=3).mode == "init" and Start(placement_seed=5, placement_scale=2).mode == "wide"
    with pytest.raises(ValueError):
        Start(init_index=3, placement_seed=5)
    with pytest.raises(ValueError):
        Start(placement_seed=5, placement_scale=0.5)


def test_demonstration_layouts_are_never_a_run_layout():
    job = TaskJob(suite="spatial", task_index=1, demos=50, valid=10, out="x", max_attempts=150, placement_scale=2.0)
    demo_seeds = {st.placement_seed for st, _ in attempt_plan(job)}
    assert min(demo_seeds) == demo_placement_seed(1, 0) >= DEMO_PLACEMENT_BASE
    largest_run_seed = placement_seed(MAX_RUN_SEED, 7, 9_999)
    assert largest_run_seed < DEMO_PLACEMENT_BASE
    with pytest.raises(ValueError):
        make_jobs(SimpleNamespace(name="spatial"), [0], 1, MAX_RUN_SEED + 1, None, "wide")
    wide = make_jobs(SimpleNamespace(name="spatial"), [0, 1], 3, 4, None, "wide", 2.0)
    assert {j.placement_scale for j in wide} == {2.0} and all(j.init_index == -1 for j in wide)


@pytest.fixture(scope="module")
def env():
    from sim_client.env import TaskEnv
    from sim_client.suites import get_suite

    e = TaskEnv(get_suite("spatial").tasks[1], cameras=False)
    yield e
    e.close()


def test_wide_layouts_are_seeded_on_the_table_and_wider(env):
    bowl = env.sim.model.body_name2id("akita_black_bowl_1_main")
    regions = {r.object: r for r in widened_regions(env.libero_env, 2.0)}

    def start(seed, scale):
        env.reset_sampled(seed, scale)
        return np.array(env.sim.data.body_xpos[bowl][:2])

    np.testing.assert_array_equal(start(11, 2.0), start(11, 2.0))  # reproducible
    wide = np.array([start(s, 2.0) for s in range(6)])
    default = np.array([start(s, 1.0) for s in range(6)])
    r = regions["akita_black_bowl_1"]
    # settled positions stay within the widened interval (a few mm of settling allowed)
    assert (wide[:, 0] >= r.x[0] - 0.005).all() and (wide[:, 0] <= r.x[1] + 0.005).all()
    assert (wide[:, 1] >= r.y[0] - 0.005).all() and (wide[:, 1] <= r.y[1] + 0.005).all()
    assert (np.abs(wide) < [0.5, 0.6]).all()  # on the table
    assert np.ptp(wide, axis=0).max() > np.ptp(default, axis=0).max()
    assert np.ptp(default[:, 0]) <= r.default_x[1] - r.default_x[0] + 0.005


def test_a_draw_that_throws_an_object_is_drawn_again(monkeypatch):
    """Spatial task 0, wide: the first draw of this seed puts the target bowl against the ramekin,
    the contacts throw it out of its region; the reset draws again and every object stays put."""
    import sim_client.env as env_module
    from sim_client.env import EnvError, TaskEnv
    from sim_client.placements import displaced
    from sim_client.suites import get_suite

    e = TaskEnv(get_suite("spatial").tasks[0], cameras=False)
    try:
        seed = 3_000_000_001  # a demonstration seed whose first wide draw was thrown (measured)
        e.reset_sampled(seed, 2.0)
        assert e.layout_draws == 2
        assert displaced(e.libero_env, widened_regions(e.libero_env, 2.0)) == []
        first = np.array(e.sim.data.body_xpos[e.libero_env.obj_body_id["akita_black_bowl_1"]])
        e.reset_sampled(seed, 2.0)
        np.testing.assert_array_equal(first, e.sim.data.body_xpos[e.libero_env.obj_body_id["akita_black_bowl_1"]])
        monkeypatch.setattr(env_module, "MAX_LAYOUT_DRAWS", 1)
        with pytest.raises(EnvError, match="no layout in 1 draws"):
            e.reset_sampled(seed, 2.0)
    finally:
        e.close()
