"""Turn `sim_client.expert.check` JSON lines into results/demos/report.md (success per task, all suites).

    python -m sim_client.expert.report results/demos/expert_check.jsonl [--notes FILE] > results/demos/report.md

Reads the lines `python -m sim_client.expert.check` prints (one per task) and writes the
markdown table, the per-suite counts and the list of tasks below the target with the
failure reasons the expert gave. `--notes FILE` inserts a hand-written paragraph (what
changed, what was measured separately) under the headline.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from sim_client.demos.report import TARGET_RATE

SUITE_ORDER = ["spatial", "goal", "object", "kitchen", "living_room", "study_room", "libero_10"]
COMMAND = """for s in spatial goal object living_room study_room libero_10 kitchen; do
  .venv/bin/python -m sim_client.expert.check --suite $s --inits 0,17,33
done > results/demos/expert_check.jsonl
.venv/bin/python -m sim_client.expert.report results/demos/expert_check.jsonl \\
  --notes results/demos/notes.md > results/demos/report.md"""


def load(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _sorted(rows: list[dict]) -> list[dict]:
    order = {s: i for i, s in enumerate(SUITE_ORDER)}
    return sorted(rows, key=lambda r: (order.get(r["suite"], 99), r["task"]))


def at_target(row: dict) -> bool:
    return row["attempts"] > 0 and row["successes"] / row["attempts"] >= TARGET_RATE


def _reasons(row: dict) -> str:
    return "; ".join(row["failures"]).replace("|", "/")


def render(rows: list[dict], notes: str = "") -> str:
    rows = _sorted(rows)
    n = len(rows)
    ok = [r for r in rows if at_target(r)]
    episodes = sum(r["attempts"] for r in rows)
    wins = sum(r["successes"] for r in rows)
    must = [r for r in rows if r["suite"] in ("spatial", "goal", "object")]
    must_ok = all(r["successes"] == r["attempts"] for r in must)
    out = [
        "# Scripted expert: success per task, all seven suites",
        "",
        "Command (one process, camera-less envs, expert seed 0, init states 0, 17 and 33 of each task):",
        "",
        "```",
        COMMAND,
        "```",
        "",
        f"**{len(ok)} of {n} tasks reach >= {TARGET_RATE:.0%} of attempts ({wins}/{episodes} episodes "
        f"succeeded).** spatial, goal and object: "
        + ("every task succeeded on every attempt." if must_ok else
           "not every task succeeded on every attempt (see below)."),
        "",
    ]
    if notes.strip():
        out += [notes.strip(), ""]
    out += [
        "| suite | # | instruction | attempts | successes | mean length | seconds | why it fails |",
        "|---|---:|---|---:|---:|---:|---:|---|",
    ]
    for r in rows:
        out.append(f"| {r['suite']} | {r['task']} | {r['instruction']} | {r['attempts']} | "
                   f"{r['successes']} | {r['mean_len']} | {r['seconds']} | {_reasons(r)} |")
    out += ["", "## Per suite", ""]
    for suite in [s for s in SUITE_ORDER if any(r["suite"] == s for r in rows)]:
        sr = [r for r in rows if r["suite"] == suite]
        out.append(f"- {suite}: {sum(at_target(r) for r in sr)}/{len(sr)} tasks >= {TARGET_RATE:.0%}, "
                   f"{sum(r['successes'] for r in sr)}/{sum(r['attempts'] for r in sr)} episodes")
    below = [r for r in rows if not at_target(r)]
    out += ["", f"## Below target (< {TARGET_RATE:.0%} of attempts): {len(below)}", ""]
    if not below:
        out.append("None.")
    for r in below:
        out.append(f"- {r['suite']} {r['task']} ({r['instruction']}): {r['successes']}/{r['attempts']}. "
                   f"{_reasons(r)}")
    return "\n".join(out) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("jsonl", type=Path)
    ap.add_argument("--notes", type=Path, default=None, help="markdown inserted under the headline")
    args = ap.parse_args(argv)
    notes = args.notes.read_text() if args.notes else ""
    sys.stdout.write(render(load(args.jsonl), notes))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
