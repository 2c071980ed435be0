"""Measure the scripted expert's success per task, camera-less (one process, no images).

    python -m sim_client.expert.check --suite spatial --inits 0,17,33 [--tasks 0,3] [--json]

Prints one JSON line per task: suite, task, attempts, successes, mean_len, seconds,
instruction and the failure reasons. (`tail-demos generate --no-images` is the full
pipeline; this is the quick check used while developing the expert.)
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--suite", required=True)
    ap.add_argument("--tasks", default=None, help="e.g. 0,3,5-7 (default: all)")
    ap.add_argument("--inits", default="0,17,33", help="init-state indices (default 0,17,33)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    from sim_client.env import TaskEnv
    from sim_client.expert.scripted import ScriptedExpert
    from sim_client.suites import SuiteError, get_suite, parse_task_list

    try:
        suite = get_suite(args.suite)
        tasks = parse_task_list(args.suite, args.tasks)
        inits = [int(x) for x in args.inits.split(",")]
    except (SuiteError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for ti in tasks:
        task = suite.tasks[ti]
        env = TaskEnv(task, cameras=False)
        expert = ScriptedExpert(task, seed=args.seed)
        t0 = time.time()
        lengths, fails, ok = [], [], 0
        try:
            for i in inits:
                ep = expert.run(env, i, suite.max_steps)
                ok += int(ep.success)
                lengths.append(ep.steps)
                if not ep.success:
                    fails.append(f"{i}: {ep.reason}")
        finally:
            env.close()
        print(json.dumps({
            "suite": args.suite, "task": ti, "attempts": len(inits), "successes": ok,
            "mean_len": round(float(np.mean(lengths)), 1), "seconds": round(time.time() - t0, 1),
            "instruction": task.language, "failures": fails,
        }), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
