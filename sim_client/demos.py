"""Demonstration generation: scripted expert without cameras, then replay-rendering.

Per task: (1) build a camera-less TaskEnv and run the ScriptedExpert from training init
states until enough episodes succeed (failed ones are dropped); (2) build a camera env,
replay each kept episode's simulator states with `set_sim_state` + `render_views`, and
stream the frames into one LIBERO-layout hdf5 (`hdf5_io.DemoFileWriter`, atomic rename).

Init states and seeds: attempt j starts from init state TRAIN_INIT[j % 40] with its own
expert seed (derived from --seed, suite, task and j). The first 40 attempts use each
training init state once; later attempts ("extra randomised starts") reuse init states
0-39 with a different expert seed, so the noisy expert takes a different path. The
held-out evaluation init states 40-49 are never used. The first `train` kept episodes
(in attempt order) are the training split, the rest validation (`mask/train`,
`mask/valid`).

Tasks run in spawned worker processes (`python -m sim_client.demos --worker JOB`) that
report progress as JSON lines on a private pipe; no pickle crosses the process boundary.
"""
from __future__ import annotations

import json
import os
import selectors
import subprocess
import sys
import time
import zlib
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from sim_client.hdf5_io import DemoData, DemoFileWriter, TaskFileInfo, is_finished_file, read_report

Emit = Callable[[dict], None]
N_TRAIN_INIT = 40  # TRAIN_INIT = range(0, 40) in sim_client.env


@dataclass
class TaskJob:
    """One task's work, sent to a worker as JSON."""

    suite: str
    task_index: int
    demos: int  # kept demonstrations wanted (images) or attempts to run (no images)
    valid: int  # how many of the kept demos are validation
    out: str
    images: bool = True
    seed: int = 0
    fast_render: bool = False
    max_attempts: int = 0  # images mode: give up after this many attempts

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def from_json(cls, text: str) -> "TaskJob":
        return cls(**json.loads(text))


@dataclass
class TaskResult:
    """One row of the report."""

    suite: str
    task: str
    index: int
    language: str
    mode: str  # "images" or "no-images"
    attempts: int = 0
    successes: int = 0
    success_rate: float = 0.0
    mean_length: float = 0.0
    seconds: float = 0.0
    expert_seconds: float = 0.0
    render_seconds: float = 0.0
    demos: int = 0  # written to the file
    train: int = 0
    valid: int = 0
    init_indices: list[int] = field(default_factory=list)
    failures: dict[str, int] = field(default_factory=dict)
    file: str = ""
    status: str = "done"  # done | short | skipped | failed
    error: str = ""


def task_file(out: Path, suite: str, task_name: str) -> Path:
    """Where a task's demonstrations live: OUT/<suite>/<task name>_demo.hdf5 (LIBERO naming)."""
    return Path(out) / suite / f"{task_name}_demo.hdf5"


def expert_report_file(out: Path, suite: str, task_name: str) -> Path:
    """--no-images results, kept so that a re-run skips finished tasks."""
    return Path(out) / suite / f"{task_name}_expert.json"


def expert_seed(seed: int, suite: str, task_index: int, attempt: int) -> int:
    seq = np.random.SeedSequence([seed, zlib.crc32(suite.encode()), task_index, attempt])
    return int(seq.generate_state(1)[0])


def attempt_plan(job: TaskJob) -> Iterator[tuple[int, int]]:
    """(init_index, expert_seed) per attempt; only training init states 0-39."""
    limit = job.demos if not job.images else job.max_attempts
    for attempt in range(limit):
        yield attempt % N_TRAIN_INIT, expert_seed(job.seed, job.suite, job.task_index, attempt)


def _make_env(spec, cameras: bool, fast_render: bool = False):
    from sim_client.env import TaskEnv

    return TaskEnv(spec, cameras=cameras, camera_size=128, fast_render=fast_render)


def _make_expert(spec, seed: int):
    from sim_client.expert import ScriptedExpert

    return ScriptedExpert(spec, seed=seed)


def _task_spec(suite: str, index: int):
    from sim_client.suites import get_suite

    s = get_suite(suite)
    return s.tasks[index], s.max_steps


def render_episode(env, sim_states: np.ndarray) -> np.ndarray:
    """Replay simulator states and render both views: (T, 2, H, W, 3) uint8."""
    frames = []
    for state in sim_states:
        env.set_sim_state(state)
        frames.append(env.render_views())
    return np.stack(frames)


def _file_info(spec) -> TaskFileInfo:
    return TaskFileInfo(
        suite=spec.suite, task_index=spec.index, task_name=spec.name, language=spec.language,
        bddl_file=str(spec.bddl_file), libero_suite=spec.libero_suite,
        libero_index=spec.libero_index, problem_name=_problem_name(spec.bddl_file),
        env_args={"robots": ["Panda"], "controller": "OSC_POSE", "control_freq": 20,
                  "camera_names": ["agentview", "robot0_eye_in_hand"],
                  "camera_heights": 128, "camera_widths": 128, "wrapper": "sim_client.env.TaskEnv"},
    )


def _problem_name(bddl_file) -> str:
    """The (:problem NAME) of a BDDL file, which LIBERO's TASK_MAPPING keys on."""
    try:
        text = Path(bddl_file).read_text()
    except OSError:
        return ""
    start = text.find("(problem")
    if start < 0:
        return ""
    return text[start + len("(problem"):].split(")")[0].strip()


def run_task(job: TaskJob, emit: Emit, make_env=_make_env, make_expert=_make_expert,
             task_spec=_task_spec) -> TaskResult:
    """Expert phase, then (images mode) render phase and the hdf5. Runs in a worker."""
    t0 = time.monotonic()
    spec, max_steps = task_spec(job.suite, job.task_index)
    result = TaskResult(suite=job.suite, task=spec.name, index=job.task_index,
                        language=spec.language, mode="images" if job.images else "no-images")
    kept, lengths, failures = [], [], Counter()
    env = make_env(spec, cameras=False)
    try:
        for init_index, seed in attempt_plan(job):
            if job.images and len(kept) >= job.demos:
                break
            episode = make_expert(spec, seed).run(env, init_index, max_steps)
            result.attempts += 1
            if episode.success:
                lengths.append(int(episode.steps))
                if job.images:
                    kept.append((init_index, seed, episode))
            else:
                failures[episode.reason or "no success"] += 1
            emit({"event": "attempt", "success": bool(episode.success), "steps": int(episode.steps)})
    finally:
        env.close()
    result.successes = len(lengths)
    result.success_rate = result.successes / max(result.attempts, 1)
    result.mean_length = float(np.mean(lengths)) if lengths else 0.0
    result.failures = dict(failures.most_common())
    result.expert_seconds = time.monotonic() - t0
    if job.images:
        _render_and_write(job, spec, kept, result, emit, make_env)
    result.seconds = time.monotonic() - t0
    if job.images and kept:
        result.status = "done" if len(kept) >= job.demos else "short"
    elif job.images:
        result.status, result.error = "failed", "the expert succeeded in no attempt"
    else:
        save_expert_result(job, result)
    return result


def _render_and_write(job: TaskJob, spec, kept: list, result: TaskResult, emit: Emit, make_env) -> None:
    if not kept:
        return
    t0 = time.monotonic()
    path = task_file(Path(job.out), job.suite, spec.name)
    n_train = len(kept) - min(job.valid, max(len(kept) - 1, 0))
    env = make_env(spec, cameras=True, fast_render=job.fast_render)
    writer = DemoFileWriter(path, _file_info(spec))
    try:
        for i, (init_index, seed, ep) in enumerate(kept):
            frames = render_episode(env, ep.sim_states)
            obs = {"agentview_rgb": frames[:, 0], "eye_in_hand_rgb": frames[:, 1]}
            obs.update({k: np.asarray(ep.low_dim[k]) for k in ("joint_states", "gripper_states", "ee_states")})
            writer.add_demo(DemoData(
                actions=ep.actions, states=ep.sim_states, obs=obs, rewards=ep.rewards,
                dones=ep.dones, init_index=init_index, expert_seed=seed,
                split="train" if i < n_train else "valid"))
            emit({"event": "rendered", "steps": int(ep.steps)})
        result.demos, result.train, result.valid = len(kept), n_train, len(kept) - n_train
        result.init_indices = [k[0] for k in kept]
        result.file = str(path)
        result.render_seconds = time.monotonic() - t0
        result.seconds = time.monotonic() - t0 + result.expert_seconds
        result.status = "done" if len(kept) >= job.demos else "short"
        writer.finish(asdict(result))
    except BaseException:
        writer.abort()
        raise
    finally:
        env.close()


# ---------------------------------------------------------------- orchestration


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
                                    fast_render=self.fast_render, max_attempts=self.max_attempts))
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


def save_expert_result(job: TaskJob, result: TaskResult) -> None:
    path = expert_report_file(Path(job.out), job.suite, result.task)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps({**asdict(result), "seed": job.seed}, indent=1))
    os.replace(tmp, path)


class WorkerPool:
    """Runs TaskJobs in up to `workers` spawned processes; collects JSON-line events."""

    def __init__(self, workers: int, log_dir: Path, on_event: Callable[[TaskJob, dict], None]):
        self.workers, self.log_dir, self.on_event = workers, log_dir, on_event

    def _spawn(self, job: TaskJob) -> subprocess.Popen:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        log = open(self.log_dir / f"{job.suite}_{job.task_index:02d}.log", "w")
        env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
        proc = subprocess.Popen([sys.executable, "-m", "sim_client.demos", "--worker", job.to_json()],
                                stdout=subprocess.PIPE, stderr=log, stdin=subprocess.DEVNULL, env=env)
        log.close()
        return proc

    def run(self, jobs: list[TaskJob]) -> list[TaskResult]:
        pending, running, results = list(jobs), {}, []
        sel = selectors.DefaultSelector()
        try:
            while pending or running:
                while pending and len(running) < self.workers:
                    job = pending.pop(0)
                    proc = self._spawn(job)
                    running[proc.stdout.fileno()] = (job, proc, bytearray(), [])
                    sel.register(proc.stdout, selectors.EVENT_READ)
                for key, _ in sel.select(timeout=1.0):
                    fd = key.fd
                    job, proc, buf, found = running[fd]
                    chunk = os.read(fd, 65536)
                    buf.extend(chunk)
                    while b"\n" in buf:
                        line, _, rest = bytes(buf).partition(b"\n")
                        buf[:] = rest
                        self._handle(job, line, found)
                    if not chunk:  # worker closed its pipe: it is done
                        sel.unregister(key.fileobj)
                        proc.wait()
                        del running[fd]
                        results.append(found[0] if found else self._crashed(job, proc))
        except BaseException:
            for _, proc, _, _ in running.values():
                proc.terminate()
            raise
        return results

    def _handle(self, job: TaskJob, line: bytes, found: list) -> None:
        try:
            event = json.loads(line)
        except json.JSONDecodeError:
            return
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


class Progress:
    """Two tqdm bars on stderr: expert episodes kept (or attempted) and demos rendered."""

    def __init__(self, jobs: list[TaskJob], images: bool, enabled: bool = True):
        from tqdm import tqdm

        tty = sys.stderr.isatty()
        opts = dict(file=sys.stderr, disable=not enabled or not jobs, mininterval=0.5 if tty else 30,
                    dynamic_ncols=True)
        total = sum(j.demos for j in jobs)
        self.tqdm = tqdm
        self.images = images
        self.attempts = self.successes = 0
        self.expert = tqdm(total=total, desc="expert", unit="ep", position=0, **opts)
        self.render = tqdm(total=total, desc="render", unit="demo", position=1, **opts) if images else None

    def __call__(self, job: TaskJob, event: dict) -> None:
        kind = event.get("event")
        if kind == "attempt":
            self.attempts += 1
            self.successes += bool(event["success"])
            if event["success"] or not self.images:
                self.expert.update(1)
            self.expert.set_postfix(attempts=self.attempts, ok=self.successes, refresh=False)
        elif kind == "rendered" and self.render is not None:
            self.render.update(1)
        elif kind == "result":
            r = event["result"]
            self.tqdm.write(f"{r['suite']} {r['index']:02d} {r['task']}: {r['successes']}/{r['attempts']} "
                            f"succeeded, {r['seconds']:.0f} s, {r['status']}", file=sys.stderr)
        elif kind == "error":
            self.tqdm.write(f"{job.suite} {job.task_index:02d}: failed: {event.get('error')}", file=sys.stderr)

    def close(self) -> None:
        self.expert.close()
        if self.render is not None:
            self.render.close()


def suite_task_names(suite: str) -> list[str]:
    from sim_client.suites import get_suite

    return [t.name for t in get_suite(suite).tasks]


Runner = Callable[[list[TaskJob], Callable[[TaskJob, dict], None]], list[TaskResult]]


def generate(cfg: GenerateConfig, task_names: Callable[[str], list[str]] = suite_task_names,
             runner: Runner | None = None, progress: bool = True) -> list[TaskResult]:
    """Run every job not finished by an earlier run; return results in suite/task order."""
    names = {suite: task_names(suite) for suite in cfg.suites}
    jobs = cfg.jobs({suite: len(n) for suite, n in names.items()})
    done: dict[tuple[str, int], TaskResult] = {}
    todo = []
    for job in jobs:
        previous = None if cfg.force else finished_result(job, names[job.suite][job.task_index])
        if previous is not None:
            done[(job.suite, job.task_index)] = previous
        else:
            todo.append(job)
    if done and progress:
        print(f"tail-demos: {len(done)} task(s) already finished in {cfg.out}, skipping them "
              f"({len(todo)} to run)", file=sys.stderr)
    bars = Progress(todo, cfg.images, enabled=progress)
    try:
        if runner is None:
            runner = WorkerPool(cfg.workers, Path(cfg.out) / "logs", bars).run
            fresh = runner(todo)
        else:
            fresh = runner(todo, bars)
    finally:
        bars.close()
    for job, result in zip(sorted(todo, key=_job_key), sorted(fresh, key=_result_key)):
        if not result.task:
            result.task = names[job.suite][job.task_index]
        done[(job.suite, job.task_index)] = result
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
    print("usage: python -m sim_client.demos --worker JOB_JSON (internal; use tail-demos)", file=sys.stderr)
    sys.exit(2)
