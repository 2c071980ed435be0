"""Per-task generation reports: report.json and report.md in the output folder.

The folder's report covers every task ever generated into it: a run rewrites the rows of
the tasks it ran and keeps the earlier runs' rows (and commands) for the others, so
generating spatial, then kitchen into one folder leaves one report of both.
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict
from pathlib import Path

from toolbox.files import atomic_write_text
from sim_client.demos.generate import TaskResult
from sim_client.suites import SUITES

TARGET_RATE = 0.8  # a task is at target when >= 80% of its attempts succeed


def report_rows(results: list[TaskResult]) -> list[dict]:
    return [asdict(r) for r in results]


def totals(results: list[TaskResult]) -> dict:
    attempts = sum(r.attempts for r in results)
    successes = sum(r.successes for r in results)
    return {
        "tasks": len(results),
        "attempts": attempts,
        "successes": successes,
        "success_rate": successes / attempts if attempts else 0.0,
        "tasks_at_target": sum(r.attempts > 0 and r.success_rate >= TARGET_RATE for r in results),
        "target_rate": TARGET_RATE,
        "demos_written": sum(r.demos for r in results),
        "seconds": sum(r.seconds for r in results if r.status != "skipped"),
    }


def _earlier(json_path: Path, current: list[TaskResult]) -> tuple[list[TaskResult], list[str]]:
    """Rows (and commands) of the folder's earlier report for tasks this run did not touch;
    an unreadable earlier report contributes nothing (it is replaced, not merged)."""
    try:
        doc = json.loads(json_path.read_text())
    except (OSError, ValueError):
        return [], []
    if not isinstance(doc, dict):
        return [], []
    ran = {(r.suite, r.index, r.mode) for r in current}
    rows = []
    for row in doc.get("tasks", []):
        try:
            r = TaskResult(**row)
        except TypeError:
            continue
        if (r.suite, r.index, r.mode) not in ran:
            rows.append(r)
    commands = doc.get("commands") or ([doc["command"]] if doc.get("command") else [])
    return rows, [c for c in commands if isinstance(c, str)]


def _order(r: TaskResult) -> tuple:
    return (SUITES.index(r.suite) if r.suite in SUITES else len(SUITES), r.suite, r.index, r.mode)


def write_reports(out: Path, results: list[TaskResult], command: str) -> tuple[Path, Path]:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    created = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    json_path, md_path = out / "report.json", out / "report.md"
    earlier, commands = _earlier(json_path, results)
    rows = sorted(earlier + list(results), key=_order)
    commands = [c for c in commands if c != command] + [command] if earlier else [command]
    doc = {"command": command, "commands": commands, "created": created, "totals": totals(rows),
           "tasks": report_rows(rows)}
    atomic_write_text(json_path, json.dumps(doc, indent=1) + "\n")
    atomic_write_text(md_path, markdown(rows, commands, created))
    return json_path, md_path


def _reasons(r: TaskResult, n: int = 3) -> str:
    if r.error:
        return r.error
    top = sorted(r.failures.items(), key=lambda kv: -kv[1])[:n]
    return "; ".join(f"{reason} (x{count})" for reason, count in top) or "no failure reason recorded"


def markdown(results: list[TaskResult], commands: list[str], created: str) -> str:
    t = totals(results)
    runs = ([f"Command: `{commands[0]}`"] if len(commands) == 1 else
            ["Commands (the runs into this folder, oldest first):", ""] + [f"- `{c}`" for c in commands])
    lines = [
        "# tail-demos report", "",
        *runs, "",
        f"Created {created}. Success rate = successful expert episodes / attempts; mean length "
        "is over successful episodes (steps after the 5 settle steps of each reset). Status "
        "`skipped` = finished by an earlier run (its numbers are that run's).", "",
        f"**{t['tasks']} tasks, {t['successes']} / {t['attempts']} attempts succeeded "
        f"({100 * t['success_rate']:.1f}%); {t['tasks_at_target']} of {t['tasks']} tasks at "
        f">= {100 * TARGET_RATE:.0f}%; {t['demos_written']} demonstrations written.**", "",
        "| suite | # | task | attempts | successes | rate | mean length | seconds | demos (train/valid) | status |",
        "|---|---:|---|---:|---:|---:|---:|---:|---|---|",
    ]
    for r in results:
        demos = f"{r.demos} ({r.train}/{r.valid})" if r.mode == "images" else "-"
        lines.append(
            f"| {r.suite} | {r.index} | {r.task} | {r.attempts} | {r.successes} | "
            f"{100 * r.success_rate:.0f}% | {r.mean_length:.0f} | {r.seconds:.0f} | {demos} | {r.status} |")
    below = [r for r in results if r.attempts == 0 or r.success_rate < TARGET_RATE]
    lines += ["", f"## Below target (< {100 * TARGET_RATE:.0f}% of attempts succeed): {len(below)}", ""]
    for r in below:
        lines.append(f"- {r.suite} {r.index} `{r.task}`: {r.successes}/{r.attempts} — {_reasons(r)}")
    if not below:
        lines.append("None.")
    return "\n".join(lines) + "\n"
