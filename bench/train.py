"""tail-bench train: training throughput and peak memory per method at one batch size.

  tail-bench train --preset small --json
  tail-bench train --methods lora,fft --paths segments --steps 10 --threads 1   # two methods, one path

Each method runs in its own fresh process (so its peak resident memory is its own), on
the same synthetic LIBERO-layout demos (128 x 128 views), with the same optimizer,
augmentations and autocast setting as `tail-train`, once per training path:
  windows   every 8-step window, loss on each of its steps (the paper's way)
  segments  24 consecutive targets with the 7 steps before them, each frame encoded
            once and every target decoded over the window tail-serve holds
Reported per (method, path): samples/s (windows or segments), supervised_steps_per_s
(loss terms), demo_steps_per_s (how fast an epoch goes: one window per demo step, or
one target), frames encoded per second, peak RSS, trainable parameters, each method's
ratios to FFT (the paper: LoRA needs 23% less memory) and segments over windows.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from toolbox.command_line import parser
from policy.config import PRESETS
from toolbox.hardware import cpu_model

DEFAULT_METHODS = "fft,lora,prefix,bottleneck,roboadapter,lora+prefix+bottleneck,fpf,er,ewc,packnet"


def _child(args) -> dict:
    import torch

    from policy.config import preset
    from policy.model import TAILPolicy
    from trainer.data import DataConfig, collate, load_suite, training_data
    from trainer.distributed import DistInfo
    from trainer.loop import TrainConfig, plan_epoch
    from trainer.methods import parse_method
    from trainer.stage import method_state, train_stage
    from trainer.synthetic import write_suite

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    spec = parse_method(args.child)
    model = TAILPolicy(preset(args.preset))
    device = torch.device(args.device)
    model.to(device)
    info, dcfg = DistInfo(device=device), DataConfig()
    cuda = device.type == "cuda"
    segments = args.path == "segments"
    with tempfile.TemporaryDirectory() as tmp:
        shape = dict(n_tasks=2, n_demos=6, steps=48) if segments else dict(n_tasks=2, n_demos=3, steps=24)
        write_suite(Path(tmp), "bench", **shape, image_size=model.cfg.image_size)
        write_suite(Path(tmp), "old", **shape, image_size=model.cfg.image_size, seed=1)
        tasks, old = load_suite(tmp, "bench", dcfg), load_suite(tmp, "old", dcfg)
        train = training_data(tasks, "train", dcfg, args.path)
        cfg = TrainConfig(batch_size=args.batch_size, bf16={"auto": None, "bf16": True, "fp32": False}[args.precision],
                          progress=False, warmup_steps=1)
        state, _ = method_state(spec, model)
        # measure the steady state: with a method state, a later stage, after an earlier one's
        # end (untrained) put its state in memory (EWC: a Fisher and anchor; PackNet: owners)
        index = 1 if state is not None else 0
        if state is not None:
            first = train_stage(spec, model, 0, tasks, train, cfg, info, state=state)
            first.finetune(epochs=0)  # PackNet: the prune
            first.finish(n_batches=1)
        stage = train_stage(spec, model, index, tasks, train, cfg, info, data_cfg=dcfg, replay_tasks=old,
                            state=state)
        learner, loop, replay = stage.learner, stage.loop, stage.loop.replay
        data = loop.data
        batches = plan_epoch(len(train), cfg.batch_size, 0, 0, len(replay) if replay else 0)
        batches = [b for b in batches if len(b) == cfg.batch_size]
        raws = [collate([data[i] for i in batches[j % len(batches)]]) for j in range(args.warmup + args.steps)]
        model.train()
        for j in range(args.warmup):
            loop.train_step(raws[j], 0, j, cfg.batch_size, 0)
        if cuda:   # kernels run asynchronously: time what they did, not what was queued
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        for j in range(args.warmup, args.warmup + args.steps):
            loop.train_step(raws[j], 0, j, cfg.batch_size, 0)
        if cuda:
            torch.cuda.synchronize()
        seconds = time.perf_counter() - t0
    peak_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    timed = raws[args.warmup:]
    targets = sum(int(r["mask"].sum()) for r in timed)       # supervised (loss) terms
    demo_steps = targets if segments else sum(len(r["mask"]) for r in timed)  # one window per demo step
    frames = sum(r["images"].shape[0] * r["images"].shape[1] for r in timed)
    return {"method": spec.name, "path": args.path, "samples_per_s": round(args.batch_size * args.steps / seconds, 3),
            "supervised_steps_per_s": round(targets / seconds, 2), "demo_steps_per_s": round(demo_steps / seconds, 2),
            "frames_per_s": round(frames / seconds, 1),
            "step_s": round(seconds / args.steps, 4), "peak_rss_mib": round(peak_kib / 1024, 1),
            "device": str(device), **({"peak_cuda_mib": round(torch.cuda.max_memory_allocated() / 2**20, 1)} if cuda else {}),
            "trainable_params": sum(p.numel() for p in learner.params),
            "total_params": sum(p.numel() for p in model.parameters()) + (
                sum(p.numel() for p in learner.aset.parameters()) if learner.aset is not None else 0)}


def build_parser() -> argparse.ArgumentParser:
    ap = parser("tail-bench train", __doc__)
    ap.add_argument("--preset", default="small", choices=sorted(PRESETS), help="model preset")
    ap.add_argument("--methods", default=DEFAULT_METHODS, help=f"comma-separated (default {DEFAULT_METHODS})")
    ap.add_argument("--batch-size", type=int, default=None, help="windows per step (default 16 small, 2 paper)")
    ap.add_argument("--paths", default="windows,segments",
                    help="training paths to measure side by side (default windows,segments); a segments step "
                         "takes batch-size / 4 segments, about the frames of a windows step")
    ap.add_argument("--steps", type=int, default=5, help="timed steps per method (default 5)")
    ap.add_argument("--warmup", type=int, default=2, help="untimed steps first (default 2)")
    ap.add_argument("--threads", type=int, default=None, help="torch threads per run (default: all cores)")
    ap.add_argument("--precision", choices=("auto", "bf16", "fp32"), default="auto",
                    help="as tail-train's --precision: auto = bf16 for wide models on a GPU, fp32 for small")
    ap.add_argument("--device", choices=("cpu", "cuda"), default="cpu",
                    help="where to train (cuda: peak GPU memory is reported as peak_cuda_mib)")
    ap.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--path", default="windows", help=argparse.SUPPRESS)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    args.threads = args.threads or os.cpu_count() or 1
    if args.batch_size is None:
        args.batch_size = 2 if args.preset == "paper" else 16
    if args.batch_size < 1 or args.steps < 1 or args.warmup < 0:
        print("tail-bench train: --batch-size and --steps must be >= 1, --warmup >= 0", file=sys.stderr)
        return 2
    if args.child:
        print(json.dumps(_child(args)))
        return 0
    from trainer.methods import MethodError, parse_methods

    try:
        methods = [m.name for m in parse_methods(args.methods)]
    except MethodError as exc:
        print(f"tail-bench train: {exc}", file=sys.stderr)
        return 2
    if "fft" not in methods:
        methods.insert(0, "fft")  # the baseline every ratio is relative to
    paths = [p.strip() for p in args.paths.split(",") if p.strip()]
    if not paths or any(p not in ("windows", "segments") for p in paths):
        print(f"tail-bench train: --paths takes windows and/or segments, got {args.paths!r}", file=sys.stderr)
        return 2
    rows = []
    for path in paths:
        batch = args.batch_size if path == "windows" else max(1, args.batch_size // 4)
        for m in methods:
            cmd = [sys.executable, "-m", "bench.train", "--child", m, "--path", path, "--preset", args.preset,
                   "--batch-size", str(batch), "--steps", str(args.steps), "--warmup", str(args.warmup),
                   "--threads", str(args.threads), "--precision", args.precision, "--device", args.device]
            res = subprocess.run(cmd, capture_output=True, text=True, cwd=str(Path(__file__).resolve().parent.parent))
            if res.returncode != 0:
                reason = (res.stderr.strip().splitlines() or ["no output"])[-1]
                print(f"tail-bench train: {m} ({path}) failed: {reason}", file=sys.stderr)
                return 1
            row = json.loads(res.stdout.strip().splitlines()[-1])
            row["batch_size"] = batch
            rows.append(row)
            print(f"{m:>24} {path:>8}: {row['demo_steps_per_s']:8.2f} demo steps/s  {row['supervised_steps_per_s']:8.1f} "
                  f"supervised/s  peak RSS {row['peak_rss_mib']:8.1f} MiB  trainable {row['trainable_params'] / 1e6:8.3f}M",
                  file=sys.stderr, flush=True)
    for path in paths:
        fft = next(r for r in rows if r["method"] == "fft" and r["path"] == path)
        for r in (r for r in rows if r["path"] == path):
            r["throughput_vs_fft"] = round(r["demo_steps_per_s"] / fft["demo_steps_per_s"], 3)
            r["memory_vs_fft"] = round(r["peak_rss_mib"] / fft["peak_rss_mib"], 3)
            r["memory_saving_vs_fft_pct"] = round(100 * (1 - r["memory_vs_fft"]), 1)
            if "peak_cuda_mib" in r and fft.get("peak_cuda_mib"):
                r["cuda_memory_vs_fft"] = round(r["peak_cuda_mib"] / fft["peak_cuda_mib"], 3)
                r["cuda_memory_saving_vs_fft_pct"] = round(100 * (1 - r["cuda_memory_vs_fft"]), 1)
    by = {(r["method"], r["path"]): r for r in rows}
    speedup = {m: round(by[(m, "segments")]["demo_steps_per_s"] / by[(m, "windows")]["demo_steps_per_s"], 2)
               for m in methods if (m, "segments") in by and (m, "windows") in by}
    out = {"benchmark": "train", "preset": args.preset, "batch_size": args.batch_size, "window": 8,
           "steps": args.steps, "warmup": args.warmup, "threads": args.threads, "cpu": cpu_model(),
           "precision": args.precision, "device": args.device,
           "baseline": "fft", "paths": paths, "segments_vs_windows_demo_steps": speedup, "methods": rows}
    if not args.json:
        print(f"{'method':>24} {'path':>8} {'demo steps/s':>12} {'supervised/s':>12} {'x FFT':>7} {'peak MiB':>9} {'x FFT':>7}")
        for r in rows:
            print(f"{r['method']:>24} {r['path']:>8} {r['demo_steps_per_s']:12.2f} {r['supervised_steps_per_s']:12.1f} "
                  f"{r['throughput_vs_fft']:7.2f} {r['peak_rss_mib']:9.1f} {r['memory_vs_fft']:7.2f}")
        for m, x in speedup.items():
            print(f"{m}: segments {x:.2f}x the windows path's demo steps per second")
    else:
        print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
