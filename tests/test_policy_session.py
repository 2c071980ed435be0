"""tail_client.client.PolicySession against a fake server (no Zenoh): the adapter fallback,
the session replayed on a server that forgot it, versions, and which errors end a step."""
from __future__ import annotations

import numpy as np
import pytest

from tail_client import client as tc
from tail_client.protocol import ActReply


class FakeServer:
    """Answers like tail-serve: a step must follow its session's last one unless it resets;
    `served` maps the adapter ids it serves to their versions; `forget()` is a restart."""

    def __init__(self, served: dict[str, int], context: int = 3):
        self.served, self.context = served, context
        self.sessions: dict[str, int] = {}
        self.sent: list[tuple[str, int, bool]] = []   # (adapter id, step, reset) of every request
        self.failures: list[str] = []                 # error codes to answer the next requests with

    def wait_for_replicas(self, count, timeout_s):
        return ["r0"]

    def health(self):
        return {"context": self.context}

    def forget(self):
        self.sessions.clear()

    def act(self, request):
        self.sent.append((request.adapter_id, request.step, request.reset))
        if self.failures:
            raise tc.PolicyError(self.failures.pop(0), "as told")
        if request.adapter_id not in self.served:
            raise tc.PolicyError("unknown_adapter", f"no adapter {request.adapter_id!r}")
        if not request.reset and self.sessions.get(request.session_id) != request.step - 1:
            raise tc.PolicyError("bad_step", f"step {request.step} does not follow")
        self.sessions[request.session_id] = request.step
        return ActReply(np.full(7, request.step, np.float32), request.adapter_id,
                        self.served[request.adapter_id], request.session_id, request.step)


def _session(server: FakeServer, monkeypatch, **kwargs) -> tc.PolicySession:
    monkeypatch.setattr(tc.time, "sleep", lambda s: None)
    session = tc.PolicySession(server, "spatial", **kwargs)
    session.wait_for_server()
    session.start_episode("ep", "put the bowl on the plate")
    return session


def _step(session: tc.PolicySession, step: int) -> tc.SessionReply:
    return session.act(step, np.zeros((2, 8, 8, 3), np.uint8), np.zeros(9, np.float32))


def test_the_fallback_answers_until_the_adapter_is_served_then_versions_are_watched(monkeypatch):
    server = FakeServer({"base": 1})
    session = _session(server, monkeypatch, fallback_id="base")
    assert [_step(session, s).reply.adapter_id for s in (0, 1)] == ["base", "base"]
    server.served["spatial"] = 1               # the adapter's file lands
    answer = _step(session, 2)
    assert (answer.reply.adapter_id, answer.version, answer.expected_version) == ("spatial", "1", "1")
    server.served["spatial"] = 2               # hot swap
    assert _step(session, 3).version == "2" and session.version_mismatches == 1
    assert server.sent[:4] == [("spatial", 0, True), ("base", 0, True), ("spatial", 1, False), ("base", 1, False)]
    with pytest.raises(tc.AdapterUnavailable):  # no fallback: the refusal ends the step
        _step(_session(FakeServer({"base": 1}), monkeypatch), 0)


def test_a_server_that_forgot_the_session_gets_the_frames_behind_the_step_again(monkeypatch):
    server = FakeServer({"spatial": 1}, context=3)
    session = _session(server, monkeypatch)
    for step in range(4):
        _step(session, step)
    server.forget()
    server.sent.clear()
    assert _step(session, 4).retries == 1
    # refused, then the context's last 2 frames (the first one resets), then the step again
    assert server.sent == [("spatial", 4, False), ("spatial", 2, True), ("spatial", 3, False), ("spatial", 4, False)]


def test_retries_run_out_into_server_gone_and_other_errors_are_rejections(monkeypatch):
    server = FakeServer({"spatial": 1})
    session = _session(server, monkeypatch, retry=tc.RetryConfig(attempts=3))
    server.failures = ["timeout", "overloaded"]
    assert _step(session, 0).retries == 2
    server.failures = ["timeout"] * 3
    with pytest.raises(tc.ServerGone, match="after 3 tries"):
        _step(session, 1)
    server.failures = ["bad_request"]
    with pytest.raises(tc.ServerRejected, match="bad_request"):
        _step(session, 1)
    nobody = FakeServer({})
    nobody.wait_for_replicas = _no_replica
    with pytest.raises(tc.ServerAbsent, match="replicas alive"):
        tc.PolicySession(nobody, "spatial").wait_for_server()


def _no_replica(count, timeout_s):
    raise tc.PolicyError("timeout", "0 of 1 tail-serve replicas alive")


def test_a_step_whose_adapter_is_still_loading_is_asked_again_after_the_servers_retry_after(monkeypatch):
    server = FakeServer({"spatial": 1})
    slept: list[float] = []
    session = _session(server, monkeypatch)
    monkeypatch.setattr(tc.time, "sleep", slept.append)
    loading = tc.PolicyError("adapter_loading", "adapter 'spatial' did not load within 4000 ms", retry_after_s=0.12)
    failures = [loading, tc.PolicyError("timeout", "no reply")]
    act = server.act
    server.act = lambda request: (_ for _ in ()).throw(failures.pop(0)) if failures else act(request)
    assert _step(session, 0).retries == 2
    assert slept == [0.12, 0.25]              # the server's word first, then the usual backoff
