"""One task's demonstration work (runs inside a tail-demos worker process).

(1) Expert phase: a camera-less TaskEnv; the ScriptedExpert runs from training init states
until enough episodes succeed. Each success is verified by replaying its recorded actions
from the same reset (states and low-dim observations are re-recorded from that replay, so
the file's actions reproduce the file's states exactly); failures are dropped.
(2) Render phase: a camera env replays each kept episode's simulator states with
`set_sim_state` + `render_views` into a one-demo part file; the parts are then copied
into the task's LIBERO-layout hdf5 (`hdf5_io.DemoFileWriter`: NAME.tmp, renamed when
whole). Attempts, kept episodes and parts are saved under OUT/<suite>/.work/<task>/
(`sim_client.demos.work`), so a killed run resumes where it stopped.

Init states and seeds: attempt j starts from init state TRAIN_INIT[j % 40] with its own
expert seed (from --seed, suite, task and j). The first 40 attempts use each training init
state once; later attempts ("extra randomised starts") reuse init states 0-39 with a
different expert seed, so the noisy expert takes a different path. The held-out
evaluation init states 40-49 are never used. With `placement_scale` (tail-demos
--placements wide), attempt j instead starts from a fresh layout drawn by the benchmark's
sampler with its regions widened (sim_client.placements), placement seed
`demo_placement_seed(task, j)`: a range that no `tail-sim` run draws from. The first
`demos - valid` kept episodes (in attempt order) are the training split, the rest
validation (`mask/train`, `mask/valid`).
"""
from __future__ import annotations

import json
import time
import zlib
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from toolbox.files import atomic_write_text
from sim_client.demos.work import AttemptRecord, SavedEpisode, TaskWork
from sim_client.hdf5_io import DemoData, DemoFileWriter, TaskFileInfo, is_finished_file
from sim_client.placements import Start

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
    fresh: bool = False  # discard saved progress of a killed run (--force)
    placement_scale: float = 0.0  # > 0: start from sampled layouts with regions widened this much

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


DEMO_PLACEMENT_BASE = 3_000_000_000  # demonstrations' layouts; tail-sim's seeds stay below it


def demo_placement_seed(task_index: int, attempt: int) -> int:
    return DEMO_PLACEMENT_BASE + task_index * 100_000 + attempt


def attempt_plan(job: TaskJob) -> Iterator[tuple[Start, int]]:
    """(start, expert_seed) per attempt: training init states 0-39, or sampled layouts."""
    limit = job.demos if not job.images else job.max_attempts
    for attempt in range(limit):
        if job.placement_scale > 0:
            start = Start(placement_seed=demo_placement_seed(job.task_index, attempt),
                          placement_scale=job.placement_scale)
        else:
            start = Start(init_index=attempt % N_TRAIN_INIT)
        yield start, expert_seed(job.seed, job.suite, job.task_index, attempt)


def _make_env(spec, cameras: bool, fast_render: bool = False):
    from sim_client.env import TaskEnv

    return TaskEnv(spec, cameras=cameras, camera_size=128, fast_render=fast_render)


def _make_expert(spec, seed: int):
    from sim_client.expert.scripted import ScriptedExpert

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


def _file_info(spec, fast_render: bool) -> TaskFileInfo:
    """The task attributes as LIBERO's own scripts write them (sim_client.libero_file):
    problem_name from the BDDL file (lower case), env_kwargs as update_env_kwargs leaves
    them, bddl_file_name relative to the libero package. The instruction is the benchmark's
    (the one TAIL trains and evaluates with), not the BDDL `:language` text."""
    from sim_client import libero_file

    problem = libero_file.problem_info(spec.bddl_file)
    bddl_name = libero_file.relative_bddl(spec.bddl_file)
    return TaskFileInfo(
        suite=spec.suite, task_index=spec.index, task_name=spec.name, language=spec.language,
        bddl_file=bddl_name, libero_suite=spec.libero_suite, libero_index=spec.libero_index,
        problem_name=problem["problem_name"], env_name=libero_file.env_class_name(problem["problem_name"]),
        env_args=libero_file.env_kwargs(bddl_name, camera_size=128),
        extra_attrs={"renderer": "fast" if fast_render else "stock", "env_wrapper": "sim_client.env.TaskEnv"},
    )


def _model_xml(env) -> str:
    """The MuJoCo XML of the env's model (LIBERO's per-demo `model_file`), '' if unavailable."""
    try:
        return str(env.sim.model.get_xml())
    except Exception:  # noqa: BLE001 (test doubles without a simulator)
        return ""


@dataclass
class _FailedAttempt:
    reason: str
    steps: int = 0
    success: bool = False


def verify_by_replay(env, start: Start, episode) -> SavedEpisode | _FailedAttempt:
    """Re-run the recorded actions from the same reset and keep what they reproduce.

    The file then holds states and low-dim observations that the stored actions produce
    exactly, cut at the first success; an episode whose replay misses the goal is dropped.
    This costs one camera-less pass (~1-2 s) and protects against recorders that store
    rounded actions or states that drift from what the actions do."""
    env.reset_start(start)
    states, low = [], {"joint_states": [], "gripper_states": [], "ee_states": []}
    actions = np.asarray(episode.actions)
    for t, action in enumerate(actions):
        states.append(env.get_sim_state())
        for key, value in env.low_dim().items():
            if key in low:
                low[key].append(value)
        _, success = env.step(action)
        if success:
            n = t + 1
            flags = np.zeros(n, dtype=np.uint8)
            flags[-1] = 1
            return SavedEpisode(actions=actions[:n], sim_states=np.stack(states),
                                low_dim={k: np.stack(v) for k, v in low.items()},
                                rewards=flags, dones=flags.copy(), steps=n)
    return _FailedAttempt(reason="replaying the recorded actions did not reach the goal", steps=len(actions))


def _attempt(make_expert, spec, seed: int, env, start: Start, max_steps: int):
    """One expert episode; an exception inside the expert counts as a failed attempt (the
    next attempt resets the env), so one bad start cannot sink a whole task."""
    try:
        return make_expert(spec, seed).run(env, start, max_steps)
    except Exception as err:  # noqa: BLE001 (reported in the task's failure reasons)
        import traceback

        traceback.print_exc()  # into the worker's log
        return _FailedAttempt(reason=f"expert raised {type(err).__name__}: {str(err)[:120]}")


def run_task(job: TaskJob, emit: Emit, make_env=_make_env, make_expert=_make_expert,
             task_spec=_task_spec) -> TaskResult:
    """Expert phase, then (images mode) render phase and the hdf5. Runs in a worker.

    In images mode every finished attempt, kept episode and rendered demo is saved under
    OUT/<suite>/.work/<task>/ first (sim_client.demos.work), so a killed run resumes there."""
    spec, max_steps = task_spec(job.suite, job.task_index)
    result = TaskResult(suite=job.suite, task=spec.name, index=job.task_index,
                        language=spec.language, mode="images" if job.images else "no-images")
    work = None
    if job.images:
        work = TaskWork(Path(job.out), job.suite, spec.name,
                        {"seed": job.seed, "fast_render": job.fast_render, "version": 1,
                         **({"placement_scale": job.placement_scale} if job.placement_scale else {})})
        if job.fresh:
            work.clear()
            work = TaskWork(Path(job.out), job.suite, spec.name, work.params)
    records = work.attempts() if work else []
    for rec in records:  # progress of a killed run
        emit({"event": "attempt", "success": rec.success, "steps": rec.steps, "resumed": True})
    records += _expert_phase(job, spec, max_steps, records, work, emit, make_env, make_expert)
    kept = [r for r in records if r.success]
    result.attempts, result.successes = len(records), len(kept)
    result.success_rate = result.successes / max(result.attempts, 1)
    result.mean_length = float(np.mean([r.steps for r in kept])) if kept else 0.0
    result.failures = dict(Counter(r.reason or "no success" for r in records if not r.success).most_common())
    result.expert_seconds = sum(r.seconds for r in records)
    result.seconds = result.expert_seconds
    if not job.images:
        save_expert_result(job, result)
    elif kept:
        _render_and_write(job, spec, kept, work, result, emit, make_env)
        result.status = "done" if len(kept) >= job.demos else "short"
    else:
        result.status, result.error = "failed", "the expert succeeded in no attempt"
    return result


def _expert_phase(job: TaskJob, spec, max_steps: int, previous: list[AttemptRecord],
                  work: TaskWork | None, emit: Emit, make_env, make_expert) -> list[AttemptRecord]:
    """Attempts after `previous` until enough succeed (images) or all ran (no images)."""
    start = len(previous)
    plan = list(attempt_plan(job))[start:]
    n_kept = sum(r.success for r in previous)
    records: list[AttemptRecord] = []
    if not plan or (job.images and n_kept >= job.demos):
        return records
    emit({"event": "building", "env": "expert", "task": spec.name})  # the env takes tens of seconds to build
    built = time.monotonic()
    env = make_env(spec, cameras=False)
    try:
        for offset, (begin, seed) in enumerate(plan):
            if job.images and n_kept >= job.demos:
                break
            if offset == 0:
                emit({"event": "attempt_started", "task": spec.name, "attempt": start + 1, "of": start + len(plan),
                      "build_seconds": round(time.monotonic() - built, 1)})
            t0 = time.monotonic()
            episode = _attempt(make_expert, spec, seed, env, begin, max_steps)
            if episode.success and job.images:
                episode = verify_by_replay(env, begin, episode)
            rec = AttemptRecord(attempt=start + offset, init_index=begin.init_index, seed=seed,
                                placement_seed=begin.placement_seed, placement_scale=begin.placement_scale,
                                success=bool(episode.success), steps=int(episode.steps),
                                reason="" if episode.success else (episode.reason or "no success"),
                                seconds=round(time.monotonic() - t0, 3))
            if work is not None:
                if rec.success:
                    work.save_episode(n_kept, episode)
                work.log_attempt(rec)
            n_kept += rec.success
            records.append(rec)
            emit({"event": "attempt", "success": rec.success, "steps": rec.steps})
    finally:
        env.close()
    return records


def _render_and_write(job: TaskJob, spec, kept: list[AttemptRecord], work: TaskWork,
                      result: TaskResult, emit: Emit, make_env) -> None:
    """Render every kept episode into its own part file, then assemble the task file."""
    render_seconds, env = 0.0, None
    try:
        for k, rec in enumerate(kept):
            part = work.part_path(k)
            if is_finished_file(part):
                emit({"event": "rendered", "steps": rec.steps, "resumed": True})
                continue
            if env is None:
                emit({"event": "building", "env": "render", "task": spec.name})
                env = make_env(spec, cameras=True, fast_render=job.fast_render)
            # The demo's own reset: LIBERO re-draws fixture positions (model body_pos, not in
            # the states) per reset, seeded by the init index. A reset also turns robosuite's
            # visualisation sites (the green grip cylinder) off.
            env.reset_start(rec.start())
            t0 = time.monotonic()
            model_file = _model_xml(env)
            ep = work.load_episode(k)
            frames = render_episode(env, ep.sim_states)
            obs = {"agentview_rgb": frames[:, 0], "eye_in_hand_rgb": frames[:, 1], **ep.low_dim}
            writer = DemoFileWriter(part, _file_info(spec, job.fast_render))
            with writer:
                writer.add_demo(DemoData(actions=ep.actions, states=ep.sim_states, obs=obs,
                                         rewards=ep.rewards, dones=ep.dones, init_index=rec.init_index,
                                         placement_seed=-1 if rec.placement_seed is None else rec.placement_seed,
                                         placement_scale=rec.placement_scale if rec.placement_seed is not None else 0.0,
                                         expert_seed=rec.seed, model_file=model_file))
                seconds = time.monotonic() - t0
                writer.finish({"seconds": seconds})
            render_seconds += seconds
            emit({"event": "rendered", "steps": rec.steps})
    finally:
        if env is not None:
            env.close()
    _assemble(job, spec, kept, work, result, render_seconds)


def _assemble(job: TaskJob, spec, kept: list[AttemptRecord], work: TaskWork, result: TaskResult,
              render_seconds: float) -> None:
    from sim_client.hdf5_io import read_report

    n_train = len(kept) - min(job.valid, max(len(kept) - 1, 0))
    path = task_file(Path(job.out), job.suite, spec.name)
    result.demos, result.train, result.valid = len(kept), n_train, len(kept) - n_train
    result.init_indices = [r.init_index for r in kept]
    result.file = str(path)
    # Render time of parts made by an earlier (killed) run counts too.
    result.render_seconds = sum(float(read_report(work.part_path(k)).get("seconds", 0)) for k in range(len(kept)))
    result.render_seconds = max(result.render_seconds, render_seconds)
    result.seconds = result.expert_seconds + result.render_seconds
    result.status = "done" if len(kept) >= job.demos else "short"
    with DemoFileWriter(path, _file_info(spec, job.fast_render)) as writer:
        for k in range(len(kept)):
            writer.copy_demo(work.part_path(k), "train" if k < n_train else "valid")
        writer.finish(asdict(result))
    work.clear()


def save_expert_result(job: TaskJob, result: TaskResult) -> None:
    path = expert_report_file(Path(job.out), job.suite, result.task)
    atomic_write_text(path, json.dumps({**asdict(result), "seed": job.seed}, indent=1))
