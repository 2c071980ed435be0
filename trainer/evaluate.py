"""Success rates in simulation on the held-out init states (LIBERO init states 40-49).

Parallel worker processes (trainer/eval_worker.py) run the episodes through
sim_client's environment wrapper and its local policy back end; they live for the whole
run so the LIBERO environments they build are reused. Episode e of a task always starts
from init state 40 + e in a freshly reset env, so re-running an evaluation with the same
files reproduces it exactly (per-episode action digests show it).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path

from sim_client.env import EVAL_INIT  # the held-out init states, never used for demonstrations
from sim_client.run_pool import placement_seed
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


class _Worker:
    def __init__(self, index: int, log_path: Path | None = None):
        env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), OMP_NUM_THREADS="1")
        env.pop("RANK", None), env.pop("WORLD_SIZE", None), env.pop("LOCAL_RANK", None)
        if log_path is not None:
            log_path.parent.mkdir(parents=True, exist_ok=True)
        self.log = open(log_path, "a") if log_path is not None else subprocess.DEVNULL
        self.proc = subprocess.Popen([sys.executable, "-m", "trainer.eval_worker"], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=self.log, text=True,
                                     env=env, cwd=str(Path(__file__).resolve().parent.parent))
        self.index = index

    def messages(self):
        for line in self.proc.stdout:
            if line.startswith(PREFIX):
                yield json.loads(line[len(PREFIX):])

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                self.proc.stdin.close()
                self.proc.wait(timeout=30)
            except (OSError, subprocess.TimeoutExpired):
                self.proc.kill()
                self.proc.wait()
        if self.log is not subprocess.DEVNULL:
            self.log.close()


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
        self.workers: list[_Worker] = []
        self.streams: list = []

    def _start(self) -> None:
        if self.workers:
            return
        for i in range(self.n_workers):
            w = _Worker(i, self.log_path)
            stream = w.messages()
            first = next(stream, None)
            if not first or not first.get("ready"):
                where = f"; see {self.log_path}" if self.log_path else ""
                raise EvalError(f"an evaluation worker failed to start (python -m trainer.eval_worker){where}")
            self.workers.append(w)
            self.streams.append(stream)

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

        def run(i: int) -> None:
            w, stream = self.workers[i], self.streams[i]
            for job in per_worker[i]:
                w.proc.stdin.write(json.dumps({"job": job}) + "\n")
            w.proc.stdin.flush()
            for _ in per_worker[i]:
                msg = next(stream, None)
                if msg is None:
                    errors.append(f"evaluation worker {i} exited")
                    return
                if "error" in msg:
                    errors.append(msg["error"])
                else:
                    results[msg["result"]["id"]] = msg["result"]

        threads = [threading.Thread(target=run, args=(i,)) for i in range(len(self.workers))]
        for th in threads:
            th.start()
        for th in threads:
            th.join()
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
        for w in self.workers:
            w.close()
        self.workers, self.streams = [], []


def match_tasks(suite: str, instructions: list[str], indices: list[int]) -> list[int]:
    """Suite task index of each demonstration file (its own tail_task_index, else by instruction)."""
    from sim_client.suites import get_suite

    s = get_suite(suite)
    norm = lambda x: " ".join(x.lower().replace(",", " ").split())  # noqa: E731
    by_text = {norm(t.language): t.index for t in s.tasks}
    out = []
    for text, idx in zip(instructions, indices):
        if 0 <= idx < len(s.tasks):
            out.append(idx)
        elif norm(text) in by_text:
            out.append(by_text[norm(text)])
        else:
            raise EvalError(f"no task of suite {suite!r} has the instruction {text!r}")
    return out
