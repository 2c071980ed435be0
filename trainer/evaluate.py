"""Success rates in simulation on the held-out init states (LIBERO init states 40-49).

Parallel worker processes (trainer/eval_worker.py, started through
sim_client.worker_pool) run the episodes through
sim_client's environment wrapper and its local policy back end; they live for the whole
run so the LIBERO environments they build are reused. Episode e of a task always starts
from init state 40 + e in a freshly reset env, so re-running an evaluation with the same
files reproduces it exactly (per-episode action digests show it).
"""
from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

from sim_client.env import EVAL_INIT  # the held-out init states, never used for demonstrations
from sim_client.run_pool import placement_seed
from sim_client.worker_pool import Worker, WorkerPool
from trainer.eval_worker import PREFIX


class EvalError(RuntimeError):
    """Evaluation could not run (one-line message)."""


@dataclass
class PolicySpec:
    """Which files make the policy: the base, plus an adapter file or a whole-model checkpoint."""
    base: str
    artefact: str | None = None
    kind: str = "base"             # "base" | "adapter" | "model"
    packnet_state: str | None = None
    packnet_stage: int = 0
    label: str = "eval"

    def to_json(self) -> dict:
        return {"base": str(self.base), "artefact": None if self.artefact is None else str(self.artefact),
                "kind": self.kind, "packnet_state": self.packnet_state, "packnet_stage": self.packnet_stage,
                "label": self.label}


@dataclass
class EvalResult:
    success: float                         # mean over every episode
    per_task: dict[int, float]             # suite task index -> success rate
    episodes: list[dict] = field(default_factory=list)

    def to_json(self) -> dict:
        from sim_client.stats import rate_record

        counts = {str(t): rate_record(sum(e["success"] for e in self.episodes if e["task"] == t),
                                      sum(e["task"] == t for e in self.episodes)) for t in self.per_task}
        return {"success": self.success, "per_task": {str(k): v for k, v in self.per_task.items()},
                "overall": rate_record(sum(e["success"] for e in self.episodes), len(self.episodes)),
                "per_task_counts": counts, "episodes": self.episodes}


def _worker_env() -> dict:
    """An evaluation worker's environment: EGL rendering unless set, one thread, and none of
    torchrun's variables (a worker is not a rank of the training job)."""
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), OMP_NUM_THREADS="1")
    for name in ("RANK", "WORLD_SIZE", "LOCAL_RANK"):
        env.pop(name, None)
    return env


class Evaluator:
    def __init__(self, workers: int = 1, max_steps: int | None = None, fast_render: bool = False,
                 log_path: Path | None = None, placements: str = "held-out", seed: int = 0):
        if workers < 1:
            raise EvalError("--workers must be >= 1")
        if placements not in ("held-out", "sampled"):
            raise EvalError(f"placements must be held-out or sampled, got {placements!r}")
        self.n_workers, self.max_steps, self.fast_render = workers, max_steps, fast_render
        self.placements, self.seed = placements, seed
        self.log_path = log_path
        self.pool: WorkerPool | None = None
        self.logs: list = []  # each worker's stderr (the log file, appended to)

    @property
    def workers(self) -> list[Worker]:
        return self.pool.workers if self.pool is not None else []

    def _start(self) -> None:
        """The workers, one at a time, each once it said it is ready (they live until close)."""
        if self.pool is not None:
            return
        self.pool = WorkerPool()
        for _ in range(self.n_workers):
            if self.log_path is not None:
                self.log_path.parent.mkdir(parents=True, exist_ok=True)
            log = open(self.log_path, "a") if self.log_path is not None else subprocess.DEVNULL
            if log is not subprocess.DEVNULL:
                self.logs.append(log)
            self.pool.start([sys.executable, "-m", "trainer.eval_worker"], prefix=PREFIX, env=_worker_env(),
                                stderr=log, cwd=str(Path(__file__).resolve().parent.parent))
            kind, msg = "chatter", None
            while kind == "chatter":
                _, kind, msg = self.pool.next_event()
            if kind != "message" or not msg.get("ready"):
                where = f"; see {self.log_path}" if self.log_path else ""
                raise EvalError(f"an evaluation worker failed to start (python -m trainer.eval_worker){where}")

    def evaluate(self, policy: PolicySpec, suite: str, tasks: list[int], episodes: int) -> EvalResult:
        if episodes < 1 or (self.placements == "held-out" and episodes > len(EVAL_INIT)):
            raise EvalError(f"--eval-episodes must be 1-{len(EVAL_INIT)} (held-out init states "
                            f"{EVAL_INIT.start}-{EVAL_INIT.stop - 1}); "
                            "more need sampled placements")
        from sim_client.suites import get_suite

        s = get_suite(suite)
        max_steps = min(self.max_steps, s.max_steps) if self.max_steps else s.max_steps
        self._start()
        per_worker: list[list[dict]] = [[] for _ in self.workers]
        jid = 0
        for pos, t in enumerate(tasks):
            for e in range(episodes):
                # fixed job -> worker assignment; every episode starts from its own init state
                # in a freshly reset env, so the outcome does not depend on the worker anyway
                start = ({"init_index": -1, "placement_seed": placement_seed(self.seed, t, e)}
                         if self.placements == "sampled" else {"init_index": EVAL_INIT[e]})
                per_worker[jid % len(self.workers)].append({
                    "id": jid, "policy": policy.to_json(), "suite": suite, "task_index": t,
                    **start, "max_steps": max_steps, "fast_render": self.fast_render})
                jid += 1
        results: dict[int, dict] = {}
        errors: list[str] = []
        waiting = {}  # worker -> how many of its jobs have not answered yet
        for w in self.workers:
            if not w.alive:
                errors.append(f"evaluation worker {w.index} exited")
                continue
            for job in per_worker[w.index]:
                w.send({"job": job})
            waiting[w] = len(per_worker[w.index])
        while any(waiting.values()):
            worker, kind, msg = self.pool.next_event()
            if kind == "exit" and waiting.get(worker):
                errors.append(f"evaluation worker {worker.index} exited")
                waiting[worker] = 0
            elif kind == "message" and waiting.get(worker):
                waiting[worker] -= 1
                if "error" in msg:
                    errors.append(msg["error"])
                else:
                    results[msg["result"]["id"]] = msg["result"]
        if errors:
            raise EvalError(f"evaluation failed: {errors[0]}")
        episodes_out, per_task = [], {}
        jobs = sorted((j for w in per_worker for j in w), key=lambda j: j["id"])
        for t in tasks:
            for job in jobs:
                if job["task_index"] == t:
                    r = results[job["id"]]
                    episodes_out.append({"task": t, "init": job["init_index"],
                                         **({"placement": job["placement_seed"]} if "placement_seed" in job else {}),
                                         "success": r["success"],
                                         "steps": r["steps"], "status": r["status"],
                                         "actions_sha256": r["actions_sha256"]})
            wins = [e["success"] for e in episodes_out if e["task"] == t]
            per_task[t] = sum(wins) / len(wins)
        mean = sum(e["success"] for e in episodes_out) / max(1, len(episodes_out))
        return EvalResult(mean, per_task, episodes_out)

    def close(self) -> None:
        if self.pool is not None:
            self.pool.stop(timeout=30)
        for log in self.logs:
            log.close()
        self.pool, self.logs = None, []

