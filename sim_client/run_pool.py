"""Parallel episode workers for `tail-sim run` and their job protocol (its summary: run_summary).

Workers are separate processes (`tail-sim _worker --config JSON`, started through
sim_client.worker_pool), so each opens its own Zenoh session after it starts. They talk to
the parent in JSON lines, never pickle:
  worker -> parent (stdout, prefixed RESULT_PREFIX): {"type": "ready"} once the server
      answered, {"type": "building", ...} before it builds a task's env, {"type": "step", ...}
      inside an episode (at most every STEP_EVERY_S), {"type": "result", "report": {...}} per
      episode, {"type": "fatal", ...}
  parent -> worker (stdin): {"type": "job", "job": {...}} or {"type": "stop"}; EOF = stop.
Ctrl-C: workers set a flag, stop their episode after the step in progress, finish its MCAP
file, report the episode as interrupted and exit; the parent collects what came back and
prints the partial table.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import time
from collections import defaultdict, deque
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from toolbox.progress import Progress
from sim_client.episode import EVALUATED, EpisodeReport
from sim_client.placements import Start
from sim_client.worker_pool import Worker, WorkerPool
from tail_client.client import RetryConfig, ServerAbsent

RESULT_PREFIX = "@@tail-sim "  # marks a worker's protocol lines among library chatter


@dataclass
class RunConfig:
    """What every worker needs; travels to workers as JSON."""
    suite: str
    adapter: str
    namespace: str = "tail"
    connect: list[str] | None = None
    zenoh_config: str | None = None
    max_steps: int = 0
    seed: int = 0
    mcap_dir: str | None = None
    image_format: str = "png"
    request_timeout_s: float = 5.0
    retries: int = RetryConfig.attempts
    server_wait_s: float = 10.0
    expected_version: str | None = None
    base_fingerprint: str = ""
    adapter_fingerprint: str = ""      # the served file's (listing) or the local file's sha256 prefix
    fallback: str | None = None        # adapter to ask while `adapter` is not served (e.g. "base")
    local_base: str | None = None      # run the policy in each worker instead of asking tail-serve
    local_adapter: str | None = None
    workers: int = 1
    fast_render: bool = False
    log_json: bool = False             # the workers' log lines as JSON objects too (--log-json)


def run_config_json(config: RunConfig) -> str:
    return json.dumps(asdict(config))


@dataclass
class EpisodeJob:
    task_index: int
    episode: int
    init_index: int
    mcap_path: str | None
    session_id: str
    placement_seed: int | None = None  # a sampled layout (TaskEnv.reset_sampled) instead of init_index
    placement_scale: float = 1.0       # its regions widened this much (placements "wide")


STEP_EVERY_S = 10.0  # a worker's progress inside an episode (~50 s on the stock renderer), at most this often
MAX_RUN_SEED = 2999  # placement seeds stay below the demonstrations' (DEMO_PLACEMENT_BASE, 3e9)


def make_jobs(suite, tasks: list[int], episodes: int, seed: int, mcap_dir: str | None,
              placements: str = "held-out", placement_scale: float = 2.0) -> list[EpisodeJob]:
    """Episode e of task t starts from held-out init state 40 + (seed + e) % 10, or with
    placements="sampled" from the fresh layout of placement seed (seed, t, e): any number
    of episodes, none of them a layout a demonstration started from. placements="wide" is
    "sampled" with every object's region widened `placement_scale` times about its centre
    (sim_client.placements). placements="train" starts from the training init states 0-39
    the demonstrations came from: an overfit check, never an evaluation."""
    from sim_client.env import EVAL_INIT, TRAIN_INIT

    if not 0 <= seed <= MAX_RUN_SEED:
        raise ValueError(f"--seed must be in 0-{MAX_RUN_SEED} (higher placement seeds are the demonstrations')")
    run_id = f"{os.getpid()}-{time.time_ns() % 10**9}"
    jobs = []
    for t in tasks:
        for e in range(episodes):
            if placements in ("sampled", "wide"):
                start = Start(placement_seed=placement_seed(seed, t, e),
                              placement_scale=placement_scale if placements == "wide" else 1.0)
            else:
                starts = TRAIN_INIT if placements == "train" else EVAL_INIT
                start = Start(init_index=starts[(seed + e) % len(starts)])
            name = f"{suite.name}_t{t}_{start.label()}_ep{e}.mcap"
            jobs.append(EpisodeJob(t, e, start.init_index, str(Path(mcap_dir) / name) if mcap_dir else None,
                                   f"{suite.name}-{t}-{e}-{run_id}", start.placement_seed, start.placement_scale))
    return jobs


def placement_seed(seed: int, task: int, episode: int) -> int:
    """The sampled layout of episode `episode` of task `task` under run seed `seed`."""
    return seed * 1_000_000 + task * 10_000 + episode


# ------------------------------------------------------------------ worker side

class StepReporter:
    """run_episode's on_step in a worker: {"type": "step", ...} at most every `every_s`."""

    def __init__(self, emit, job: EpisodeJob, max_steps: int, every_s: float = STEP_EVERY_S,
                 clock=time.monotonic):
        self.emit, self.job, self.max_steps, self.every_s, self.clock = emit, job, max_steps, every_s, clock
        self.started = self.last = clock()

    def __call__(self, steps: int) -> None:
        now = self.clock()
        if now - self.last >= self.every_s:
            self.last = now
            self.emit({"type": "step", "session_id": self.job.session_id, "step": steps,
                       "max_steps": self.max_steps, "seconds": round(now - self.started, 1)})


def _open_policy(config: RunConfig):
    from sim_client.episode import LocalPolicy, RemotePolicy

    if config.local_base:
        import torch

        torch.set_num_threads(max(1, (os.cpu_count() or 1) // max(1, config.workers)))
        policy = LocalPolicy.from_files(config.local_base, config.local_adapter)
        policy.adapter_id = config.adapter
        return policy
    policy = RemotePolicy(config.adapter, config.namespace, config.connect, config.zenoh_config,
                          timeout_s=config.request_timeout_s, retry=RetryConfig(attempts=config.retries),
                          expected_version=config.expected_version, fallback_id=config.fallback)
    try:
        policy.wait_for_server(config.server_wait_s)
    except ServerAbsent as e:
        policy.close()
        raise ServerAbsent(f"no tail-serve reachable: {e}") from None
    return policy


def worker_main(config: RunConfig) -> int:
    from sim_client.env import TaskEnv
    from sim_client.episode import EpisodeInterrupted, run_episode
    from sim_client.recording.mcap_log import EpisodeInfo, EpisodeRecorder
    from sim_client.suites import get_suite

    stop = {"requested": False}

    def on_signal(signum, frame):  # finish the step and the file, then leave
        stop["requested"] = True

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)

    def emit(msg: dict[str, Any]) -> None:
        sys.stdout.write(RESULT_PREFIX + json.dumps(msg) + "\n")
        sys.stdout.flush()

    try:
        policy = _open_policy(config)
    except (ServerAbsent, ValueError) as e:  # ValueError: bad Zenoh config, unreadable model file
        emit({"type": "fatal", "reason": str(e)})
        return 3
    suite = get_suite(config.suite)
    env, env_task = None, None
    try:
        emit({"type": "ready"})
        for line in sys.stdin:
            msg = json.loads(line)
            if msg.get("type") != "job" or stop["requested"]:
                break
            job = EpisodeJob(**msg["job"])
            task = suite.tasks[job.task_index]
            try:
                if env_task != job.task_index:
                    if env is not None:
                        env.close()
                    env, env_task = None, None
                    emit({"type": "building", "task_index": job.task_index})  # tens of seconds, silent otherwise
                    env = TaskEnv(task, cameras=True, camera_size=128, fast_render=config.fast_render)
                    env_task = job.task_index
                recorder = None
                if job.mcap_path:
                    info = EpisodeInfo(suite=suite.name, task_index=task.index, task_name=task.name,
                                       instruction=task.language, adapter_id=config.adapter,
                                       adapter_version=config.expected_version or "",
                                       base_fingerprint=config.base_fingerprint, seed=config.seed,
                                       init_index=job.init_index, backend=policy.backend,
                                       session_id=job.session_id,
                                       renderer="fast" if config.fast_render else "stock",
                                       control_period_ns=int(1e9 / env.libero_env.control_freq))
                    recorder = EpisodeRecorder(job.mcap_path, info, image_format=config.image_format, scene=env)
                report = run_episode(env, policy, job.init_index, config.max_steps, recorder,
                                     session_id=job.session_id, should_stop=lambda: stop["requested"],
                                     placement_seed=job.placement_seed, placement_scale=job.placement_scale,
                                     on_step=StepReporter(emit, job, config.max_steps))
            except EpisodeInterrupted as e:
                report = e.report
            except Exception as e:  # env construction or file errors: report, keep serving jobs
                report = EpisodeReport(suite=suite.name, task_index=job.task_index,
                                       init_index=job.init_index, success=False, steps=0, seconds=0.0,
                                       status="error", failure_reason=f"{type(e).__name__}: {e}")
            emit({"type": "result", "job": asdict(job), "report": report.to_dict(with_latencies=True)})
            if report.status == "interrupted":
                break
    finally:
        if env is not None:
            env.close()
        policy.close()
    return 130 if stop["requested"] else 0


# ------------------------------------------------------------------ parent side

class _Scheduler:
    """Hands a worker more episodes of the task it already has an env for."""

    def __init__(self, jobs: list[EpisodeJob]):
        self.remaining: dict[int, deque[EpisodeJob]] = defaultdict(deque)
        for job in jobs:
            self.remaining[job.task_index].append(job)
        self.task_of: dict[Worker, int] = {}  # the task each worker last ran (its env's)

    def next_for(self, worker: Worker, workers: list[Worker]) -> EpisodeJob | None:
        job = self._pick(worker, workers)
        if job is not None:
            self.task_of[worker] = job.task_index
        return job

    def _pick(self, worker: Worker, workers: list[Worker]) -> EpisodeJob | None:
        task = self.task_of.get(worker)
        if task is not None and self.remaining.get(task):
            return self.remaining[task].popleft()
        busy = defaultdict(int)
        for w in workers:
            if w.alive and w in self.task_of and w is not worker:
                busy[self.task_of[w]] += 1
        open_tasks = [t for t, q in self.remaining.items() if q]
        if not open_tasks:
            return None
        task = max(open_tasks, key=lambda t: (len(self.remaining[t]) / (1 + busy[t]), -t))
        return self.remaining[task].popleft()

    def drain(self) -> list[EpisodeJob]:
        left = [j for q in self.remaining.values() for j in q]
        self.remaining.clear()
        return left


class _EpisodeProgress:
    """Finished episodes on a toolbox.progress bar (terminal), or a line each (logs, pipes)."""

    def __init__(self, total: int, label: str):
        self.progress = Progress()
        self.total, self.finished, self.successes = total, 0, 0
        self.running: dict[int, str] = {}  # worker index -> "step/max" of its episode (terminal)
        self.bar = self.progress.bar(total, label, unit="ep")

    def write(self, line: str) -> None:
        self.progress.say(line)

    def step(self, worker: int, job: EpisodeJob | None, msg: dict[str, Any]) -> None:
        """Inside an episode: the bar's postfix on a terminal, a line elsewhere (already rate-limited)."""
        where = "" if job is None else f"task {job.task_index} " + (
            f"init {job.init_index}" if job.placement_seed is None else f"placement {job.placement_seed}") + ": "
        if self.progress.tty:
            self.running[worker] = f"{msg['step']}/{msg['max_steps']}"
            self.bar.set_postfix(success=self.successes, steps=" ".join(self.running.values()))
        else:
            self.write(f"tail-sim: worker {worker}: {where}step {msg['step']}/{msg['max_steps']}, "
                       f"{msg['seconds']:.0f} s")

    def done(self, report: EpisodeReport, worker: int | None = None) -> None:
        self.running.pop(worker, None)
        self.finished += 1
        self.successes += report.success
        line = (f"tail-sim: [{self.finished}/{self.total}] task {report.task_index} init "
                f"{report.init_index}: {report.status}, {report.steps} steps, {report.seconds:.1f} s"
                + (f" ({report.failure_reason})" if report.status not in EVALUATED else ""))
        if not self.progress.tty or report.status not in EVALUATED:
            self.write(line)
        self.bar.update(1)
        self.bar.set_postfix(success=self.successes)

    def close(self) -> None:
        self.progress.close()


def _missing_report(job: EpisodeJob, suite: str, status: str, reason: str) -> EpisodeReport:
    return EpisodeReport(suite=suite, task_index=job.task_index, init_index=job.init_index,
                         success=False, steps=0, seconds=0.0, status=status, failure_reason=reason,
                         mcap_path=job.mcap_path or "")


def run_pool(config: RunConfig, jobs: list[EpisodeJob], n_workers: int) -> tuple[list[EpisodeReport], bool]:
    """Run every job; returns (reports in job order, interrupted)."""
    # a shell starts background jobs with SIGINT ignored; Ctrl-C must still finish the files, and so must a
    # SIGTERM (kill, a job scheduler): without this the workers would run on, unwatched, to their episode's end
    signal.signal(signal.SIGINT, signal.default_int_handler)
    previous_term = signal.signal(signal.SIGTERM, signal.default_int_handler)
    pool = WorkerPool()
    cmd = [sys.executable, "-m", "sim_client.cli", "_worker", "--config", run_config_json(config)]
    workers = [pool.start(cmd, prefix=RESULT_PREFIX) for _ in range(min(n_workers, len(jobs)))]
    scheduler = _Scheduler(jobs)
    reports: dict[str, EpisodeReport] = {}
    last_fatal = ""
    interrupted = False
    bar = _EpisodeProgress(len(jobs), f"{config.suite}/{config.adapter}")

    def assign(worker: Worker) -> None:
        job = None if interrupted else scheduler.next_for(worker, workers)
        worker.job = job
        if job is None:
            worker.close_stdin()
        else:
            worker.send({"type": "job", "job": asdict(job)})

    def handle(event) -> None:
        nonlocal last_fatal
        if event is None:  # nothing for half a second
            return
        worker, kind, msg = event
        if kind == "exit":  # the worker's stdout closed: it exited (the pool reaped it)
            if worker.job is not None and worker.job.session_id not in reports:
                if worker.proc.returncode == 130:  # it was told to stop before it took this job
                    status, reason = "interrupted", "interrupted before it started"
                else:
                    status = "error"
                    reason = f"worker exited with code {worker.proc.returncode} during the episode"
                reports[worker.job.session_id] = _missing_report(worker.job, config.suite, status, reason)
                bar.done(reports[worker.job.session_id])
            return
        if kind == "chatter":
            bar.write(msg)  # library chatter from the worker
            return
        if msg["type"] == "ready":
            assign(worker)
        elif msg["type"] == "building":
            bar.write(f"tail-sim: worker {worker.index}: building the LIBERO env of task {msg['task_index']}")
        elif msg["type"] == "step":
            bar.step(worker.index, worker.job, msg)
        elif msg["type"] == "fatal":
            last_fatal = msg["reason"]
            bar.write(f"tail-sim: worker {worker.index}: {last_fatal}")
        elif msg["type"] == "result":
            report = EpisodeReport(**msg["report"])
            reports[msg["job"]["session_id"]] = report
            bar.done(report, worker.index)
            worker.job = None
            assign(worker)

    try:
        while pool.alive():
            handle(pool.next_event(timeout=0.5))
    except KeyboardInterrupt:
        interrupted = True
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # let the workers finish their files
        bar.write("tail-sim: interrupted; each running episode stops after its current step (its MCAP file is "
                  "finished and kept), the rest are skipped; all are listed as interrupted, not evaluated")
        for w in workers:
            if w.alive:
                try:
                    os.kill(w.proc.pid, signal.SIGINT)
                except ProcessLookupError:
                    pass
                w.close_stdin()
        deadline = time.monotonic() + 60
        while pool.alive() and time.monotonic() < deadline:
            handle(pool.next_event(timeout=0.5))
        for w in workers:
            if w.alive:
                w.proc.kill()
        signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, previous_term)
    bar.close()
    reason = ("interrupted before it started" if interrupted
              else f"no worker left to run it ({last_fatal or 'workers exited'})")
    status = "interrupted" if interrupted else "server_gone" if last_fatal else "error"
    for job in scheduler.drain():
        reports[job.session_id] = _missing_report(job, config.suite, status, reason)
    return [reports.get(j.session_id) or _missing_report(j, config.suite, status, reason)
            for j in jobs], interrupted
