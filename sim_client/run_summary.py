"""The summary of a `tail-sim run`: per task and overall, success with its Wilson 95% interval,
steps and latency, and the statuses that are not policy results; and its printed table."""
from __future__ import annotations

from typing import TYPE_CHECKING, Any

from toolbox.percentile import p50_p99
from sim_client.episode import EVALUATED, EpisodeReport
from sim_client.stats import format_rate, rate_record

if TYPE_CHECKING:
    from sim_client.run_pool import EpisodeJob, RunConfig


def _aggregate(reports: list[EpisodeReport]) -> dict[str, Any]:
    evaluated = [r for r in reports if r.status in EVALUATED]
    latencies = [x for r in reports for x in r.latencies_ms]
    p50, p99 = p50_p99(latencies, 3)
    n = len(evaluated)
    wins = sum(r.success for r in evaluated)
    return {
        "episodes": len(reports),
        "evaluated": n,
        "successes": wins,
        "success_rate": round(wins / n, 4) if n else None,
        "success_ci95": rate_record(wins, n)["ci95"],
        "mean_steps": round(sum(r.steps for r in evaluated) / n, 1) if n else None,
        "latency_p50_ms": p50,
        "latency_p99_ms": p99,
        "not_evaluated": len(reports) - n,
        "statuses": dict(sorted({s: sum(r.status == s for r in reports)
                                 for s in {r.status for r in reports}}.items())),
    }


def summarize(config: RunConfig, suite, tasks: list[int], jobs: list[EpisodeJob],
              reports: list[EpisodeReport], interrupted: bool) -> dict[str, Any]:
    per_task = []
    for t in tasks:
        row = _aggregate([r for r in reports if r.task_index == t])
        per_task.append({"task_index": t, "name": suite.tasks[t].name, **row})
    versions = sorted({r.adapter_version for r in reports if r.adapter_version})
    answered_by = list(dict.fromkeys(who for r in reports for who in r.answered_by))
    return {
        "suite": config.suite, "adapter_id": config.adapter,
        "expected_adapter_version": config.expected_version, "adapter_versions_seen": versions,
        "answered_by": answered_by,
        "base_fingerprint": config.base_fingerprint, "adapter_fingerprint": config.adapter_fingerprint,
        "namespace": config.namespace,
        "max_steps": config.max_steps, "seed": config.seed, "mcap_dir": config.mcap_dir,
        "interrupted": interrupted, "tasks": per_task, "overall": _aggregate(reports),
        "episodes": [dict(r.to_dict(), episode=j.episode) for j, r in zip(jobs, reports)],
    }


def format_table(summary: dict[str, Any]) -> str:
    def num(x, fmt):
        return "-" if x is None else format(x, fmt)

    head = (f"{'task':>4}  {'name':<44} {'episodes':>8} {'success [Wilson 95%]':>24} {'mean steps':>10} "
            f"{'p50 ms':>8} {'p99 ms':>8} {'not eval':>8}")
    answered = ", ".join(summary["answered_by"]) or "nobody"
    lines = [f"suite {summary['suite']}, adapter {summary['adapter_id']} (answered by {answered}), "
             f"max {summary['max_steps']} steps",
             head, "-" * len(head)]
    rows = [(str(t["task_index"]), t["name"][:44], t) for t in summary["tasks"]]
    rows.append(("all", "", summary["overall"]))
    for key, name, r in rows:
        rate = format_rate(r["successes"], r["evaluated"]) if r["evaluated"] else "-"
        lines.append(f"{key:>4}  {name:<44} {r['episodes']:>8} {rate:>24} "
                     f"{num(r['mean_steps'], '.1f'):>10} {num(r['latency_p50_ms'], '.2f'):>8} "
                     f"{num(r['latency_p99_ms'], '.2f'):>8} {r['not_evaluated']:>8}")
    other = {s: n for s, n in summary["overall"]["statuses"].items() if s not in EVALUATED}
    stopped = other.pop("interrupted", 0)  # Ctrl-C is the operator's, not a server or run problem
    parts = [", ".join(f"{n} {s}" for s, n in other.items()) + " (server or run problems, not policy failures)"
             ] if other else []
    parts += [f"{stopped} interrupted (stopped by Ctrl-C, not policy failures)"] if stopped else []
    if parts:
        lines.append("not evaluated: " + "; ".join(parts))
    return "\n".join(lines)
