"""tail-train: base models, per-suite adapters, baselines, and the continual curriculum.

  tail-train init      --preset small --out base.safetensors
  tail-train pretrain  --suite kitchen --data DEMOS --preset small --out-dir runs/base
  tail-train adapt     --base runs/base/base.safetensors --suite spatial --method lora --data DEMOS --out-dir adapters/
  tail-train continual --suites spatial,goal --methods lora,fft --data DEMOS --out-dir runs/cl --base runs/base/base.safetensors
  tail-train plot-actions --base B --adapter adapters/spatial.safetensors --demos FILE.hdf5 --demo 45 --out-dir plots/
  tail-train probe-layout --base B --data data/wide --suite spatial --tasks 0,1
  tail-train pretrain-vision --init-base B --set waypoint_weight=2 --suite spatial --data data/wide --out-dir runs/v

Data parallel: torchrun --nproc_per_node=2 -m trainer <subcommand> ... (gloo on CPU, NCCL on GPU).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from toolbox.command_line import add_log_json, log_json, parser, print_json, run, subparser
from policy.config import PRESETS, parse_overrides

EXIT_USAGE = 2


def _train_args(p: argparse.ArgumentParser, epochs: int) -> None:
    g = p.add_argument_group("training (paper appendix B.3 defaults)")
    g.add_argument("--epochs", type=int, default=epochs, help=f"epochs per stage (default {epochs})")
    g.add_argument("--batch-size", type=int, default=16, help="global batch size, split across ranks (default 16)")
    g.add_argument("--lr", type=float, default=1e-4, help="peak learning rate")
    g.add_argument("--adapter-lr", type=float, default=None,
                   help="lr of the frozen-base methods (TAIL adapters, FPF), which train a few small "
                        "tensors and usually want a larger step than full fine-tuning (default: --lr)")
    g.add_argument("--weight-decay", type=float, default=0.1, help="AdamW weight decay")
    g.add_argument("--warmup-steps", type=int, default=500,
                   help="linear warm-up steps (capped at a fifth of a shorter run); then linear decay")
    g.add_argument("--grad-clip", type=float, default=1.0, help="clip the global gradient norm to this")
    g.add_argument("--max-steps", type=int, default=None, help="stop a stage after N optimizer steps (smoke runs)")
    g.add_argument("--precision", choices=("auto", "bf16", "fp32"), default="auto",
                   help="bf16 autocast or fp32; auto = bf16 for wide models (paper preset, GPU), fp32 for small")
    g.add_argument("--no-augment", action="store_true", help="turn off the image augmentations")
    g.add_argument("--augment-geometry", choices=("affine", "shift", "crop", "none"), default="affine",
                   help="affine: the paper's rotation (15 deg) + translation (10%%); shift: random shifts of up to "
                        "8 px, about a tenth of the cost on CPU; crop: shifts of up to 3 px (a random crop, as "
                        "robomimic's); none: colour jitter and erasing only, every object left where the camera saw it")
    g.add_argument("--train-path", choices=("segments", "windows"), default="segments",
                   help="segments: consecutive targets, each frame encoded once per epoch and every target "
                        "decoded over the window tail-serve holds (default); windows: every 8-step window, "
                        "loss on each of its steps")
    g.add_argument("--seed", type=int, default=0, help="batch order, augmentation and initialisation seed")
    g.add_argument("--num-workers", type=int, default=0, help="DataLoader worker processes (default 0)")
    g.add_argument("--threads", type=int, default=None,
                   help="torch threads per process (default: torch's, one per core); on a shared or "
                        "busy machine 1 is several times faster than 2 (measured at load 5: 2.7 steps/s with 1, under 0.5 with 2)")
    g.add_argument("--no-progress", action="store_true", help="no tqdm progress bars")
    d = p.add_argument_group("data")
    d.add_argument("--max-tasks", type=int, default=None, help="use only the first N tasks of each suite")
    d.add_argument("--max-demos", type=int, default=None, help="use only the first N training demos per task")
    d.add_argument("--val-demos", type=int, default=10, help="validation demos per task (default 10, the paper's)")
    d.add_argument("--window-stride", type=int, default=1,
                   help="start a training window every K steps (default 1 = every step; K > 1 for short runs)")
    d.add_argument("--cache-mb", type=int, default=1024, help="in-memory image cache per dataset (default 1024 MiB)")


def build_parser() -> argparse.ArgumentParser:
    ap = parser("tail-train", __doc__)
    sub = ap.add_subparsers(dest="cmd", required=True)
    examples = {line.split()[1]: line.strip() for line in __doc__.splitlines() if line.startswith("  tail-train ")}

    def command(name: str, help: str) -> argparse.ArgumentParser:
        p = subparser(sub, name, help, f"{help}\n\n  {examples[name]}" if name in examples else help)
        p.add_argument("--json", action="store_true",
                       help="print the result (artefact paths and final metrics) as one JSON object, the last stdout line")
        add_log_json(p)
        return p

    p = command("init", "write a randomly initialised base, or one from real CLIP/GPT-2 weights")
    p.add_argument("--preset", default="small", choices=sorted(PRESETS), help="model preset")
    p.add_argument("--clip", default=None, metavar="DIR", help="local Hugging Face CLIP folder (config.json + model.safetensors)")
    p.add_argument("--gpt2", default=None, metavar="DIR", help="local Hugging Face GPT-2 folder whose blocks fit the decoder")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a PolicyConfig field")
    p.add_argument("--seed", type=int, default=0, help="initialisation seed")
    p.add_argument("--out", required=True, help="output file, e.g. base.safetensors")

    p = command("pretrain", "pretrain a base on a suite (paper: kitchen)")
    p.add_argument("--suite", default="kitchen", help="suite whose demonstrations pretrain the base")
    p.add_argument("--data", required=True, help="demonstrations: DIR/<suite>/*.hdf5 (or DIR/*.hdf5)")
    p.add_argument("--preset", default="small", choices=sorted(PRESETS), help="model preset")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a PolicyConfig field")
    p.add_argument("--init-base", default=None, help="start from this base instead of a random one")
    p.add_argument("--towers", choices=("auto", "frozen", "train"), default="auto",
                   help="the image and text towers during pretraining: frozen with LoRA (the paper's way, for "
                        "CLIP towers) or trained; auto: frozen only when the towers came from CLIP (tail-train init --clip)")
    p.add_argument("--out-dir", required=True, help="output folder; writes base.safetensors and pretrain.json")
    _train_args(p, epochs=100)

    p = command("adapt", "train one suite's adapter (or a baseline's checkpoint)")
    p.add_argument("--base", required=True, help="the frozen base (base.safetensors)")
    p.add_argument("--suite", required=True, help="suite to adapt to")
    p.add_argument("--method", required=True, help="lora, prefix, bottleneck, roboadapter, a+b+..., fft, fpf, er, ewc, packnet")
    p.add_argument("--data", required=True, help="demonstrations: DIR/<suite>/*.hdf5 (or DIR/*.hdf5)")
    p.add_argument("--out-dir", required=True, help="adapter folder; writes <suite>.safetensors atomically")
    p.add_argument("--name", default=None, help="file name stem / adapter id (default: the suite)")
    p.add_argument("--force", action="store_true",
                   help="replace an existing OUT_DIR/NAME.safetensors (without it, an existing file is an error "
                        "before any training: a tail-serve watching the folder would swap to the new file)")
    p.add_argument("--init-from", default=None, help="previous stage's adapter (or checkpoint for baselines)")
    p.add_argument("--save-every", type=int, default=None,
                   help="also write the file every K epochs, and keep each such snapshot as OUT_DIR/snapshots/NAME-eEEE.safetensors")
    p.add_argument("--score-every", type=int, default=1,
                   help="score the epoch (validation loss, action error, input reliance) every K epochs and at the last")
    p.add_argument("--replay-suites", default="", help="ER: earlier suites whose demos fill the replay buffer")
    p.add_argument("--vision-steps", type=int, default=0,
                   help="first train the adapter's image-tower weights on single frames of its tasks, where the hand "
                        "will grasp and release, for N steps (trainer/vision_stage.py; needs a base with a "
                        "WaypointHead); default 0: none")
    p.add_argument("--vision-lr", type=float, default=1e-3, help="peak learning rate of that stage (default 1e-3)")
    _train_args(p, epochs=100)

    p = command("plot-actions", "predicted vs demonstrated actions along one demo (PNGs + JSON)")
    p.add_argument("--base", required=True, help="the base (base.safetensors)")
    p.add_argument("--adapter", default=None, help="adapter file (default: the base alone)")
    p.add_argument("--demos", required=True, help="a LIBERO-layout hdf5 file")
    p.add_argument("--demo", type=int, default=0, help="demo number (the i of data/demo_i; default 0)")
    p.add_argument("--out-dir", required=True, help="folder for actions_{translation,rotation,gripper}.png and actions.json")

    p = command("probe-layout", "can the base's image features tell where each task's target object starts?")
    p.add_argument("--base", required=True, help="the base (base.safetensors)")
    p.add_argument("--data", required=True, help="demonstrations: DIR/<suite>/*.hdf5 (wide placements vary most)")
    p.add_argument("--suite", required=True, help="the suite of the demonstrations")
    p.add_argument("--tasks", default=None, help="task indices (default: every file's)")

    p = command("pretrain-vision", "the base's image tower taught, on single frames, where the hand will grasp "
                                   "and release (trainer/vision_stage.py); the rest of the base is kept")
    p.add_argument("--init-base", required=True, help="the base to start from (base.safetensors)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="a training-time PolicyConfig field, e.g. waypoint_weight=2 to give the base a WaypointHead")
    p.add_argument("--suite", required=True, help="suite of the demonstrations")
    p.add_argument("--data", required=True, help="demonstrations: DIR/<suite>/*.hdf5")
    p.add_argument("--out-dir", required=True, help="output folder: base.safetensors and vision_history.json")
    p.add_argument("--steps", type=int, default=2000, help="optimizer steps (default 2000)")
    p.add_argument("--batch-frames", type=int, default=64, help="frames per step (default 64)")
    p.add_argument("--lr", type=float, default=1e-3, help="peak learning rate (default 1e-3)")
    p.add_argument("--augment-geometry", choices=("affine", "shift", "crop", "none"), default="crop",
                   help="warp of the augmentation (default crop: shifts of up to 3 px)")
    p.add_argument("--eval-every", type=int, default=250, help="validation every K steps (default 250)")
    p.add_argument("--val-demos", type=int, default=10, help="validation demos per task (default 10)")
    p.add_argument("--cache-mb", type=int, default=3000, help="in-memory image cache (default 3000 MiB)")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    p.add_argument("--seed", type=int, default=0, help="frame order and augmentation seed")

    p = command("continual", "the curriculum: sequential suites, evaluation, FWT/BWT, report")
    p.add_argument("--suites", required=True, help="comma-separated, in curriculum order")
    p.add_argument("--methods", required=True, help="comma-separated methods")
    p.add_argument("--data", required=True, help="demonstrations: DIR/<suite>/*.hdf5")
    p.add_argument("--out-dir", required=True, help="output folder: results.json, table.md, plots, per-stage files")
    p.add_argument("--base", default=None, help="base checkpoint (default OUT/base.safetensors)")
    p.add_argument("--eval-every", type=int, default=5, help="evaluate in simulation every K epochs (default 5)")
    p.add_argument("--eval-episodes", type=int, default=8,
                   help="episodes per task on held-out init states 40..; 0 = no simulation (default 8)")
    p.add_argument("--episode-steps", type=int, default=None, help="step limit per episode (default: the suite's)")
    p.add_argument("--workers", type=int, default=1, help="parallel simulation workers (default 1)")
    p.add_argument("--fast-render", action="store_true", help="simplified render meshes in evaluation")
    p.add_argument("--eval-placements", choices=("held-out", "sampled"), default="held-out",
                   help="held-out: init states 40-49 (default, at most 10 episodes per task); sampled: fresh "
                        "object layouts from the benchmark's placement sampler, seeded by --seed")
    p.add_argument("--packnet-finetune-epochs", type=int, default=None,
                   help="PackNet: epochs of fine-tuning after each pruning (default: a fifth of --epochs)")
    p.add_argument("--share-first-stage", action="store_true",
                   help="ER: take FFT's first stage (the same training: nothing to replay yet) from OUT/fft "
                        "instead of training it again; waits for it while an FFT run beside this one trains it")
    _train_args(p, epochs=100)
    return ap


def _train_config(args):
    from trainer.loop import TrainConfig
    return TrainConfig(epochs=args.epochs, batch_size=args.batch_size, lr=args.lr, adapter_lr=args.adapter_lr,
                       weight_decay=args.weight_decay,
                       warmup_steps=args.warmup_steps, grad_clip=args.grad_clip, max_steps=args.max_steps,
                       bf16={"auto": None, "bf16": True, "fp32": False}[args.precision],
                       seed=args.seed, num_workers=args.num_workers,
                       augment=not args.no_augment, progress=not args.no_progress, path=args.train_path,
                       augment_geometry=args.augment_geometry)


def _data_config(args):
    from trainer.data import DataConfig
    if args.window_stride < 1:
        raise ValueError("--window-stride must be >= 1")
    if args.val_demos < 0:
        raise ValueError("--val-demos must be >= 0")
    return DataConfig(max_tasks=args.max_tasks, max_demos=args.max_demos, image_cache_bytes=args.cache_mb << 20,
                      stride=args.window_stride, val_demos=args.val_demos)


def _vision_config(args):
    """adapt --vision-steps: the single-frame stage's settings (crop augmentation, its own seed)."""
    if not args.vision_steps:
        return None
    if args.vision_steps < 0:
        raise ValueError("--vision-steps must be >= 0")
    from trainer.vision_stage import VisionStageConfig
    return VisionStageConfig(steps=args.vision_steps, lr=args.vision_lr, seed=args.seed,
                             eval_every=max(1, min(250, args.vision_steps)))


def _pretrain_vision(args) -> int:
    import torch

    from policy.checkpoint import load_base, save_base
    from trainer.commands import with_overrides
    from trainer.data import DataConfig
    from trainer.vision_stage import VisionStageConfig, run_vision_stage, save_history

    for name in ("steps", "batch_frames", "eval_every"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1")
    if args.threads is not None:
        if args.threads < 1:
            raise ValueError("--threads must be >= 1")
        torch.set_num_threads(args.threads)
    out = Path(args.out_dir)
    model = with_overrides(load_base(args.init_base)[0], parse_overrides(args.set))
    cfg = VisionStageConfig(steps=args.steps, batch_frames=args.batch_frames, lr=args.lr,
                            augment_geometry=args.augment_geometry, eval_every=args.eval_every, seed=args.seed)
    history = run_vision_stage(model, args.data, args.suite,
                               DataConfig(val_demos=args.val_demos, image_cache_bytes=args.cache_mb << 20), cfg,
                               say=lambda line: print(line, file=sys.stderr, flush=True))
    out.mkdir(parents=True, exist_ok=True)
    fp = save_base(out / "base.safetensors", model)
    save_history(history, out / "vision_history.json")
    print(f"wrote {out / 'base.safetensors'} (fingerprint {fp})")
    if args.json:
        print_json({"artefact": str(out / "base.safetensors"), "fingerprint": fp, "history": history})
    return 0


def _check(args) -> None:
    for name in ("epochs", "batch_size", "score_every"):
        if getattr(args, name, 1) is not None and getattr(args, name, 1) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1")
    if getattr(args, "eval_every", 1) < 1:
        raise ValueError("--eval-every must be >= 1")


def _run(args) -> int:
    from trainer import commands
    from trainer.distributed import init_from_env, shutdown

    if args.cmd == "init":
        fp = commands.run_init(args.preset, parse_overrides(args.set), Path(args.out), args.seed,
                               clip=args.clip, gpt2=args.gpt2)
        print(f"wrote {args.out} (fingerprint {fp})")
        if args.json:
            print_json({"artefact": str(args.out), "fingerprint": fp})
        return 0
    if args.cmd == "plot-actions":
        from trainer.action_plot import run_plot_actions
        res = run_plot_actions(Path(args.base), Path(args.adapter) if args.adapter else None, Path(args.demos),
                               args.demo, Path(args.out_dir))
        print(f"mean |error| {res['mean_abs_error']}; wrote {', '.join(res['plots'])}")
        if args.json:
            print_json({"artefact": res["plots"], "mean_abs_error": res["mean_abs_error"]})
        return 0
    if args.cmd == "probe-layout":
        from sim_client.suites import parse_task_list
        from trainer.layout_probe import format_table, probe
        tasks = parse_task_list(args.suite, args.tasks) if args.tasks else None
        report = probe(args.base, args.data, args.suite, tasks, say=lambda line: print(line, file=sys.stderr, flush=True))
        print(format_table(report))
        if args.json:
            print_json(report)
        return 0
    if args.cmd == "pretrain-vision":
        return _pretrain_vision(args)
    _check(args)
    if args.threads is not None:
        if args.threads < 1:
            raise ValueError("--threads must be >= 1")
        import torch
        torch.set_num_threads(args.threads)
    info = init_from_env()
    try:
        if args.cmd == "pretrain":
            res = commands.run_pretrain(info, args.suite, args.data, args.preset, parse_overrides(args.set),
                                        Path(args.out_dir), _train_config(args), _data_config(args),
                                        Path(args.init_base) if args.init_base else None, args.towers)
            if info.is_main:
                print(f"wrote {Path(args.out_dir) / 'base.safetensors'} (fingerprint {res.get('fingerprint')})")
                if args.json:
                    print_json({"artefact": str(Path(args.out_dir) / "base.safetensors"), "fingerprint": res.get("fingerprint"),
                                "metrics": _final(res)})
        elif args.cmd == "adapt":
            path = commands.run_adapt(info, Path(args.base), args.suite, args.method, args.data, Path(args.out_dir),
                                      _train_config(args), _data_config(args),
                                      Path(args.init_from) if args.init_from else None, args.save_every,
                                      [s for s in args.replay_suites.split(",") if s.strip()], args.name,
                                      args.score_every, force=args.force, vision=_vision_config(args))
            if info.is_main:
                print(f"wrote {path}")
                if args.json:
                    from trainer.artefacts import artefact_metrics
                    print_json({"artefact": str(path), "metrics": artefact_metrics(path)})
        elif args.cmd == "continual":
            from trainer.continual import ContinualConfig, run_continual
            from trainer.methods import parse_methods
            out = Path(args.out_dir)
            base = Path(args.base) if args.base else out / "base.safetensors"
            if not base.exists():
                raise FileNotFoundError(f"no base model at {base}: pass --base F or run tail-train pretrain --out-dir {out}")
            suites = [s.strip() for s in args.suites.split(",") if s.strip()]
            if len(set(suites)) != len(suites) or not suites:
                raise ValueError(f"--suites must name distinct suites, got {args.suites!r}")
            cc = ContinualConfig(suites=suites, methods=parse_methods(args.methods), data=args.data, out=out, base=base,
                                 train=_train_config(args), data_cfg=_data_config(args), eval_every=args.eval_every,
                                 eval_episodes=args.eval_episodes, packnet_finetune_epochs=args.packnet_finetune_epochs,
                                 eval_placements=args.eval_placements, share_first_stage=args.share_first_stage)
            results = run_continual(cc, info, args.workers, args.episode_steps, args.fast_render,
                                    lambda m: commands.log(info, m))
            if info.is_main:
                print((out / "table.md").read_text())
                print(f"wrote {out / 'results.json'}, {out / 'table.md'}, {out / 'success.png'}, {out / 'loss.png'}")
                if args.json:
                    print_json({"artefact": str(out / "results.json"),
                                "metrics": {m: {"fwt_mean": r.get("fwt_mean"), "bwt_mean": r.get("bwt_mean")}
                                            for m, r in results.get("methods", {}).items()}})
                del results
    finally:
        shutdown(info)
    return 0


def _final(history: dict) -> dict:
    """The last epoch's value of every per-epoch list in a training history."""
    return {k: v[-1] for k, v in history.items() if isinstance(v, list) and v and not isinstance(v[-1], (list, dict))}


def _main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    log_json("tail-train", args.log_json)
    from adapters.file import AdapterFileError
    from policy.checkpoint import CheckpointError
    from trainer.artefacts import StateError
    from trainer.data import DataError
    from trainer.evaluate import EvalError
    from trainer.methods import MethodError

    try:
        return _run(args)
    except (DataError, MethodError, CheckpointError, AdapterFileError, StateError, EvalError,
            FileNotFoundError, FileExistsError, ValueError) as exc:
        print(f"tail-train {args.cmd}: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"tail-train {args.cmd}: interrupted; a re-run resumes from the last finished evaluation", file=sys.stderr)
        return 130


def main(argv: list[str] | None = None) -> int:
    return run(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
