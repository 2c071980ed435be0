"""What the quickstart prints at the end: stage timings, the hot-swap timeline read back from
the episodes' MCAP files, the success table, latency, and where the results are."""
from __future__ import annotations

import json
from pathlib import Path

TIMING_TOPIC = "/policy/timing"


def episode_timeline(mcap_dir: Path) -> list[dict]:
    """Per episode file: the runs of consecutive steps answered by one (adapter id, version)."""
    from mcap.reader import make_reader

    out = []
    for path in sorted(Path(mcap_dir).glob("*.mcap"), key=lambda p: p.stat().st_mtime):
        segments: list[dict] = []
        try:
            with open(path, "rb") as f:
                for _, channel, message in make_reader(f).iter_messages(topics=[TIMING_TOPIC]):
                    t = json.loads(message.data)
                    who = (t.get("adapter_id", "?"), t.get("adapter_version"))
                    if segments and (segments[-1]["adapter_id"], segments[-1]["version"]) == who:
                        segments[-1]["last_step"] = t["step"]
                    else:
                        segments.append({"adapter_id": who[0], "version": who[1], "first_step": t["step"], "last_step": t["step"]})
        except Exception as exc:  # a damaged file is reported, not fatal to the report
            segments = [{"adapter_id": f"unreadable ({type(exc).__name__})", "version": None, "first_step": 0, "last_step": 0}]
        out.append({"file": path.name, "segments": segments})
    return out


def _served_label(seg: dict) -> str:
    return "base" if seg["adapter_id"] == "base" else f"{seg['adapter_id']} v{seg['version']}"


def format_report(plan, live: dict) -> str:
    lines = ["", "=" * 78, "TAIL quickstart", "=" * 78, "stage timings (s; 0 = cached):"]
    lines += [f"  {k:<10} {v:8.1f}" for k, v in plan.timings.items()]
    lines.append("")
    lines.append("who answered each episode's steps (from the MCAP /policy/timing channel):")
    served: list[str] = []
    for ep in live["timeline"]:
        parts = [f"{_served_label(s)} [steps {s['first_step']}-{s['last_step']}]" for s in ep["segments"]]
        for s in ep["segments"]:
            if not served or served[-1] != _served_label(s):
                served.append(_served_label(s))
        lines.append(f"  {ep['file']}: " + ", then ".join(parts))
    lines.append("served, in order: " + " -> ".join(served) if served else "served: nothing recorded")
    summary = live["summary"]
    if summary:
        lines += ["", "success per task:"]
        for t in summary.get("tasks", []):
            lines.append(f"  task {t['task_index']} {t['name'][:46]:<46} {t['successes']}/{t['episodes']} "
                         f"mean steps {t.get('mean_steps') or 0:.0f}")
        o = summary.get("overall", {})
        lines.append(f"  all: {o.get('successes')}/{o.get('episodes')} episodes succeeded; statuses {o.get('statuses')}")
        lines.append(f"action latency seen by the client: p50 {o.get('latency_p50_ms')} ms, p99 {o.get('latency_p99_ms')} ms")
    failed: dict[str, int] = {}
    for r in live["rounds"]:  # every round, not just the last: a swap must not fail a request
        for s, n in (r.get("overall", {}).get("statuses") or {}).items():
            if s not in ("success", "policy_failure"):
                failed[s] = failed.get(s, 0) + n
    n_eps = sum(r.get("overall", {}).get("episodes", 0) for r in live["rounds"])
    lines.append(f"episodes over all {len(live['rounds'])} tail-sim rounds: {n_eps}; "
                 f"ended by a failed request (server gone, errors): {sum(failed.values())} {failed or ''}")
    lines += ["", "server adapter events:"] + [f"  {e}" for e in live["serve_events"] or ["none"]]
    lines += ["", "where things are:",
              f"  demonstrations   {plan.work / 'demos'}",
              f"  base             {plan.base}",
              f"  adapters         {plan.adapters} (versions kept in {plan.versions})",
              f"  episodes (MCAP)  {live['mcap_dir']}  (tail-sim inspect FILE, tail-sim video FILE --out F.gif)"]
    record = plan.base.parent / "pretrain.json"   # the base's per-epoch losses and action errors
    if record.is_file():
        lines.append(f"  base's training  {record}")
    return "\n".join(lines)
