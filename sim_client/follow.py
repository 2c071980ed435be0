"""`tail-sim follow`: does the hand follow the objects? Least-squares fits over a run's episodes.

Per task, over the episodes whose events (sim_client.events) have the event:
  grasp    the hand's position at the first commanded close against the target's start
  release  the hand's position at the release against the destination's position at that
           moment (a destination pushed on the way counts where it is)
per axis (x, y): slope, intercept, R2 and a bootstrap 95% interval of the slope (seeded
percentile bootstrap over episodes). A policy that replays one path whatever the layout
has slope ~0; one that goes where the objects are has slope ~1. With `expert`, the
scripted expert runs on the same layouts (init index or placement seed) and its figures
are fitted the same way.
"""

from __future__ import annotations

import inspect
import json
from pathlib import Path
from typing import Any, Callable

import numpy as np

from sim_client.episode import EVALUATED  # the statuses that are policy results

RESAMPLES = 2000
AXES = ("x", "y")
EVENTS = ("grasp", "release")


class FollowError(ValueError):
    """Bad input for `tail-sim follow` (one-line message)."""


def fit_line(x: Any, y: Any, resamples: int = RESAMPLES, seed: int = 0) -> dict[str, Any]:
    """y = slope * x + intercept by least squares, R², and the 2.5/97.5 percentiles of
    the slope over `resamples` bootstrap resamples of the points (resamples whose x do
    not vary are skipped). Figures are None where the points cannot give them."""
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    n = int(len(x))
    out: dict[str, Any] = {"slope": None, "intercept": None, "r2": None, "slope_ci95": None, "n": n}
    if n < 2:
        return out
    dx, dy = x - x.mean(), y - y.mean()
    sxx = float(dx @ dx)
    if sxx <= 1e-18 * n:
        return out  # every x the same: no slope to fit
    slope = float(dx @ dy) / sxx
    intercept = float(y.mean() - slope * x.mean())
    syy = float(dy @ dy)
    residual = y - (slope * x + intercept)
    out.update(slope=round(slope, 4), intercept=round(intercept, 5),
               r2=round(1.0 - float(residual @ residual) / syy, 4) if syy > 0 else None)
    if n >= 3 and resamples > 0:
        idx = np.random.default_rng(seed).integers(0, n, size=(resamples, n))
        xb, yb = x[idx], y[idx]
        bx, by = xb - xb.mean(axis=1, keepdims=True), yb - yb.mean(axis=1, keepdims=True)
        var = (bx * bx).sum(axis=1)
        ok = var > 1e-18 * n
        if ok.any():
            slopes = (bx * by).sum(axis=1)[ok] / var[ok]
            lo, hi = np.percentile(slopes, [2.5, 97.5])
            out["slope_ci95"] = [round(float(lo), 4), round(float(hi), 4)]
    return out


def event_points(events: dict[str, Any] | None) -> dict[str, tuple[list[float], list[float]]]:
    """{event: (where it should follow, where the hand was)} for the events present."""
    if not events:
        return {}
    out = {}
    grasp, release = events.get("grasp"), events.get("release")
    if grasp and events.get("target_start"):
        out["grasp"] = (events["target_start"], grasp["hand"])
    if release and release.get("destination"):
        out["release"] = (release["destination"], release["hand"])
    return out


def load_episodes(paths: list[str]) -> list[dict[str, Any]]:
    """The episode rows of `tail-sim run` summaries, each with its summary's suite."""
    rows = []
    for path in paths:
        p = Path(path)
        if not p.is_file():
            raise FollowError(f"no such file: {path}")
        try:
            summary = json.loads(p.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise FollowError(f"{path} is not a JSON file: {str(e).splitlines()[0]}") from None
        episodes = summary.get("episodes") if isinstance(summary, dict) else None
        if not isinstance(episodes, list):
            raise FollowError(f"{path} is not a tail-sim run summary (no episodes list)")
        for row in episodes:
            if isinstance(row, dict) and "task_index" in row:
                rows.append({**row, "suite": row.get("suite") or summary.get("suite", "")})
    return rows


def _task_key(row: dict[str, Any], one_suite: bool) -> str:
    return str(row["task_index"]) if one_suite else f"{row['suite']}/{row['task_index']}"


def follow_figures(rows: list[dict[str, Any]], resamples: int = RESAMPLES, seed: int = 0) -> dict[str, Any]:
    """{task key: {"suite", "task_index", "episodes", "grasp": {axis: fit}, "release": {axis: fit}}}."""
    rows = [r for r in rows if r.get("status", "success") in EVALUATED]
    one_suite = len({r["suite"] for r in rows}) <= 1
    tasks: dict[str, Any] = {}
    for row in sorted(rows, key=lambda r: (r["suite"], int(r["task_index"]))):
        key = _task_key(row, one_suite)
        task = tasks.setdefault(key, {"suite": row["suite"], "task_index": int(row["task_index"]),
                                      "episodes": 0, "points": {e: [] for e in EVENTS}})
        task["episodes"] += 1
        for event, pair in event_points(row.get("events")).items():
            task["points"][event].append(pair)
    for task in tasks.values():
        points = task.pop("points")
        for event in EVENTS:
            pairs = points[event]
            task[event] = {axis: fit_line([s[i] for s, _ in pairs], [h[i] for _, h in pairs], resamples, seed)
                           for i, axis in enumerate(AXES)}
    return tasks


def _layout(row: dict[str, Any]) -> tuple:
    seed = row.get("placement_seed")
    return (row["suite"], int(row["task_index"]), int(row.get("init_index", -1)),
            None if seed is None else int(seed), float(row.get("placement_scale") or 1.0))


def _resetter(env: Any, init_index: int, seed: int | None, scale: float) -> Callable[[], Any]:
    if seed is None:
        return lambda: env.reset(init_index)
    if scale == 1.0:
        return lambda: env.reset_sampled(seed)
    if "scale" not in inspect.signature(env.reset_sampled).parameters:
        raise FollowError(f"placement scale {scale:g}: this TaskEnv.reset_sampled has no scale")
    return lambda: env.reset_sampled(seed, scale=scale)


def expert_episodes(rows: list[dict[str, Any]], expert_seed: int = 0,
                    say: Callable[[str], None] | None = None) -> list[dict[str, Any]]:
    """The scripted expert on each distinct layout of `rows` (camera-less), with its events."""
    from sim_client.env import TaskEnv
    from sim_client.events import TrackedEnv
    from sim_client.expert.scripted import ScriptedExpert
    from sim_client.suites import get_suite

    layouts = list(dict.fromkeys(_layout(r) for r in rows if r.get("status", "success") in EVALUATED))
    out = []
    for suite_name, task_index in dict.fromkeys((s, t) for s, t, *_ in layouts):
        suite = get_suite(suite_name)
        spec = suite.tasks[task_index]
        expert = ScriptedExpert(spec, seed=expert_seed)
        env = TaskEnv(spec, cameras=False)
        try:
            for _, _, init, seed, scale in (lay for lay in layouts if lay[:2] == (suite_name, task_index)):
                tracked = TrackedEnv(env, layout=_resetter(env, init, seed, scale))
                # the expert's own seed stream is keyed by this number; the layout comes from `layout`
                ep = expert.run(tracked, init if seed is None else seed, suite.max_steps)
                out.append({"suite": suite_name, "task_index": task_index, "init_index": init,
                            "placement_seed": seed, "placement_scale": scale,
                            "status": "success" if ep.success else "policy_failure",
                            "success": bool(ep.success), "steps": int(ep.steps), "events": tracked.events()})
                if say is not None:
                    where = f"init {init}" if seed is None else f"placement {seed}"
                    say(f"expert task {task_index} {where}: {'success' if ep.success else ep.reason}, "
                        f"{ep.steps} steps")
        finally:
            env.close()
    return out


def follow_report(paths: list[str], expert: bool = False, resamples: int = RESAMPLES, seed: int = 0,
                  expert_seed: int = 0, say: Callable[[str], None] | None = None) -> dict[str, Any]:
    """What `tail-sim follow --json` prints. Raises FollowError on bad input."""
    if resamples < 0:
        raise FollowError(f"resamples must be >= 0, got {resamples}")
    rows = load_episodes(paths)
    if not any(event_points(r.get("events")) for r in rows if r.get("status", "success") in EVALUATED):
        raise FollowError(f"no evaluated episode with a grasp or release event in {', '.join(paths)} "
                          f"(a summary from a tail-sim run that recorded events is needed)")
    report: dict[str, Any] = {"summaries": [str(p) for p in paths], "resamples": resamples, "seed": seed,
                              "tasks": follow_figures(rows, resamples, seed)}
    if expert:
        done = expert_episodes(rows, expert_seed, say)
        report["expert"] = {"seed": expert_seed, "episodes": len(done),
                            "successes": sum(e["success"] for e in done),
                            "tasks": follow_figures(done, resamples, seed)}
    return report


def _figure(fit: dict[str, Any] | None) -> str:
    if not fit or fit["slope"] is None:
        return f"{(fit or {}).get('n', 0):>3}  {'-':<23} {'-':>6}"
    ci = fit["slope_ci95"]
    interval = f"[{ci[0]:.2f}, {ci[1]:.2f}]" if ci else "[-]"
    r2 = "-" if fit["r2"] is None else f"{fit['r2']:.2f}"
    return f"{fit['n']:>3}  {fit['slope']:>6.2f} {interval:<16} {r2:>6}"


def format_table(report: dict[str, Any]) -> str:
    """Slope [bootstrap 95%] and R2 per task, event and axis; the expert's beside them."""
    expert = (report.get("expert") or {}).get("tasks")
    head = f"{'task':>8}  {'event':<8} {'axis':<4} {'n':>3}  {'slope [95% CI]':<23} {'R2':>6}"
    if expert is not None:
        head += f"   | expert {'n':>3}  {'slope [95% CI]':<23} {'R2':>6}"
    lines = [head, "-" * len(head)]
    for key, task in report["tasks"].items():
        for event in EVENTS:
            for axis in AXES:
                line = f"{key:>8}  {event:<8} {axis:<4} {_figure(task[event][axis])}"
                if expert is not None:
                    line += f"   |        {_figure((expert.get(key) or {}).get(event, {}).get(axis))}"
                lines.append(line)
    lines.append("slope: hand position against the target's start (grasp) or the destination's "
                 "position (release); ~0 ignores the layout, ~1 follows it")
    if expert is not None:
        e = report["expert"]
        lines.append(f"expert: scripted, seed {e['seed']}, same layouts: {e['successes']}/{e['episodes']} succeeded")
    return "\n".join(lines)
