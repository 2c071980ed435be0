"""tail-sim run without a simulator or server: the default retries against a restarting
server, and the progress a worker reports inside an episode."""
from __future__ import annotations

import numpy as np


def test_default_retries_outlast_a_server_restart(monkeypatch):
    """A restart (~5 s to start + loading the base) takes ~12 s on 2 cores: the default tries
    of one step must still be waiting when it is back."""
    from sim_client.run_pool import RunConfig
    from tail_client import client as tc

    clock = {"now": 0.0}
    monkeypatch.setattr(tc.time, "sleep", lambda s: clock.__setitem__("now", clock["now"] + s))

    class Restarting:  # answers no_replica until the new server is up, 12 s later
        def act(self, request):
            if clock["now"] < 12.0:
                raise tc.PolicyError("no_replica", "nobody answered")
            return "action"

    session = tc.PolicySession(Restarting(), "spatial")  # no Zenoh session: only the retry loop runs
    monkeypatch.setattr(session.log, "warning", lambda *a, **k: None)
    reply, tries = session._send_with_retries(type("Request", (), {"step": 3, "adapter_id": "spatial"})())
    assert reply == "action" and tries > 5
    assert tc.RetryConfig().total_wait_s() >= 15.0 and RunConfig(suite="s", adapter="a").retries == \
        tc.RetryConfig().attempts
    assert f"(default {tc.RetryConfig().attempts}: 15.75 s of waits, longer than a tail-serve restart" \
        in _run_help("--retries")  # --help says what the default outlasts


def _run_help(option: str) -> str:
    """The help text of one `tail-sim run` option, as written (not wrapped to a terminal)."""
    from sim_client import cli

    sub = next(a for a in cli.build_parser()._actions if isinstance(getattr(a, "choices", None), dict))
    return next(a.help for a in sub.choices["run"]._actions if option in a.option_strings)


def test_progress_inside_an_episode_is_rate_limited_and_said_per_worker(capsys):
    from sim_client.run_pool import EpisodeJob, StepReporter, _EpisodeProgress

    clock, sent = {"now": 100.0}, []
    job = EpisodeJob(task_index=1, episode=0, init_index=42, mcap_path=None, session_id="s")
    report = StepReporter(sent.append, job, 220, every_s=10.0, clock=lambda: clock["now"])
    for step in range(1, 101):  # 100 steps at 0.25 s each: 25 s, so two reports
        clock["now"] += 0.25
        report(step)
    assert [(m["step"], m["seconds"]) for m in sent] == [(40, 10.0), (80, 20.0)]
    assert all(m["type"] == "step" and m["max_steps"] == 220 for m in sent)
    bar = _EpisodeProgress(4, "spatial/spatial")  # stderr is captured: not a terminal, so a line
    bar.step(0, job, sent[0])
    bar.close()
    assert "tail-sim: worker 0: task 1 init 42: step 40/220, 10 s" in capsys.readouterr().err


def test_run_episode_reports_each_step_to_on_step():
    from types import SimpleNamespace

    from sim_client.episode import PolicyReply, run_episode

    obs = SimpleNamespace(images=np.zeros((2, 8, 8, 3), np.uint8), state=np.zeros(9))

    class Env:  # no libero_env: no episode events
        task = SimpleNamespace(suite="spatial", index=0, language="x")
        reset = staticmethod(lambda init: obs)
        step = staticmethod(lambda action: (obs, False))

    class Policy:
        backend, adapter_id = "local", "a"
        start_episode = staticmethod(lambda session, instruction: None)
        act = staticmethod(lambda step, images, state: PolicyReply(np.zeros(7), "a", None))

    seen = []
    report = run_episode(Env(), Policy(), 40, 5, on_step=seen.append)
    assert seen == [1, 2, 3, 4, 5] and report.status == "policy_failure"
