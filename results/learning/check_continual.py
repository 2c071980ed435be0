"""The continual experiment's four requirements (LoRA BWT 0 with the replay check, FFT mean
BWT < 0, LoRA FWT >= FFT FWT per suite, LoRA mean FWT >= 0.5), read from a results.json.

    PYTHONPATH=. python results/learning/check_continual.py results/learning/continual/results.json
"""
import json, sys
from sim_client.stats import format_rate
d = json.load(open(sys.argv[1]))
M, S = d["methods"], d["suites"]
for name, m in M.items():
    diag = [m["success_counts"][i][i] for i in range(len(S))]
    print(name, "FWT", [round(x, 2) for x in m["fwt"]], "mean", round(m["fwt_mean"], 3), "| BWT", m["bwt"], "mean",
          None if m["bwt_mean"] is None else round(m["bwt_mean"], 3), "| stages", m["stages_done"])
    print("   F_k:", "; ".join(f"{s} {format_rate(*c)}" for s, c in zip(S, diag) if c))
    print("   matrix:", m["success_counts"])
l, f = M["lora"], M["fft"]
print("LoRA BWT exactly 0 + replay check:", all(b == 0.0 for b in l["bwt"][1:]),
      all(c["identical_actions"] for c in l["replay_checks"]), len(l["replay_checks"]))
print("FFT mean BWT < 0:", f["bwt_mean"] is not None and f["bwt_mean"] < 0)
print("LoRA FWT >= FFT FWT on suites:", sum(a >= b for a, b in zip(l["fwt"], f["fwt"])), "of", len(S))
print("LoRA mean FWT >= 0.5:", l["fwt_mean"] >= 0.5)
