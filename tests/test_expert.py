"""Scripted expert: goal planning, grasp data, and a real run on a spatial task."""

from __future__ import annotations

import numpy as np
import pytest

from sim_client.expert.scripted import ExpertEpisode, ScriptedExpert, plan_goal
from sim_client.expert.geometry import category
from sim_client.expert.grasp import GRASP_PARAMS_FILE, grasp_params


def test_plan_orders_two_step_goals():
    # "put the black bowl in the bottom drawer and close it" lists close first in BDDL
    goal = [["close", "cab_bottom_region"], ["in", "bowl_1", "cab_bottom_region"]]
    plan = plan_goal(goal, {"cab_bottom_region": "cab_bottom_region"})
    assert plan == [["open", "cab_bottom_region", "room"], ["in", "bowl_1", "cab_bottom_region"],
                    ["close", "cab_bottom_region"]]
    # "open the drawer and put the bowl in it": open part-way (room), place, then open fully
    goal = [["open", "cab_top_region"], ["in", "bowl_1", "cab_top_region"]]
    plan = plan_goal(goal, {"cab_top_region": "cab_top_region"})
    assert plan == [["open", "cab_top_region", "room"], ["in", "bowl_1", "cab_top_region"],
                    ["open", "cab_top_region"]]
    # switches come first; a drawer nothing goes into is closed before placements
    goal = [["on", "pan_1", "stove_1_cook_region"], ["turnon", "stove_1"], ["close", "cab_top_region"]]
    assert [p[0] for p in plan_goal(goal)] == ["turnon", "close", "on"]
    # the microwave's contain region is opened through the fixture itself
    goal = [["in", "mug_1", "microwave_1_heating_region"], ["close", "microwave_1"]]
    plan = plan_goal(goal, {"microwave_1_heating_region": "microwave_1"})
    assert plan == [["open", "microwave_1", "room"], ["in", "mug_1", "microwave_1_heating_region"],
                    ["close", "microwave_1"]]


def test_grasp_params_are_data():
    import json

    table = json.loads(GRASP_PARAMS_FILE.read_text())
    assert "default" in table and table["akita_black_bowl"]["mode"] == "rim"
    assert category("akita_black_bowl_2") == "akita_black_bowl"
    assert grasp_params("akita_black_bowl_1")["mode"] == "rim"
    assert grasp_params("unknown_thing_1")["mode"] == table["default"]["mode"]


@pytest.mark.slow
def test_expert_solves_a_spatial_task_and_its_actions_replay():
    from sim_client.env import TaskEnv
    from sim_client.suites import get_suite

    suite = get_suite("spatial")
    task = suite.tasks[0]
    env = TaskEnv(task, cameras=False)
    try:
        ep = ScriptedExpert(task, seed=0).run(env, 0, suite.max_steps)
        assert isinstance(ep, ExpertEpisode)
        assert ep.success, ep.reason
        assert ep.reason == "" and 20 < ep.steps <= suite.max_steps
        t = ep.steps
        assert ep.actions.shape == (t, 7) and ep.actions.dtype == np.float32
        assert ep.sim_states.shape[0] == t and ep.sim_states.dtype == np.float64
        assert ep.low_dim["joint_states"].shape == (t, 7)
        assert ep.low_dim["gripper_states"].shape == (t, 2)
        assert ep.low_dim["ee_states"].shape == (t, 6)
        assert ep.rewards.shape == (t,) and ep.rewards[-1] == 1.0
        assert ep.dones[-1] == 1 and ep.dones[:-1].sum() == 0
        assert np.abs(ep.actions).max() <= 1.0

        # the recorded first state is the reset state, and replaying the actions
        # from reset(0) reproduces the success at the same step
        env.reset(0)
        np.testing.assert_array_equal(env.get_sim_state(), ep.sim_states[0])
        successes = [env.step(a)[1] for a in ep.actions]
        assert successes[-1] and not any(successes[:-1])

        # seeded: another seed gives a different (still valid) demonstration
        ep2 = ScriptedExpert(task, seed=1).run(env, 0, suite.max_steps)
        assert ep2.success
        n = min(ep.steps, ep2.steps)
        assert not np.allclose(ep.actions[:n], ep2.actions[:n])
    finally:
        env.close()


def test_expert_report_counts_tasks_at_target_and_lists_reasons():
    from sim_client.expert.report import render

    rows = [
        {"suite": "goal", "task": 3, "attempts": 3, "successes": 2, "mean_len": 250.0, "seconds": 9.0,
         "instruction": "open the top drawer and put the bowl inside", "failures": ["17: step budget spent"]},
        {"suite": "spatial", "task": 0, "attempts": 3, "successes": 3, "mean_len": 120.0, "seconds": 8.0,
         "instruction": "pick up the black bowl", "failures": []},
    ]
    md = render(rows, notes="a note")
    assert "**1 of 2 tasks reach >= 80% of attempts (5/6 episodes succeeded).**" in md
    assert "not every task succeeded" in md and "a note" in md
    assert md.index("| spatial | 0 |") < md.index("| goal | 3 |")  # suites in the report's order
    assert "- goal 3 (open the top drawer and put the bowl inside): 2/3. 17: step budget spent" in md
    assert "- spatial: 1/1 tasks >= 80%, 3/3 episodes" in md
