"""The continual experiment's requirements, read from a results.json; exits 1 if any fails.

  - LoRA BWT exactly 0 after every stage, with the replay check (earlier suites' adapter files
    re-run acting identically to the evaluation that gave their FWT) present and passing;
  - FFT mean BWT < 0;
  - LoRA FWT > FFT FWT on every suite, the 95% intervals apart on at least one;
  - LoRA mean FWT >= 0.5.

    .venv/bin/python results/learning/check_continual.py results/learning/continual/results.json
"""
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repository, for sim_client.stats

from sim_client.stats import format_rate, wilson_interval  # noqa: E402


def stage_counts(method: dict) -> list:
    """(successes, episodes) of each suite at the end of its own stage (the FWT evaluations)."""
    return [method["success_counts"][i][i] for i in range(len(method["success_counts"]))]


def requirements(d: dict) -> list[tuple[str, bool]]:
    lora, fft = d["methods"]["lora"], d["methods"]["fft"]
    checks = lora.get("replay_checks") or []
    apart = []
    for a, b in zip(stage_counts(lora), stage_counts(fft)):
        if a and b:
            (la, ha), (lb, hb) = wilson_interval(*a), wilson_interval(*b)
            apart.append(la > hb or lb > ha)
    return [
        ("LoRA BWT exactly 0 after every stage", all(b == 0.0 for b in lora["bwt"][1:] if b is not None)),
        (f"LoRA replay check: {len(checks)} re-runs, all acting identically",
         bool(checks) and all(c["identical_actions"] for c in checks)),
        ("FFT mean BWT < 0", fft["bwt_mean"] is not None and fft["bwt_mean"] < 0),
        ("LoRA FWT > FFT FWT on every suite", all(a > b for a, b in zip(lora["fwt"], fft["fwt"]))),
        ("LoRA's and FFT's FWT intervals apart on at least one suite", any(apart)),
        ("LoRA mean FWT >= 0.5", lora["fwt_mean"] >= 0.5),
    ]


def main(path: str) -> int:
    d = json.loads(Path(path).read_text())
    for name, m in d["methods"].items():
        print(name, "FWT", [round(x, 2) for x in m["fwt"]], "mean", round(m["fwt_mean"], 3), "| BWT", m["bwt"], "mean",
              None if m["bwt_mean"] is None else round(m["bwt_mean"], 3), "| stages", m["stages_done"])
        print("   F_k:", "; ".join(f"{s} {format_rate(*c)}" for s, c in zip(d["suites"], stage_counts(m)) if c))
    failed = 0
    for text, ok in requirements(d):
        print(f"{'PASS' if ok else 'FAIL'}  {text}")
        failed += not ok
    return 1 if failed else 0


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: check_continual.py RESULTS.json")
    sys.exit(main(sys.argv[1]))
