"""tail-bench params: trainable parameters per method and adapter file sizes (paper table 4).

  tail-bench params                         # the small preset, as a table
  tail-bench params --preset paper --json   # the paper's model; the last stdout line is JSON
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import torch

from adapters import AdapterConfig, AdapterSet, adapter_tensor_shapes
from adapters.file import save_adapter
from toolbox import command_line
from policy.config import PRESETS, preset
from policy.model import TAILPolicy

METHODS = ("lora", "prefix", "bottleneck", "roboadapter")
# Paper table 4 (M parameters): CLIP, GPT-2, fusion + head, total.
PAPER = {"fft": (149.62, 21.78, 0.84, 172.24), "lora": (0.49, 0.69, 0.84, 2.02),
         "roboadapter": (1.29, 0.40, 0.84, 2.53), "bottleneck": (1.31, 0.40, 0.84, 2.55),
         "prefix": (0.58, 0.24, 0.84, 1.66)}


def _numel(shapes) -> int:
    n = 0
    for s in shapes:
        k = 1
        for d in s:
            k *= d
        n += k
    return n


def count_rows(model: TAILPolicy) -> dict[str, dict[str, int]]:
    """method -> {clip, gpt2, fusion_head, total} trainable parameter counts."""
    fusion_head = sum(p.numel() for m in (model.fusion, model.head) for p in m.parameters())
    clip = sum(p.numel() for m in (model.vision, model.text) for p in m.parameters())
    total = sum(p.numel() for p in model.parameters())
    rows = {"fft": {"clip": clip, "gpt2": sum(p.numel() for p in model.decoder.parameters()),
                    "fusion_head": fusion_head, "total": total}}
    for method in METHODS:
        shapes = adapter_tensor_shapes(model.cfg, AdapterConfig.from_method(method))
        trainable = {k: v for k, v in shapes.items() if not k.endswith(".lora.scale")}
        c = _numel(v for k, v in trainable.items() if not k.startswith("decoder."))
        g = _numel(v for k, v in trainable.items() if k.startswith("decoder."))
        rows[method] = {"clip": c, "gpt2": g, "fusion_head": fusion_head, "total": c + g + fusion_head}
    rows["fpf"] = {"clip": 0, "gpt2": 0, "fusion_head": fusion_head, "total": fusion_head}
    return rows


def file_sizes(model: TAILPolicy) -> dict[str, int]:
    sizes = {}
    with tempfile.TemporaryDirectory() as d:
        for method in METHODS:
            aset = AdapterSet(model, AdapterConfig.from_method(method))
            sizes[method] = save_adapter(Path(d) / f"{method}.safetensors", aset, "0" * 16, suite="bench")
    return sizes


def build_parser() -> argparse.ArgumentParser:
    ap = command_line.parser("tail-bench params", __doc__)
    ap.add_argument("--preset", default="small", choices=sorted(PRESETS), help="model preset")
    ap.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    torch.manual_seed(0)
    model = TAILPolicy(preset(args.preset))
    rows = count_rows(model)
    sizes = file_sizes(model)
    result = {"preset": args.preset, "total": rows["fft"]["total"],
              "trainable": {m: rows[m]["total"] for m in ("fft", "fpf", *METHODS)},
              "adapter_file_bytes": sizes, "rows": rows}
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"trainable parameters, preset {args.preset} (paper table 4 in brackets, paper preset only)")
    print(f"{'method':<12}{'CLIP':>16}{'GPT-2':>16}{'fusion+head':>16}{'total':>18}{'file':>12}")
    for m in ("fft", *METHODS, "fpf"):
        r, paper = rows[m], PAPER.get(m)
        cells = []
        for i, key in enumerate(("clip", "gpt2", "fusion_head", "total")):
            v = f"{r[key] / 1e6:.2f}M"
            if paper and args.preset == "paper":
                v += f" [{paper[i]:.2f}]"
            cells.append(v)
        size = f"{sizes[m] / 1e6:.2f} MB" if m in sizes else ""
        print(f"{m:<12}{cells[0]:>16}{cells[1]:>16}{cells[2]:>16}{cells[3]:>18}{size:>12}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
