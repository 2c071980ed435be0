"""tail-demos generation: splits, init states, resume, reports (fast doubles), then the real
LIBERO path end to end (slow): expert -> replay-render -> hdf5 -> inspect -> replay."""
import json
import os
from dataclasses import asdict
from types import SimpleNamespace

import numpy as np
import pytest

from sim_client.demos import generate as demos
from sim_client.demos.generate import GenerateConfig, TaskJob, attempt_plan, generate, run_task, task_file
from sim_client.demos.report import write_reports
from sim_client.hdf5_io import read_demo, tmp_path as tmp_file_of
from sim_client.demos.summary import summarise

FAIL_INITS = {3, 17}  # the fake expert fails the first time it meets these init states


class FakeEnv:
    """Stands in for TaskEnv: state [init, t, sum of a[0], 0]; the goal holds once t reaches
    5 + init % 4; frames encode the state they show, so replay rendering can be checked."""

    def __init__(self, spec, cameras, fast_render=False):
        self.cameras, self.state, self.closed = cameras, np.zeros(4), False

    def reset(self, init_index):
        self.state = np.array([init_index, 0.0, 0.0, 0.0])

    def reset_start(self, start):
        self.reset(start.init_index if start.placement_seed is None else 1000 + start.placement_seed % 1000)

    def step(self, action):
        self.state[1] += 1
        self.state[2] += float(action[0])
        return None, bool(self.state[1] >= 5 + int(self.state[0]) % 4)

    def low_dim(self):
        return {"joint_states": np.full(7, self.state[1]), "gripper_states": np.zeros(2),
                "ee_states": np.full(6, self.state[2])}

    def get_sim_state(self):
        return self.state.copy()

    def set_sim_state(self, flat):
        self.state = np.asarray(flat, dtype=np.float64).copy()

    def render_views(self):
        assert self.cameras, "rendering needs a camera env"
        value = int(self.state[0] * 10 + self.state[1]) % 256
        return np.full((2, 8, 8, 3), value, dtype=np.uint8)

    def close(self):
        self.closed = True


class FakeExpert:
    """Steps the fake env with small noisy actions until the goal holds."""

    failed: set = set()
    drop_last_action = False  # a buggy recorder: the stored actions miss the final one

    def __init__(self, spec, seed):
        self.rng = np.random.default_rng(seed)

    def run(self, env, start, max_steps):
        assert not env.cameras, "the expert must run without cameras"
        init_index = start.init_index
        if init_index in FAIL_INITS and init_index not in FakeExpert.failed:
            FakeExpert.failed.add(init_index)
            return SimpleNamespace(success=False, steps=3, reason="dropped the bowl")
        env.reset_start(start)
        states, actions, low, success = [], [], [], False
        while not success:
            states.append(env.get_sim_state())
            low.append(env.low_dim())
            actions.append(np.r_[self.rng.normal(0, 0.1), np.zeros(6)].astype(np.float32))
            _, success = env.step(actions[-1])
        if self.drop_last_action:
            actions = actions[:-1]
        steps = len(states)
        flags = np.zeros(steps)
        flags[-1] = 1
        low_dim = {k: np.stack([x[k] for x in low]) for k in low[0]}
        return SimpleNamespace(success=True, steps=steps, reason="", sim_states=np.stack(states),
                               low_dim=low_dim, actions=np.stack(actions), rewards=flags, dones=flags)


def fake_spec(suite, index):
    spec = SimpleNamespace(suite=suite, index=index, name=f"task{index}", language=f"do task {index}",
                           bddl_file="/nonexistent.bddl", libero_suite="libero_spatial", libero_index=index)
    return spec, 100


def fake_names(suite):
    return [f"task{i}" for i in range(3)]


class InlineRunner:
    """Runs jobs in this process with the doubles; records which jobs it was given."""

    def __init__(self):
        self.ran = []

    def __call__(self, jobs, on_event):
        results = []
        for j in jobs:
            self.ran.append((j.suite, j.task_index))
            results.append(run_task(j, lambda e, j=j: on_event(j, e), make_env=FakeEnv,
                                    make_expert=FakeExpert, task_spec=fake_spec))
            on_event(j, {"event": "result", "result": asdict(results[-1])})  # as a worker does
        return results


@pytest.fixture(autouse=True)
def _reset_fake_expert():
    FakeExpert.failed = set()


def test_attempt_plan_uses_only_training_init_states():
    job = TaskJob(suite="spatial", task_index=0, demos=50, valid=10, out="x", max_attempts=150)
    plan = list(attempt_plan(job))
    assert len(plan) == 150
    assert {st.init_index for st, _ in plan} == set(range(40))
    assert [st.init_index for st, _ in plan[:40]] == list(range(40))
    assert len({s for _, s in plan}) == 150  # every attempt has its own expert seed
    other = list(attempt_plan(TaskJob(suite="spatial", task_index=1, demos=50, valid=10, out="x",
                                      max_attempts=150)))
    assert {s for _, s in plan}.isdisjoint({s for _, s in other})


def test_fifty_demos_split_40_10_from_train_init_states(tmp_path):
    cfg = GenerateConfig(suites=["spatial"], tasks=[1], demos=50, out=tmp_path)
    results = generate(cfg, task_names=fake_names, runner=InlineRunner(), progress=False)
    (r,) = results
    assert (r.attempts, r.successes, r.demos, r.train, r.valid, r.status) == (52, 50, 50, 40, 10, "done")
    assert r.failures == {"dropped the bowl": 2}
    assert r.success_rate == pytest.approx(50 / 52)
    assert max(r.init_indices) < 40 and 3 not in r.init_indices[:38]
    path = task_file(tmp_path, "spatial", "task1")
    s = summarise(path)
    assert s.problems == [] and s.masks == {"train": 40, "valid": 10}
    assert s.tail["report"]["successes"] == 50 and s.tail["init_indices"] == r.init_indices
    # Every frame shows the simulator state recorded for that step (replay rendering).
    demo = read_demo(path, 7)
    expected = (demo.states[:, 0] * 10 + demo.states[:, 1]).astype(int) % 256
    np.testing.assert_array_equal(demo.obs["agentview_rgb"][:, 0, 0, 0], expected)
    assert demo.split == "train" and read_demo(path, 45).split == "valid"


def test_resume_skips_finished_and_replaces_leftover_tmp(tmp_path):
    cfg = GenerateConfig(suites=["spatial"], tasks=[0, 1], demos=3, out=tmp_path)
    first = InlineRunner()
    generate(cfg, task_names=fake_names, runner=first, progress=False)
    done0 = task_file(tmp_path, "spatial", "task0")
    stamp = os.stat(done0).st_mtime_ns
    # A killed run left task 2 half written.
    leftover = tmp_file_of(task_file(tmp_path, "spatial", "task2"))
    leftover.write_bytes(b"garbage from a killed worker")
    cfg = GenerateConfig(suites=["spatial"], tasks=None, demos=3, out=tmp_path)
    second, updates = InlineRunner(), []
    results = generate(cfg, task_names=fake_names, runner=second, progress=False,
                       on_update=lambda rs: updates.append([(r.index, r.status) for r in rs]))
    assert second.ran == [("spatial", 2)]
    assert updates == [[(0, "skipped"), (1, "skipped"), (2, "done")]]
    assert [r.status for r in results] == ["skipped", "skipped", "done"]
    assert results[0].successes == 3 and results[0].task == "task0"
    assert os.stat(done0).st_mtime_ns == stamp
    assert not leftover.exists() and summarise(task_file(tmp_path, "spatial", "task2")).num_demos == 3
    forced = InlineRunner()
    generate(GenerateConfig(suites=["spatial"], tasks=[0], demos=3, out=tmp_path, force=True),
             task_names=fake_names, runner=forced, progress=False)
    assert forced.ran == [("spatial", 0)]


def test_killed_task_resumes_from_saved_attempts_and_parts(tmp_path):
    """Kill once in the expert phase and once while rendering; the third run redoes nothing
    that was saved and writes the same file as an uninterrupted run."""
    calls = {"expert": 0, "render": 0}
    limits = {"expert": 3, "render": 5 + 6 + 2}  # 3 attempts; then 2 whole demos + a bit

    class CountingExpert(FakeExpert):
        def run(self, env, start, max_steps):
            calls["expert"] += 1
            if calls["expert"] > limits["expert"]:
                raise KeyboardInterrupt  # like a kill: not caught as a failed attempt
            return super().run(env, start, max_steps)

    class CountingEnv(FakeEnv):
        def render_views(self):
            calls["render"] += 1
            if calls["render"] > limits["render"]:
                raise KeyboardInterrupt
            return super().render_views()

    job = TaskJob(suite="spatial", task_index=0, demos=4, valid=1, out=str(tmp_path / "a"), max_attempts=12)
    run = lambda: run_task(job, lambda e: None, make_env=CountingEnv, make_expert=CountingExpert,
                           task_spec=fake_spec)
    with pytest.raises(KeyboardInterrupt):
        run()  # dies at the 4th attempt
    limits["expert"] = 99
    with pytest.raises(KeyboardInterrupt):
        run()  # finishes the attempts, dies while rendering the third demo
    work = tmp_path / "a" / "spatial" / ".work" / "task0"
    assert sorted(p.name for p in work.glob("part_*.hdf5")) == ["part_000.hdf5", "part_001.hdf5"]
    with open(work / "attempts.jsonl", "a") as f:
        f.write('{"attempt": 5, "init')  # a line torn by the kill
    calls.update(expert=0, render=0)
    limits["render"] = 99
    r = run()
    assert calls == {"expert": 0, "render": 7 + 5}  # only the two missing demos are rendered
    assert (r.status, r.attempts, r.successes, r.init_indices) == ("done", 5, 4, [0, 1, 2, 4])
    assert r.failures == {"dropped the bowl": 1} and not work.exists()
    FakeExpert.failed = set()
    whole = run_task(TaskJob(suite="spatial", task_index=0, demos=4, valid=1, out=str(tmp_path / "b"),
                             max_attempts=12), lambda e: None, make_env=FakeEnv, make_expert=FakeExpert,
                     task_spec=fake_spec)
    for i in range(4):
        a, b = read_demo(r.file, i), read_demo(whole.file, i)
        np.testing.assert_array_equal(a.actions, b.actions)
        np.testing.assert_array_equal(a.obs["agentview_rgb"], b.obs["agentview_rgb"])
        assert a.split == b.split == ("train" if i < 3 else "valid")
    assert summarise(r.file).problems == []


def test_no_images_reports_success_rate_and_writes_no_hdf5(tmp_path):
    cfg = GenerateConfig(suites=["spatial"], tasks=[0], demos=20, out=tmp_path, images=False)
    (r,) = generate(cfg, task_names=fake_names, runner=InlineRunner(), progress=False)
    assert (r.attempts, r.successes, r.mode, r.demos) == (20, 18, "no-images", 0)
    assert not list(tmp_path.rglob("*.hdf5"))
    again = InlineRunner()
    (r2,) = generate(cfg, task_names=fake_names, runner=again, progress=False)
    assert again.ran == [] and r2.status == "skipped" and r2.successes == 18
    json_path, md_path = write_reports(tmp_path, [r2], "tail-demos generate --no-images")
    doc = json.loads(json_path.read_text())
    assert doc["tasks"][0]["attempts"] == 20 and doc["totals"]["tasks_at_target"] == 1
    assert "| spatial | 0 | task0 | 20 | 18 | 90% |" in md_path.read_text()


def test_task_with_no_success_is_failed_and_has_no_file(tmp_path):
    class NeverExpert(FakeExpert):
        def run(self, env, start, max_steps):
            return SimpleNamespace(success=False, steps=100, reason="timeout")

    job = TaskJob(suite="spatial", task_index=0, demos=2, valid=0, out=str(tmp_path), max_attempts=6)
    r = run_task(job, lambda e: None, make_env=FakeEnv, make_expert=NeverExpert, task_spec=fake_spec)
    assert (r.status, r.attempts, r.failures) == ("failed", 6, {"timeout": 6})
    assert not task_file(tmp_path, "spatial", "task0").exists()


def test_expert_exception_counts_as_failed_attempt(tmp_path):
    class FlakyExpert(FakeExpert):
        def run(self, env, start, max_steps):
            if start.init_index == 1:
                raise RuntimeError("no grasp found for the bowl")
            return super().run(env, start, max_steps)

    job = TaskJob(suite="spatial", task_index=0, demos=3, valid=0, out=str(tmp_path), max_attempts=9)
    r = run_task(job, lambda e: None, make_env=FakeEnv, make_expert=FlakyExpert, task_spec=fake_spec)
    assert (r.status, r.attempts, r.successes, r.init_indices) == ("done", 5, 3, [0, 2, 4])
    assert r.failures == {"expert raised RuntimeError: no grasp found for the bowl": 1, "dropped the bowl": 1}


def test_episode_whose_actions_do_not_replay_is_dropped(tmp_path):
    class BuggyRecorder(FakeExpert):
        drop_last_action = True

    job = TaskJob(suite="spatial", task_index=0, demos=2, valid=0, out=str(tmp_path), max_attempts=3)
    r = run_task(job, lambda e: None, make_env=FakeEnv, make_expert=BuggyRecorder, task_spec=fake_spec)
    assert (r.status, r.successes, r.attempts) == ("failed", 0, 3)
    assert r.failures == {"replaying the recorded actions did not reach the goal": 3}


def test_bad_arguments_exit_with_one_line(tmp_path, capsys):
    from sim_client.demos import cli as demos_cli

    for argv in (["generate", "--suite", "nope", "--out-dir", str(tmp_path)],
                 ["generate", "--suite", "spatial", "--tasks", "9", "--out-dir", str(tmp_path)],
                 ["generate", "--suite", "spatial", "--demos", "0", "--out-dir", str(tmp_path)]):
        assert demos_cli.main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("tail-demos: ") and len(err.splitlines()) == 1, err


def test_worker_process_failure_is_reported(tmp_path):
    """Spawned workers (two at a time) that cannot run their jobs come back as failed
    tasks with their reasons, not as a hang."""
    jobs = [TaskJob(suite=name, task_index=0, demos=1, valid=0, out=str(tmp_path), max_attempts=1)
            for name in ("no_such_suite", "other_missing_suite", "third_missing_suite")]
    events = []
    pool = demos.TaskPool(2, tmp_path / "logs", lambda j, e: events.append((j.suite, e["event"])))
    results = pool.run(jobs)
    assert sorted(r.suite for r in results) == sorted(j.suite for j in jobs)
    for r in results:
        assert r.status == "failed" and r.suite in r.error
    assert sorted(events) == sorted((j.suite, "error") for j in jobs)
    assert sorted(p.name for p in (tmp_path / "logs").iterdir()) == [
        "no_such_suite_00.log", "other_missing_suite_00.log", "third_missing_suite_00.log"]


@pytest.mark.slow
def test_real_libero_generate_inspect_replay(tmp_path, capsys):
    """Real path: ScriptedExpert without cameras on spatial task 0, replay-rendered into an
    hdf5 by a spawned worker, read back by inspect, its actions replayed to success."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    from sim_client.demos import cli as demos_cli
    from sim_client.suites import get_task

    out = tmp_path / "demos"
    # --fast-render keeps this test short (simplified meshes, ~7x cheaper frames); without
    # sim_client.render.fast_render the CLI falls back to the stock renderer.
    argv = ["generate", "--suite", "spatial", "--tasks", "0", "--demos", "2", "--valid", "1",
            "--fast-render", "--out-dir", str(out), "--json"]
    assert demos_cli.main(argv) == 0
    (row,) = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["tasks"]
    assert (row["suite"], row["index"], row["status"], row["successes"]) == ("spatial", 0, "done", 2)
    assert row["attempts"] >= 2 and row["mean_length"] > 0 and row["seconds"] > 0
    assert max(row["init_indices"]) < 40
    path = task_file(out, "spatial", get_task("spatial", 0).name)
    assert (out / "report.json").exists() and "| spatial | 0 |" in (out / "report.md").read_text()

    assert demos_cli.main(["inspect", str(path), "--json"]) == 0
    s = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert s["problems"] == [] and s["num_demos"] == 2 and s["masks"] == {"train": 1, "valid": 1}
    assert s["language"] == get_task("spatial", 0).language
    assert s["obs"]["agentview_rgb"] == {"shape": [128, 128, 3], "dtype": "uint8"}
    assert s["obs"]["joint_states"]["shape"] == [7] and s["obs"]["ee_states"]["shape"] == [6]
    demo = read_demo(path, 0)
    assert demo.length > 10 and demo.split == "train"
    for key in ("agentview_rgb", "eye_in_hand_rgb"):  # real pictures that change over time
        frames = demo.obs[key].astype(np.float32)
        assert frames.std() > 10 and np.abs(frames[-1] - frames[0]).mean() > 1

    assert demos_cli.main(["replay", str(path), "--demo", "1", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rep["success"] and rep["first_success_step"] <= rep["steps"]
    assert rep["init_state_max_abs_diff"] < 1e-9 and rep["state_max_abs_diff"] < 1e-6

    # A re-run finds the finished file and skips the task.
    assert demos_cli.main(argv) == 0
    (again,) = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["tasks"]
    assert again["status"] == "skipped" and again["successes"] == 2


def test_report_keeps_earlier_runs_tasks(tmp_path):
    """A second invocation into the same folder adds its tasks to the report; it loses none."""
    cfg = GenerateConfig(suites=["spatial"], tasks=[0], demos=20, out=tmp_path, images=False)
    (r0,) = generate(cfg, task_names=fake_names, runner=InlineRunner(), progress=False)
    write_reports(tmp_path, [r0], "tail-demos generate --tasks 0 --no-images")
    cfg = GenerateConfig(suites=["spatial"], tasks=[1], demos=20, out=tmp_path, images=False)
    (r1,) = generate(cfg, task_names=fake_names, runner=InlineRunner(), progress=False)
    json_path, md_path = write_reports(tmp_path, [r1], "tail-demos generate --tasks 1 --no-images")
    doc = json.loads(json_path.read_text())
    assert [t["index"] for t in doc["tasks"]] == [0, 1] and doc["totals"]["attempts"] == 40
    assert doc["commands"] == ["tail-demos generate --tasks 0 --no-images", "tail-demos generate --tasks 1 --no-images"]
    md = md_path.read_text()
    assert "| spatial | 0 | task0 |" in md and "| spatial | 1 | task1 |" in md and "--tasks 0" in md
    # a re-run of task 1 replaces its row instead of adding a second one
    write_reports(tmp_path, [r1], "tail-demos generate --tasks 1 --no-images")
    assert [t["index"] for t in json.loads(json_path.read_text())["tasks"]] == [0, 1]


def test_finished_file_with_fewer_demos_is_kept_and_named(tmp_path, capsys):
    """Asking for more demos than a finished file holds keeps the file (never replaced
    behind the user's back) and says so in one line."""
    generate(GenerateConfig(suites=["spatial"], tasks=[0], demos=3, out=tmp_path), task_names=fake_names,
             runner=InlineRunner(), progress=False)
    path = task_file(tmp_path, "spatial", "task0")
    stamp = os.stat(path).st_mtime_ns
    again = InlineRunner()
    (r,) = generate(GenerateConfig(suites=["spatial"], tasks=[0], demos=5, out=tmp_path), task_names=fake_names,
                    runner=again, progress=False)
    assert again.ran == [] and r.status == "skipped" and r.demos == 3
    assert os.stat(path).st_mtime_ns == stamp
    assert "finished with 3 demos, fewer than the 5 asked" in capsys.readouterr().err


def test_progress_shows_the_env_build_and_the_first_attempt_before_any_result(tmp_path, capsys):
    cfg = GenerateConfig(suites=["spatial"], tasks=[0], demos=2, out=tmp_path)
    generate(cfg, task_names=fake_names, runner=InlineRunner(), progress=True)
    lines = [x for x in capsys.readouterr().err.splitlines() if x.startswith("tail-demos: ")]
    assert lines[0] == "tail-demos: 1 task(s) to run, 1 at a time; each starts by building its LIBERO env"
    assert lines[1] == "tail-demos: spatial 00 task0: building its LIBERO env (camera-less, for the expert)"
    assert lines[2].startswith("tail-demos: spatial 00 task0: env built in ") and \
        lines[2].endswith("s; expert attempt 1 of up to 6 started")
    assert lines[3] == "tail-demos: spatial 00 task0: building its LIBERO env (cameras, to render)"
    assert "succeeded" in lines[4]  # the task's result comes after


def test_few_demos_say_that_none_is_kept_for_validation(tmp_path, monkeypatch, capsys):
    from sim_client.demos import cli as demos_cli

    monkeypatch.setattr(demos, "generate", lambda cfg, on_update=None: [])  # no workers: the note comes first
    args = ["generate", "--suite", "spatial", "--tasks", "0", "--out-dir", str(tmp_path)]
    assert demos_cli.main([*args, "--demos", "2"]) == 0
    notes = [x for x in capsys.readouterr().err.splitlines() if "validation" in x]
    assert notes == ["tail-demos: --demos 2 keeps no validation demos (--valid defaults to demos // 5 = 0); "
                     "pass --valid 1 or more for tail-train's validation figures"]
    assert demos_cli.main([*args, "--demos", "2", "--valid", "0"]) == 0  # asked for: no note
    assert demos_cli.main([*args, "--demos", "5"]) == 0
    assert "validation" not in capsys.readouterr().err


def test_progress_says_how_long_the_rest_will_take(monkeypatch):
    """The status line's time left comes from this run's own pace; a resumed run's saved demos
    (reported at once) do not make it look faster."""
    from sim_client.demos import generate as gen

    clock = [1000.0]
    monkeypatch.setattr(gen.time, "monotonic", lambda: clock[0])
    job = TaskJob(suite="spatial", task_index=0, demos=10, valid=2, out="x", max_attempts=30)
    p = gen.DemoProgress([job], images=True, enabled=False)
    for _ in range(4):  # resumed: no time passed, no pace yet
        p(job, {"event": "attempt", "success": True, "resumed": True})
    assert "left" not in p.status_line()
    for _ in range(4):  # 4 new demos kept, 60 s each
        clock[0] += 60
        p(job, {"event": "attempt", "success": True})
    # 8 of 10 kept, 0 of 10 rendered: 12 demo-steps left at 4 minutes per 4 fresh ones
    assert p.status_line().endswith("about 12 min left")
