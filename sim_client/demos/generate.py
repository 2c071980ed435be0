"""tail-demos generation orchestration: jobs, resume, spawned workers, progress bars.

The per-task work (expert phase, replay rendering, the hdf5) is in `sim_client.demos.task`.
Tasks run in spawned worker processes (`python -m sim_client.demos.generate --worker JOB_JSON`) that
report progress as JSON lines on a private pipe, so no pickle crosses the process boundary
and a crashed worker comes back as a failed task. A re-run skips tasks whose final file
exists (a file with the final name is always whole), replaces a leftover `.tmp`, and
continues an unfinished task from its saved attempts and rendered demos.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

from toolbox.progress import Progress
from sim_client.demos.task import (  # noqa: F401 (re-exported for callers and tests)
    TaskJob, TaskResult, attempt_plan, expert_report_file, render_episode, run_task, task_file,
)
from sim_client.hdf5_io import is_finished_file, read_report
from sim_client.worker_pool import Worker, WorkerPool


@dataclass
class GenerateConfig:
    suites: list[str]
    tasks: list[int] | None  # task indices within each suite; None = all
    demos: int
    out: Path
    workers: int = 1
    images: bool = True
    seed: int = 0
    fast_render: bool = False
    valid: int | None = None  # default: demos // 5 (50 -> 40 train + 10 valid)
    max_attempts: int | None = None  # default: 3 * demos
    force: bool = False
    placement_scale: float = 0.0  # > 0: sampled layouts with the regions widened (--placements wide)

    def __post_init__(self) -> None:
        if self.demos < 1:
            raise ValueError(f"--demos must be >= 1, got {self.demos}")
        if self.workers < 1:
            raise ValueError(f"--workers must be >= 1, got {self.workers}")
        if self.valid is None:
            self.valid = self.demos // 5
        if self.valid < 0 or (self.valid >= self.demos and self.valid != 0):
            raise ValueError(f"--valid must be in [0, {self.demos - 1}], got {self.valid}")
        if self.max_attempts is None:
            self.max_attempts = 3 * self.demos
        if self.max_attempts < self.demos:
            raise ValueError(f"--max-attempts ({self.max_attempts}) is below --demos ({self.demos})")

    def jobs(self, suite_sizes: dict[str, int]) -> list[TaskJob]:
        jobs = []
        for suite in self.suites:
            indices = self.tasks if self.tasks is not None else range(suite_sizes[suite])
            for i in indices:
                if not 0 <= i < suite_sizes[suite]:
                    raise ValueError(f"task index {i} out of range for suite {suite!r} "
                                     f"(0..{suite_sizes[suite] - 1})")
                jobs.append(TaskJob(suite=suite, task_index=i, demos=self.demos, valid=self.valid,
                                    out=str(self.out), images=self.images, seed=self.seed,
                                    fast_render=self.fast_render, max_attempts=self.max_attempts,
                                    fresh=self.force, placement_scale=self.placement_scale))
        return jobs


def finished_result(job: TaskJob, task_name: str) -> TaskResult | None:
    """The stored result of a task a previous run finished, or None."""
    if job.images:
        path = task_file(Path(job.out), job.suite, task_name)
        if not is_finished_file(path):
            return None
        stored = read_report(path)
    else:
        path = expert_report_file(Path(job.out), job.suite, task_name)
        try:
            stored = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            return None
        if stored.get("attempts") != job.demos or stored.get("seed") != job.seed:
            return None
    known = {k: v for k, v in stored.items() if k in TaskResult.__dataclass_fields__}
    result = TaskResult(**{"suite": job.suite, "task": task_name, "index": job.task_index,
                           "language": "", "mode": "images" if job.images else "no-images", **known})
    result.status, result.file = "skipped", str(path) if job.images else ""
    return result


class TaskPool:
    """Runs TaskJobs, each in its own spawned process, up to `workers` at a time; passes
    their JSON-line events on (sim_client.worker_pool)."""

    def __init__(self, workers: int, log_dir: Path, on_event: Callable[[TaskJob, dict], None]):
        self.workers, self.log_dir, self.on_event = workers, log_dir, on_event

    def _spawn(self, pool: WorkerPool, job: TaskJob) -> Worker:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        log = open(self.log_dir / f"{job.suite}_{job.task_index:02d}.log", "w")
        env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
        worker = pool.start([sys.executable, "-m", "sim_client.demos.generate", "--worker", job.to_json()],
                            env=env, stderr=log, stdin=False)
        log.close()
        worker.job = (job, [])  # the job, and the result its events brought
        return worker

    def run(self, jobs: list[TaskJob]) -> list[TaskResult]:
        pending, results, pool = list(jobs), [], WorkerPool()
        try:
            while pending or pool.alive():
                while pending and len(pool.alive()) < self.workers:
                    self._spawn(pool, pending.pop(0))
                event = pool.next_event(timeout=1.0)
                if event is None:
                    continue
                worker, kind, msg = event
                job, found = worker.job
                if kind == "message":
                    self._handle(job, msg, found)
                elif kind == "exit":  # worker closed its pipe: it is done
                    results.append(found[0] if found else self._crashed(job, worker.proc))
        except BaseException:
            pool.terminate()
            raise
        return results

    def _handle(self, job: TaskJob, event: dict, found: list) -> None:
        if event.get("event") == "result":
            found.append(TaskResult(**event["result"]))
        elif event.get("event") == "error":
            found.append(TaskResult(suite=job.suite, task="", index=job.task_index, language="",
                                    mode="images" if job.images else "no-images", status="failed",
                                    error=str(event.get("error", "worker failed"))))
        self.on_event(job, event)

    def _crashed(self, job: TaskJob, proc: subprocess.Popen) -> TaskResult:
        log = self.log_dir / f"{job.suite}_{job.task_index:02d}.log"
        lines = [x for x in log.read_text(errors="replace").splitlines() if x.strip()] if log.exists() else []
        reason = lines[-1] if lines else f"worker exited with code {proc.returncode}"
        return TaskResult(suite=job.suite, task="", index=job.task_index, language="",
                          mode="images" if job.images else "no-images", status="failed",
                          error=f"{reason} (log: {log})")


class DemoProgress:
    """Progress on stderr (toolbox.progress): two bars on a terminal (expert episodes kept, or
    attempted with --no-images; demos rendered), a status line every 30 s in a log file."""

    def __init__(self, jobs: list[TaskJob], images: bool, enabled: bool = True):
        self.images = images
        self.out = Progress(enabled=enabled and bool(jobs), status=self.status_line)
        self.total, self.tasks = sum(j.demos for j in jobs), len(jobs)
        self.attempts = self.successes = self.kept = self.rendered = self.finished = 0
        self.fresh = 0  # demos kept or rendered by this run (a resumed run's saved ones come back at once)
        self.started = time.monotonic()
        self.expert = self.out.bar(self.total, "expert", unit="ep", position=0)
        self.render = self.out.bar(self.total, "render", unit="demo", position=1) if images else None

    def __call__(self, job: TaskJob, event: dict) -> None:
        kind = event.get("event")
        name = f"{job.suite} {job.task_index:02d} {event.get('task', '')}".rstrip()
        if kind == "building":  # the first minute of a task, silent otherwise
            self._say(f"{name}: building its LIBERO env " +
                      ("(camera-less, for the expert)" if event.get("env") == "expert" else "(cameras, to render)"))
        elif kind == "attempt_started":
            self._say(f"{name}: env built in {event.get('build_seconds', 0):.0f} s; expert attempt "
                      f"{event.get('attempt')} of up to {event.get('of')} started")
        elif kind == "attempt":
            self.attempts += 1
            self.successes += bool(event["success"])
            if event["success"] or not self.images:
                self.kept += 1
                self.fresh += not event.get("resumed")
                self.expert.update(1)
            self.expert.set_postfix(attempts=self.attempts, ok=self.successes, refresh=False)
        elif kind == "rendered" and self.render is not None:
            self.rendered += 1
            self.fresh += not event.get("resumed")
            self.render.update(1)
        elif kind == "result":
            self.finished += 1
            r = event["result"]
            self._say(f"{r['suite']} {r['index']:02d} {r['task']}: {r['successes']}/{r['attempts']} "
                      f"succeeded, {r['demos']} demos, {r['seconds']:.0f} s, {r['status']}")
        elif kind == "error":
            self.finished += 1
            self._say(f"{job.suite} {job.task_index:02d}: failed: {event.get('error')}")
        self.out.tick()

    def status_line(self) -> str:
        minutes = (time.monotonic() - self.started) / 60
        render = f", rendered {self.rendered}/{self.total}" if self.images else ""
        return (f"tail-demos: progress: expert {self.kept}/{self.total} ({self.successes}/{self.attempts} "
                f"attempts succeeded){render}, {self.finished}/{self.tasks} tasks, {minutes:.1f} min"
                f"{self.time_left()}")

    def time_left(self) -> str:
        """', about N min left' at this run's own pace (failed attempts included), once it has one."""
        left = (self.total - self.kept) + ((self.total - self.rendered) if self.images else 0)
        if self.fresh < 3 or left <= 0:
            return ""
        minutes = (time.monotonic() - self.started) / 60 / self.fresh * left
        return f", about {minutes:.0f} min left" if minutes >= 1 else ", under a minute left"

    def _say(self, line: str) -> None:
        self.out.say(f"tail-demos: {line}")

    def close(self) -> None:
        self.out.close()


def suite_task_names(suite: str) -> list[str]:
    from sim_client.suites import get_suite

    return [t.name for t in get_suite(suite).tasks]


Runner = Callable[[list[TaskJob], Callable[[TaskJob, dict], None]], list[TaskResult]]


def generate(cfg: GenerateConfig, task_names: Callable[[str], list[str]] = suite_task_names,
             runner: Runner | None = None, progress: bool = True,
             on_update: Callable[[list[TaskResult]], None] | None = None) -> list[TaskResult]:
    """Run every job not finished by an earlier run; return results in suite/task order.

    `on_update(results so far)` is called after each task a worker finishes (the CLI
    rewrites its reports then, so a killed run still leaves a report of what it did)."""
    names = {suite: task_names(suite) for suite in cfg.suites}
    jobs = cfg.jobs({suite: len(n) for suite, n in names.items()})
    done: dict[tuple[str, int], TaskResult] = {}
    todo = []
    for job in jobs:
        previous = None if cfg.force else finished_result(job, names[job.suite][job.task_index])
        if previous is not None:
            done[(job.suite, job.task_index)] = previous
            if job.images and previous.demos < job.demos:
                # kept, never silently replaced: its demonstrations may be in use
                print(f"tail-demos: {previous.file} is finished with {previous.demos} demos, fewer than the "
                      f"{job.demos} asked; kept as it is (--force regenerates it, or pass another --out)",
                      file=sys.stderr)
        else:
            todo.append(job)
    if done and progress:
        print(f"tail-demos: {len(done)} task(s) already finished in {cfg.out}, skipping them "
              f"({len(todo)} to run)", file=sys.stderr)

    def record(job: TaskJob, result: TaskResult) -> None:
        result.task = result.task or names[job.suite][job.task_index]
        done[(job.suite, job.task_index)] = result

    bars = DemoProgress(todo, cfg.images, enabled=progress)
    if todo:
        bars._say(f"{len(todo)} task(s) to run, {min(cfg.workers, len(todo))} at a time; each starts by "
                  "building its LIBERO env")

    def on_event(job: TaskJob, event: dict) -> None:
        bars(job, event)
        if event.get("event") == "result" and on_update is not None:
            record(job, TaskResult(**event["result"]))
            on_update([done[(j.suite, j.task_index)] for j in jobs if (j.suite, j.task_index) in done])

    try:
        if runner is None:
            fresh = TaskPool(cfg.workers, Path(cfg.out) / "logs", on_event).run(todo)
        else:
            fresh = runner(todo, on_event)
    finally:
        bars.close()
    for job, result in zip(sorted(todo, key=_job_key), sorted(fresh, key=_result_key)):
        record(job, result)
    return [done[(j.suite, j.task_index)] for j in jobs]


def _job_key(job: TaskJob) -> tuple[str, int]:
    return job.suite, job.task_index


def _result_key(result: TaskResult) -> tuple[str, int]:
    return result.suite, result.index


def worker_main(job_json: str) -> int:
    """Entry point of a spawned worker: events go to the original stdout, all else to stderr."""
    events = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    job = TaskJob.from_json(job_json)

    def emit(event: dict) -> None:
        events.write(json.dumps(event) + "\n")

    try:
        result = run_task(job, emit)
    except Exception as err:  # reported to the parent as a failed task
        import traceback

        traceback.print_exc()
        emit({"event": "error", "error": f"{type(err).__name__}: {err}"})
        events.close()
        return 1
    emit({"event": "result", "result": asdict(result)})
    events.close()
    return 0


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--worker":
        sys.exit(worker_main(sys.argv[2]))
    print("usage: python -m sim_client.demos.generate --worker JOB_JSON (internal; use tail-demos)", file=sys.stderr)
    sys.exit(2)
