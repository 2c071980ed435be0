"""tail-bench overfit: can an adapter reproduce its own demonstrations, closed loop?

  tail-bench overfit --suite spatial --task 0 --demos 40 --epochs 16 --json
  tail-bench overfit --data data/learning --suite spatial --task 0 --demos 40   # existing demos

Trains one adapter (`tail-train adapt`, its own process, from the shipped base by default)
on one task's training demonstrations, then runs the policy in LIBERO from exactly the init
states those demonstrations started from (in-process, the trainer's local back end) and
counts successes. This separates "the recipe cannot fit the data" from "it fits but does
not generalise": a policy that fails here has a learning bug or too little capacity/training.
Without --data the demonstrations are recorded first (`tail-demos generate`, one extra for
validation). With --json the last stdout line is the result, success with its Wilson 95%.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from toolbox import command_line
from trainer.quickstart import SHIPPED_BASE

ROOT = Path(__file__).resolve().parent.parent


def build_parser() -> argparse.ArgumentParser:
    p = command_line.parser("tail-bench overfit", __doc__)
    p.add_argument("--suite", default="spatial", help="suite of the task")
    p.add_argument("--task", type=int, default=0, help="task index within the suite")
    p.add_argument("--demos", type=int, default=40, help="training demonstrations (and episodes: one per demo)")
    p.add_argument("--data", type=Path, default=None,
                   help="existing demonstrations (DIR/<suite>/*.hdf5); default: record them into --work-dir")
    p.add_argument("--base", type=Path, default=SHIPPED_BASE, help="the frozen base")
    p.add_argument("--method", default="lora", help="adapter kind or baseline (as tail-train adapt --method)")
    p.add_argument("--epochs", type=int, default=16, help="training epochs")
    p.add_argument("--adapter-lr", type=float, default=2e-3, help="learning rate of the adapter")
    p.add_argument("--batch-size", type=int, default=8, help="segments per optimizer step")
    p.add_argument("--max-steps", type=int, default=None, help="stop training after N optimizer steps (smoke runs)")
    p.add_argument("--episode-steps", type=int, default=None, help="step limit per episode (default: the suite's)")
    p.add_argument("--threads", type=int, default=None, help="torch threads for training (default: all cores)")
    p.add_argument("--work-dir", type=Path, default=Path("runs/overfit"), help="demos, adapter and logs go here")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object, the last stdout line")
    return p


def _tool(name: str) -> str:
    local = Path(sys.executable).parent / name
    return str(local) if local.exists() else name


def _run(cmd: list[str], log: Path) -> None:
    with open(log, "a") as f:
        f.write("$ " + " ".join(cmd) + "\n")
        f.flush()
        res = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, cwd=ROOT)
    if res.returncode != 0:
        tail = log.read_text().strip().splitlines()[-1:] or ["no output"]
        raise RuntimeError(f"{Path(cmd[0]).name} {cmd[1]} failed ({res.returncode}): {tail[0]}; see {log}")


def _train_inits(data: Path, suite: str, task: int, limit: int) -> tuple[Path, list[int]]:
    """The task's demo file and the init states of its (first `limit`) training demos."""
    import h5py

    from sim_client.suites import get_task

    name = get_task(suite, task).name
    path = data / suite / f"{name}_demo.hdf5"
    if not path.is_file():
        raise RuntimeError(f"no demonstrations of {suite} task {task} at {path}")
    with h5py.File(path, "r") as f:
        keys = [k.decode() if isinstance(k, bytes) else k for k in f["mask/train"][()]] if "mask/train" in f else list(f["data"])
        keys = sorted(keys, key=lambda k: int(k.split("_")[1]))[:limit]
        return path, [int(f["data"][k].attrs["init_index"]) for k in keys]


def _episodes(base: Path, adapter: Path, suite: str, task: int, inits: list[int], max_steps: int | None) -> list[dict]:
    from sim_client.env import TaskEnv
    from sim_client.episode import LocalPolicy, run_episode
    from sim_client.suites import get_suite, get_task

    policy = LocalPolicy.from_files(str(base), str(adapter))
    env = TaskEnv(get_task(suite, task), cameras=True, camera_size=policy.cfg.image_size, fast_render=True)
    steps = max_steps or get_suite(suite).max_steps
    out = []
    try:
        for init in inits:
            report = run_episode(env, policy, init, steps)
            out.append({"init": init, "success": bool(report.success), "steps": report.steps})
            print(f"init {init}: {'success' if report.success else 'failure'} in {report.steps} steps",
                  file=sys.stderr, flush=True)
    finally:
        env.close()
    return out


def run(args: argparse.Namespace) -> dict:
    from sim_client.stats import rate_record

    work = args.work_dir
    work.mkdir(parents=True, exist_ok=True)
    log = work / "overfit.log"
    t0 = time.perf_counter()
    data = args.data
    if data is None:
        data = work / "data"
        _run([_tool("tail-demos"), "generate", "--suite", args.suite, "--tasks", str(args.task),
              "--demos", str(args.demos + 1), "--valid", "1", "--workers", "1", "--fast-render",
              "--out-dir", str(data)], log)
    demo_s = time.perf_counter() - t0
    _, inits = _train_inits(data, args.suite, args.task, args.demos)
    adapters = work / "adapters"
    train = [_tool("tail-train"), "adapt", "--base", str(args.base), "--suite", args.suite, "--method", args.method,
             "--data", str(data), "--out-dir", str(adapters), "--epochs", str(args.epochs),
             "--adapter-lr", str(args.adapter_lr), "--batch-size", str(args.batch_size),
             "--max-demos", str(args.demos), "--val-demos", "1", "--augment-geometry", "shift", "--no-progress",
             "--json", "--force"]  # a re-run with the same --work-dir retrains its own adapter
    train += ["--max-steps", str(args.max_steps)] if args.max_steps else []
    train += ["--threads", str(args.threads)] if args.threads else []
    t1 = time.perf_counter()
    _run(train, log)
    train_s = time.perf_counter() - t1
    metrics = json.loads(log.read_text().strip().splitlines()[-1]).get("metrics", {})
    t2 = time.perf_counter()
    episodes = _episodes(args.base, adapters / f"{args.suite}.safetensors", args.suite, args.task, inits,
                         args.episode_steps)
    wins = sum(e["success"] for e in episodes)
    return {"benchmark": "overfit", "suite": args.suite, "task": args.task, "method": args.method,
            "demos": len(inits), "epochs": args.epochs, "base": str(args.base),
            "success": rate_record(wins, len(episodes)), "episodes": episodes,
            "train_action_error": metrics.get("train_action_error"), "val_action_error": metrics.get("val_action_error"),
            "seconds": {"demos": round(demo_s, 1), "train": round(train_s, 1),
                        "episodes": round(time.perf_counter() - t2, 1)}}


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.demos < 1 or args.epochs < 1:
        print("tail-bench overfit: --demos and --epochs must be >= 1", file=sys.stderr)
        return 2
    try:
        result = run(args)
    except RuntimeError as exc:
        print(f"tail-bench overfit: {exc}", file=sys.stderr)
        return 1
    s = result["success"]
    print(f"{args.suite} task {args.task}, {result['demos']} demos, {args.epochs} epochs ({args.method}): "
          f"{s['successes']}/{s['episodes']} on the demos' own init states, Wilson 95% {s['ci95']}")
    if args.json:
        command_line.print_json(result)
    return 0
