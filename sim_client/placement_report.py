"""`tail-sim placements`: how far wide placements move the target, and whether the expert copes.

For each task: N layouts from the benchmark's own sampler (placement seeds of the run seed,
as `tail-sim run --placements sampled` draws them) and N from the widened one (`--placements
wide`), the target object's start (sim_client.events.goal_target) read from the simulator
after the reset's settling; the std per axis of each, their ratio, which objects' widened
regions the table's edge clipped, and, with `expert`, the scripted expert's success on the
wide layouts (camera-less) with a Wilson 95% interval.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from sim_client.run_pool import placement_seed
from sim_client.stats import rate_record


def _target_starts(env, seeds: list[int], scale: float) -> np.ndarray:
    from sim_client.events import goal_target, position
    from sim_client.expert.geometry import Scene

    starts = []
    for s in seeds:
        env.reset_sampled(s, scale)
        scene = Scene(env.libero_env)
        starts.append(position(scene, goal_target(scene).target)[:2])
    return np.asarray(starts)


def task_report(suite, task_index: int, layouts: int, scale: float, seed: int, expert: bool,
                say: Callable[[str], None] = lambda _: None) -> dict:
    from sim_client.env import TaskEnv
    from sim_client.placements import Start, widened_regions

    task = suite.tasks[task_index]
    seeds = [placement_seed(seed, task_index, e) for e in range(layouts)]
    env = TaskEnv(task, cameras=False)
    try:
        default = _target_starts(env, seeds, 1.0)
        wide = _target_starts(env, seeds, scale)
        row = {
            "task_index": task_index, "name": task.name, "layouts": layouts, "scale": scale,
            "placement_seeds": [seeds[0], seeds[-1]],
            "target_std_default_m": [round(float(v), 4) for v in default.std(0)],
            "target_std_wide_m": [round(float(v), 4) for v in wide.std(0)],
            "std_ratio": [round(float(w / d), 2) if d > 0 else None for w, d in zip(wide.std(0), default.std(0))],
            "clipped": [r.object for r in widened_regions(env.libero_env, scale) if r.clipped],
        }
        say(f"task {task_index}: target std default {row['target_std_default_m']} m, wide {row['target_std_wide_m']} m")
        if expert:
            from sim_client.expert.scripted import ScriptedExpert

            wins = 0
            for k, s in enumerate(seeds):
                ep = ScriptedExpert(task, seed=k).run(env, Start(placement_seed=s, placement_scale=scale),
                                                      suite.max_steps)
                wins += bool(ep.success)
            row["expert"] = rate_record(wins, layouts)
            say(f"task {task_index}: expert {wins}/{layouts} on the wide layouts")
    finally:
        env.close()
    return row


def placement_report(suite, tasks: list[int], layouts: int, scale: float, seed: int, expert: bool,
                     say: Callable[[str], None] = lambda _: None) -> dict:
    return {"suite": suite.name, "scale": scale, "layouts": layouts, "seed": seed,
            "tasks": [task_report(suite, t, layouts, scale, seed, expert, say) for t in tasks]}


def format_table(report: dict) -> str:
    lines = [f"placements x{report['scale']:g}, {report['layouts']} layouts per task (run seed {report['seed']})",
             "task  target std default (x, y) m   wide (x, y) m     ratio        expert on wide   clipped"]
    for r in report["tasks"]:
        e = r.get("expert")
        ex = f"{e['successes']}/{e['episodes']} [{e['ci95'][0]:.0%}-{e['ci95'][1]:.0%}]" if e else "-"
        lines.append(f"{r['task_index']:>4}  {str(r['target_std_default_m']):28} {str(r['target_std_wide_m']):17} "
                     f"{str(r['std_ratio']):12} {ex:16} {', '.join(r['clipped']) or '-'}")
    return "\n".join(lines)
