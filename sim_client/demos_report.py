"""Per-task generation reports: report.json and report.md in the output folder."""
from __future__ import annotations

import json
import os
import time
from dataclasses import asdict
from pathlib import Path

from sim_client.demos import TaskResult

TARGET_RATE = 0.8  # issue 3: >= 80% of attempts succeed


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


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_reports(out: Path, results: list[TaskResult], command: str) -> tuple[Path, Path]:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    created = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    doc = {"command": command, "created": created, "totals": totals(results),
           "tasks": report_rows(results)}
    json_path, md_path = out / "report.json", out / "report.md"
    _atomic_write(json_path, json.dumps(doc, indent=1) + "\n")
    _atomic_write(md_path, markdown(results, command, created))
    return json_path, md_path


def _reasons(r: TaskResult, n: int = 3) -> str:
    if r.error:
        return r.error
    top = sorted(r.failures.items(), key=lambda kv: -kv[1])[:n]
    return "; ".join(f"{reason} (x{count})" for reason, count in top) or "no failure reason recorded"


def markdown(results: list[TaskResult], command: str, created: str) -> str:
    t = totals(results)
    lines = [
        "# tail-demos report", "",
        f"Command: `{command}`", "",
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
