"""Per-episode events (sim_client.events): grasp and release positions against the goal's
objects, from the real LIBERO simulation, in the report and on the /episode/events topic."""

from __future__ import annotations

import json

import numpy as np
import pytest
from mcap.reader import make_reader

from sim_client.episode import PolicyReply, run_episode
from sim_client.recording.mcap_inspect import format_events, inspect_mcap
from sim_client.recording.mcap_log import EVENTS_TOPIC, EpisodeInfo, EpisodeRecorder

OPEN, CLOSE = -1.0, 1.0
# steps 0-2 move with the gripper open, 3-5 close it, 6-7 open it again
SCRIPT = [([0.3, -0.2, -0.4], OPEN)] * 3 + [([0.0, 0.2, 0.0], CLOSE)] * 3 + [([0.2, 0.0, 0.3], OPEN)] * 2


@pytest.fixture(scope="module")
def env():
    from sim_client.env import TaskEnv
    from sim_client.suites import get_task

    task_env = TaskEnv(get_task("spatial", 0), cameras=True, camera_size=64)
    yield task_env
    task_env.close()


class ScriptedPolicy:
    """Fixed actions; at each step it reads the state straight from sim.data (by name, not
    through sim_client.events) and keeps what it was given."""

    backend, adapter_id = "local", "script"

    def __init__(self, env, script):
        self.env, self.script = env, script
        self.seen: list[dict] = []
        self.states: list[np.ndarray] = []

    def start_episode(self, session_id, instruction):
        self.seen, self.states = [], []

    def _body(self, name):
        sim = self.env.sim
        root = self.env.libero_env.objects_dict[name].root_body
        return np.array(sim.data.body_xpos[sim.model.body_name2id(root)])

    def act(self, step, images, state):
        data = self.env.sim.data
        self.seen.append({"hand": np.array(data.get_site_xpos("gripper0_grip_site")),
                          "bowl": self._body("akita_black_bowl_1"), "plate": self._body("plate_1")})
        self.states.append(np.array(state))
        move, grip = self.script[step]
        return PolicyReply(action=np.array([*move, 0, 0, 0, grip]), adapter_id="script", adapter_version="1")

    def close(self):
        pass


def _near(got, expected):
    np.testing.assert_allclose(got, expected, atol=2e-5)  # events are rounded to 0.01 mm


@pytest.mark.slow
def test_events_match_the_simulator_state_and_reach_the_mcap(env, tmp_path):
    task = env.task
    path = tmp_path / "ep.mcap"
    info = EpisodeInfo(suite=task.suite, task_index=task.index, task_name=task.name,
                       instruction=task.language, adapter_id="script", init_index=41)
    policy = ScriptedPolicy(env, SCRIPT)
    report = run_episode(env, policy, 41, len(SCRIPT), EpisodeRecorder(path, info, scene=env))
    assert report.status == "policy_failure" and report.steps == len(SCRIPT)
    ev, seen = report.events, policy.seen
    assert ev["predicate"] == ["on", "akita_black_bowl_1", "plate_1"] and ev["kind"] == "place"
    assert (ev["target"], ev["destination"]) == ("akita_black_bowl_1", "plate_1")
    _near(ev["target_start"], seen[0]["bowl"])
    _near(ev["destination_start"], seen[0]["plate"])
    assert ev["grasp"]["step"] == 3 and ev["release"]["step"] == 6
    _near(ev["grasp"]["hand"], seen[3]["hand"])
    _near(ev["grasp"]["target"], seen[3]["bowl"])
    _near(ev["release"]["hand"], seen[6]["hand"])
    _near(ev["release"]["destination"], seen[6]["plate"])
    assert np.linalg.norm(np.subtract(seen[6]["hand"], seen[0]["hand"])) > 0.02  # the hand moved

    # the tracker only reads: replaying the actions without it gives the policy the same states
    env.reset(41)
    replayed = [env.low_dim()]
    for move, grip in SCRIPT[:-1]:
        env.step(np.array([*move, 0, 0, 0, grip]))
        replayed.append(env.low_dim())
    for got, ld in zip(policy.states, replayed):
        np.testing.assert_array_equal(got, np.concatenate([ld["joint_states"], ld["gripper_states"]]).astype(np.float32))

    # the same events on /episode/events, one message, before the result; inspect reads them
    with open(path, "rb") as f:
        messages = [(c.topic, s.name, json.loads(m.data)) for s, c, m in make_reader(f).iter_messages(
            topics=[EVENTS_TOPIC, "/episode/result"], log_time_order=True)]
    assert [(t, name) for t, name, _ in messages] == [(EVENTS_TOPIC, "tail.EpisodeEvents"),
                                                      ("/episode/result", "tail.EpisodeResult")]
    assert messages[0][2] == ev
    inspected = inspect_mcap(path)
    assert inspected.valid, inspected.errors
    assert inspected.events == ev and inspected.schema_validated
    assert "grasp at step 3" in "\n".join(format_events(ev))

    # a gripper that never closes: both events null, in the report and the summary row
    report = run_episode(env, ScriptedPolicy(env, SCRIPT[:3]), 41, 3)
    assert report.events["grasp"] is None and report.events["release"] is None
    assert report.to_dict()["events"]["target_start"] == ev["target_start"]  # same init state


@pytest.mark.slow
def test_expert_events_are_its_first_close_and_open_in_its_own_record():
    """The follow command's expert run: its events equal the steps where the expert's
    actions first close and then open the gripper, and the hand there is the expert's own
    recorded ee position (read from the simulator before each action)."""
    from sim_client.env import TaskEnv
    from sim_client.expert.scripted import ScriptedExpert
    from sim_client.follow import expert_episodes
    from sim_client.suites import get_suite

    suite = get_suite("spatial")
    (row,) = expert_episodes([{"suite": "spatial", "task_index": 0, "init_index": 42, "status": "success"}])
    ev = row["events"]
    env = TaskEnv(suite.tasks[0], cameras=False)
    try:
        ep = ScriptedExpert(suite.tasks[0], seed=0).run(env, 42, suite.max_steps)  # untracked: same actions
        assert row["success"] == ep.success and row["steps"] == ep.steps
        grip = ep.actions[:, -1]
        close = int(np.argmax(grip > 0))
        release = close + int(np.argmax(grip[close:] <= 0))
        assert grip[close] > 0 and ev["grasp"]["step"] == close and ev["release"]["step"] == release
        _near(ev["grasp"]["hand"], ep.low_dim["ee_states"][close, :3])
        _near(ev["release"]["hand"], ep.low_dim["ee_states"][release, :3])
        env.reset(42)
        sim = env.sim
        bowl = sim.model.body_name2id(env.libero_env.objects_dict["akita_black_bowl_1"].root_body)
        plate = sim.model.body_name2id(env.libero_env.objects_dict["plate_1"].root_body)
        _near(ev["target_start"], sim.data.body_xpos[bowl])
        env.set_sim_state(ep.sim_states[release])
        _near(ev["release"]["destination"], sim.data.body_xpos[plate])
    finally:
        env.close()


def test_events_message_is_schema_checked_and_optional(tmp_path):
    info = EpisodeInfo(suite="spatial", task_index=0, task_name="t", instruction="i", adapter_id="a")
    path = tmp_path / "no_events.mcap"
    with EpisodeRecorder(path, info) as rec:  # older files, and episodes with nothing to track
        rec.log_step(0, np.zeros((2, 8, 8, 3), np.uint8), np.zeros(9), np.zeros(7),
                     {"backend": "local", "client_latency_ms": 1.0, "adapter_id": "a", "adapter_version": "1"})
        rec.finish({"success": False, "steps": 1, "status": "policy_failure", "failure_reason": "x"})
    report = inspect_mcap(path)
    assert report.valid, report.errors
    assert report.events is None
    path = tmp_path / "bad_events.mcap"
    with EpisodeRecorder(path, info) as rec:
        rec.log_step(0, np.zeros((2, 8, 8, 3), np.uint8), np.zeros(9), np.zeros(7),
                     {"backend": "local", "client_latency_ms": 1.0, "adapter_id": "a", "adapter_version": "1"})
        rec.log_events({"predicate": ["on", "a", "b"], "kind": "place", "target": "a", "destination": "b",
                        "target_start": [0, 0], "destination_start": None, "grasp": None, "release": None})
        rec.finish({"success": False, "steps": 1, "status": "policy_failure", "failure_reason": "x"})
    assert any(e.startswith(f"{EVENTS_TOPIC} message 0: violates tail.EpisodeEvents") for e in inspect_mcap(path).errors)
