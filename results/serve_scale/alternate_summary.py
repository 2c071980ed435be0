"""Every run of results/serve_scale/alternate.sh against the fleet bar; exit 1 if an "after" run misses it.

    .venv/bin/python results/serve_scale/alternate_summary.py results/serve_scale/alternate/<stamp>

Reads <folder>/before_<k>.json and after_<k>.json (`tail-bench serve --scale --json` output)
and prints one row per run, in the order they ran: cold p50/p99, Zipf over single, failed
requests, RSS over base + budget, the longest adapter-load queue wait and load, the CPU. The bar:
0 failed, cold p50 <= 30 ms, cold p99 <= 100 ms, Zipf over single >= 0.6, RSS over budget
<= 200 MB, in every run.
"""
from __future__ import annotations

import json
import re
import sys
from pathlib import Path

BAR = (("failed", lambda v: v == 0, "== 0"), ("cold_p50_ms", lambda v: v <= 30, "<= 30"),
       ("cold_p99_ms", lambda v: v <= 100, "<= 100"), ("zipf_over_single", lambda v: v >= 0.6, ">= 0.6"),
       ("rss_over_budget_mb", lambda v: v <= 200, "<= 200"))


def misses(run: dict) -> list[str]:
    out = []
    for key, ok, bound in BAR:
        value = run.get(key)
        if value is None or not ok(value):
            out.append(f"{key} {value} (bar {bound})")
    return out


def main(argv: list[str]) -> int:
    if len(argv) != 1 or not Path(argv[0]).is_dir():
        print("usage: alternate_summary.py FOLDER (before_<k>.json and after_<k>.json inside)", file=sys.stderr)
        return 2
    runs = []
    for path in Path(argv[0]).glob("*.json"):
        found = re.fullmatch(r"(before|after)_(\d+)\.json", path.name)
        if found:
            try:
                data = json.loads(path.read_text())
            except ValueError as exc:
                data = {"unreadable": str(exc)}
            runs.append((int(found.group(2)), found.group(1) == "after", found.group(1), data))
    runs.sort()
    if not runs:
        print(f"no before_<k>.json / after_<k>.json in {argv[0]}", file=sys.stderr)
        return 2
    print(f"{'run':<9} {'cold p50':>8} {'cold p99':>8} {'zipf/1':>7} {'failed':>6} {'rss over':>8} "
          f"{'load wait max':>13} {'load max':>8}  cpu")
    failed_after = 0
    for k, _, label, run in runs:
        cells = [run.get(key) for key in ("cold_p50_ms", "cold_p99_ms", "zipf_over_single", "failed",
                                          "rss_over_budget_mb", "load_queue_wait_max_ms", "load_max_ms")]
        text = [("-" if v is None else str(v)) for v in cells]
        print(f"{label + '_' + str(k):<9} {text[0]:>8} {text[1]:>8} {text[2]:>7} {text[3]:>6} {text[4]:>8} "
              f"{text[5]:>13} {text[6]:>8}  {run.get('cpu', '-')}")
        missed = misses(run)
        if missed:
            first = f"; {run['failures'][:1]}" if run.get("failures") else ""
            print(f"          misses: {'; '.join(missed)}{first}")
            failed_after += label == "after"
    afters = sum(1 for _, after, _, _ in runs if after)
    print(f"after: {afters - failed_after} of {afters} runs meet the bar")
    return 0 if afters and not failed_after else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
