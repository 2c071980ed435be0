"""One LIBERO episode against a policy, with two back ends.

RemotePolicy asks `tail-serve` over Zenoh through tail_client.client's PolicySession
(retries, session replay, fallback adapter); LocalPolicy runs a TAILPolicy (+ optional
adapter) in-process, the way the trainer's evaluation does, keeping the same 8-step context
window the server keeps and acting with the mean of the most probable GMM mode.

Outcomes (EpisodeReport.status), so a broken server is never counted as a bad policy:
  success         the BDDL goal held within the step limit
  policy_failure  the step limit was reached without success
  server_gone     the server stopped answering and retries with backoff ran out
  server_error    the server answered with an error (unknown adapter, bad request, ...)
  interrupted     Ctrl-C
  error           anything else (the reason says what)
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field
from typing import Any, Callable, Protocol

import numpy as np

from toolbox.percentile import p50_p99
from sim_client.events import EventTracker
from sim_client.recording.mcap_log import EpisodeRecorder
from tail_client.client import PolicyClient, PolicySession, RetryConfig, ServerGone, ServerRejected
from tail_client.context import ContextWindow
from tail_client.zenoh_config import client_settings

log = logging.getLogger("tail-sim")
EVALUATED = ("success", "policy_failure")  # every other status means "not a policy result"


class EpisodeInterrupted(KeyboardInterrupt):
    """Ctrl-C during an episode; the file is finished and `.report` says how far it got."""

    def __init__(self, report: "EpisodeReport"):
        super().__init__(report.failure_reason)
        self.report = report


@dataclass
class PolicyReply:
    action: np.ndarray             # float (7,)
    adapter_id: str
    adapter_version: str | None
    server_ms: float | None = None  # None for the local back end
    retries: int = 0
    server: dict[str, Any] = field(default_factory=dict)  # replica, queue/compute ms, batch size
    expected_version: str | None = None  # the version this adapter id was expected to answer with


class Policy(Protocol):
    backend: str
    adapter_id: str

    def start_episode(self, session_id: str, instruction: str) -> None: ...
    def act(self, step: int, images: np.ndarray, state: np.ndarray) -> PolicyReply: ...
    def close(self) -> None: ...


class RemotePolicy:
    """tail-serve over Zenoh: a PolicySession (tail_client.client: retries, session replay,
    fallback, versions) whose answers become PolicyReply. Opens its own Zenoh session:
    create it after spawning workers."""

    backend = "remote"

    def __init__(self, adapter_id: str, namespace: str = "tail", connect: list[str] | None = None,
                 zenoh_config: str | None = None, timeout_s: float = 5.0,
                 retry: RetryConfig | None = None, expected_version: str | None = None,
                 fallback_id: str | None = None):
        self.client = PolicyClient(namespace, client_settings(connect, zenoh_config), timeout_s)
        self.session = PolicySession(self.client, adapter_id, retry, fallback_id, expected_version, log=log)

    @property
    def adapter_id(self) -> str:
        return self.session.adapter_id

    @property
    def expected_version(self) -> str | None:
        return self.session.expected_version

    @property
    def version_mismatches(self) -> int:
        return self.session.version_mismatches

    def wait_for_server(self, timeout_s: float = 10.0) -> list[str]:
        return self.session.wait_for_server(timeout_s)

    def start_episode(self, session_id: str, instruction: str) -> None:
        self.session.start_episode(session_id, instruction)

    def act(self, step: int, images: np.ndarray, state: np.ndarray) -> PolicyReply:
        answer = self.session.act(step, images, state)
        reply = answer.reply
        return PolicyReply(action=np.asarray(reply.action, dtype=np.float64), adapter_id=reply.adapter_id,
                           adapter_version=answer.version, server_ms=round(float(reply.server_ms), 3),
                           retries=answer.retries, expected_version=answer.expected_version,
                           server={"replica_id": reply.replica_id, "queue_ms": round(reply.queue_ms, 3),
                                   "compute_ms": round(reply.compute_ms, 3), "batch_size": reply.batch_size})

    def close(self) -> None:
        self.client.close()


class LocalPolicy:
    """A TAILPolicy in-process. Same rolling window of `cfg.context` fused step tokens as
    tail-serve, deterministic action: the mean of the most probable GMM mode."""

    backend = "local"

    def __init__(self, model: Any, adapter: Any = None, adapter_id: str = "base", device: str = "cpu"):
        import torch

        self.torch = torch
        self.model = model.to(device).eval()
        self.adapter = adapter
        self.adapter_id = adapter_id
        # tail-serve's notion of a version (1 for the first file of an id, +1 per hot swap):
        # an in-process policy holds one set of weights and never swaps them
        self.adapter_version = "1"
        self.device = device
        self.cfg = model.cfg
        self._window = ContextWindow(self.cfg.context)
        self._task = None
        self._task_cache: dict[str, Any] = {}
        self.base_fingerprint = ""

    @classmethod
    def from_files(cls, base_path: str, adapter_path: str | None = None, device: str = "cpu") -> "LocalPolicy":
        """Load base.safetensors (+ an adapter file checked against the base's fingerprint).
        Raises CheckpointError / AdapterFileError with a one-line reason."""
        from policy.checkpoint import load_base

        model, fingerprint = load_base(base_path)
        if adapter_path is None:
            policy = cls(model, None, adapter_id="base", device=device)
        else:
            from adapters.file import adapter_id_of, load_adapter
            from adapters.weights import AdapterWeights

            tensors, _ = load_adapter(adapter_path, base_fingerprint=fingerprint)
            weights = AdapterWeights.from_tensors({k: v.to(device) for k, v in tensors.items()})
            # the file name, as tail-serve names it (the metadata's id may be a copy's origin)
            policy = cls(model, weights, adapter_id=adapter_id_of(adapter_path), device=device)
        policy.base_fingerprint = fingerprint
        return policy

    def start_episode(self, session_id: str, instruction: str) -> None:
        self._window.clear()
        if instruction not in self._task_cache:
            with self.torch.inference_mode():
                ids = self.model.tokenize([instruction]).to(self.device)
                self._task_cache[instruction] = self.model.encode_task(ids, adapter=self.adapter)
        self._task = self._task_cache[instruction]

    def act(self, step: int, images: np.ndarray, state: np.ndarray) -> PolicyReply:
        torch = self.torch
        if self._task is None:
            raise RuntimeError("LocalPolicy.act before start_episode")
        with torch.inference_mode():
            x = torch.from_numpy(np.ascontiguousarray(images)).to(self.device)
            x = x.permute(0, 3, 1, 2).float().div_(255.0)                    # (2, 3, H, W)
            if x.shape[-1] != self.cfg.image_size or x.shape[-2] != self.cfg.image_size:
                x = torch.nn.functional.interpolate(x, size=(self.cfg.image_size,) * 2,
                                                    mode="bilinear", align_corners=False)
            s = torch.as_tensor(np.asarray(state, dtype=np.float32), device=self.device)[None]
            token = self.model.encode_step(x[None], s, self._task, adapter=self.adapter)  # (1, n_embd)
            self._window.push(token)
            tokens = torch.stack(list(self._window), dim=1)                  # (1, T<=context, n_embd)
            action = self.model.act_from(self.model.decode(tokens, adapter=self.adapter))
        return PolicyReply(action=action[0].float().cpu().numpy().astype(np.float64),
                           adapter_id=self.adapter_id, adapter_version=self.adapter_version)

    def close(self) -> None:
        pass


@dataclass
class EpisodeReport:
    suite: str
    task_index: int
    init_index: int
    success: bool
    steps: int
    seconds: float
    status: str
    failure_reason: str = ""
    latency_p50_ms: float | None = None
    latency_p99_ms: float | None = None
    adapter_version: str | None = None
    version_mismatches: int = 0
    retries: int = 0
    answered_by: list[str] = field(default_factory=list)
    mcap_path: str = ""
    latencies_ms: list[float] = field(default_factory=list, repr=False)
    placement_seed: int | None = None  # a sampled object layout (init_index is then -1)
    placement_scale: float | None = None  # its sampler's regions widened this much (1.0: the benchmark's)
    events: dict[str, Any] | None = None  # grasp/release against the goal's objects (sim_client.events)

    def to_dict(self, with_latencies: bool = False) -> dict[str, Any]:
        d = asdict(self)
        if not with_latencies:
            d.pop("latencies_ms")
        return d

    def result_message(self) -> dict[str, Any]:
        """The /episode/result message."""
        keys = ("success", "steps", "seconds", "status", "failure_reason", "latency_p50_ms",
                "latency_p99_ms", "adapter_version", "version_mismatches", "retries", "answered_by")
        return {k: getattr(self, k) for k in keys}


def run_episode(env: Any, policy: Policy, init_index: int, max_steps: int,
                recorder: EpisodeRecorder | None = None, session_id: str = "",
                should_stop: Callable[[], bool] | None = None, placement_seed: int | None = None,
                placement_scale: float = 1.0, on_step: Callable[[int], None] | None = None) -> EpisodeReport:
    """Reset `env` to init state `init_index` (or, with `placement_seed`, to that sampled
    object layout, its regions widened `placement_scale` times: TaskEnv.reset_sampled), act
    until success or `max_steps`.

    `should_stop` is polled before each step (workers set it from their SIGINT handler so
    a step and its MCAP records are never cut in half); an in-process Ctrl-C works too.
    Either way the file is finished and EpisodeInterrupted carries the report.
    `on_step(steps done)` is called after each step (a worker's progress inside the episode)."""
    task = env.task
    session_id = session_id or f"{task.suite}-{task.index}-{init_index}-{time.time_ns()}"
    latencies: list[float] = []
    answered_by: list[str] = []  # "adapter vN" in the order they first answered
    steps, success, status, reason, version, retries = 0, False, "policy_failure", "", None, 0
    events = None  # an EventTracker reads the simulator only: the policy's inputs are untouched
    start = time.perf_counter()
    try:
        obs = (env.reset(init_index) if placement_seed is None
               else env.reset_sampled(placement_seed, placement_scale))
        events = EventTracker.attach(env)
        policy.start_episode(session_id, task.language)
        while steps < max_steps:
            if should_stop is not None and should_stop():
                raise KeyboardInterrupt
            t0 = time.perf_counter()
            reply = policy.act(steps, obs.images, obs.state)
            client_ms = (time.perf_counter() - t0) * 1e3
            latencies.append(client_ms)
            version, retries = reply.adapter_version, retries + reply.retries
            who = (f"{reply.adapter_id} v{version}" if version and version.isdigit()  # server versions
                   else f"{reply.adapter_id} ({version})" if version else reply.adapter_id)
            if who not in answered_by:
                answered_by.append(who)
            if recorder is not None:
                expected = reply.expected_version or version
                recorder.log_step(steps, obs.images, obs.state, reply.action, {
                    "backend": policy.backend, "client_latency_ms": round(client_ms, 3),
                    "server_latency_ms": reply.server_ms, "adapter_id": reply.adapter_id,
                    "adapter_version": version, "expected_adapter_version": expected,
                    "version_mismatch": expected is not None and version != expected,
                    "retries": reply.retries, **{f"server_{k}": v for k, v in reply.server.items()}})
            if events is not None:
                events.before_step(steps, reply.action)
            obs, success = env.step(reply.action)
            steps += 1
            if on_step is not None:
                on_step(steps)
            if success:
                status = "success"
                break
        if not success:
            reason = f"goal not reached within {max_steps} steps"
    except ServerGone as e:
        status, reason = "server_gone", str(e)
    except ServerRejected as e:
        status, reason = "server_error", str(e)
    except KeyboardInterrupt:
        status, reason = "interrupted", f"interrupted (Ctrl-C) at step {steps}"
    except Exception as e:  # a bug or a broken env must not lose the file or the report
        status, reason = "error", f"{type(e).__name__}: {e}"
    p50, p99 = p50_p99(latencies, 3)
    report = EpisodeReport(
        suite=task.suite, task_index=task.index, init_index=init_index, success=success,
        steps=steps, seconds=round(time.perf_counter() - start, 3), status=status,
        failure_reason=reason, latency_p50_ms=p50, latency_p99_ms=p99, adapter_version=version,
        version_mismatches=getattr(policy, "version_mismatches", 0), retries=retries,
        answered_by=answered_by,
        mcap_path=str(recorder.path) if recorder is not None else "", latencies_ms=latencies,
        placement_seed=placement_seed,
        placement_scale=None if placement_seed is None else placement_scale,
        events=events.to_dict() if events is not None else None)
    if recorder is not None:
        if report.events is not None:
            recorder.log_events(report.events)
        if version is not None:
            recorder.info.adapter_version = version
        recorder.finish(report.result_message())
    if status == "interrupted":
        raise EpisodeInterrupted(report)
    return report
