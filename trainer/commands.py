"""The work behind each `tail-train` subcommand (argument parsing lives in trainer/cli.py)."""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import torch

from adapters.file import load_adapter
from adapters.merge import merge_lora
from policy.checkpoint import load_base, save_base
from policy.config import preset
from policy.model import TAILPolicy
from trainer import artefacts as art
from trainer.baselines.ewc import OnlineEWC
from trainer.baselines.packnet import PackNet
from trainer.data import DataConfig, WindowDataset, load_suite
from trainer.distributed import DistInfo, barrier
from trainer.loop import Engine, TrainConfig, consolidate_ewc
from trainer.methods import parse_method, pretrain_learner, stage_learner


def log(info: DistInfo, msg: str) -> None:
    if info.is_main:
        print(msg, file=sys.stderr, flush=True)


def build_model(preset_name: str, overrides: dict, seed: int) -> TAILPolicy:
    torch.manual_seed(seed)
    return TAILPolicy(preset(preset_name, **overrides))


def run_init(preset_name: str, overrides: dict, out: Path, seed: int, clip: str | None = None,
             gpt2: str | None = None) -> str:
    """A random base, or one whose towers come from local CLIP / GPT-2 folders (then --init-base it)."""
    from policy.pretrained import load_clip, load_gpt2
    from policy.tokenizer import CLIPTokenizer

    model = build_model(preset_name, overrides, seed)
    loaded = []
    if clip:
        if (Path(clip) / "vocab.json").is_file() and (Path(clip) / "merges.txt").is_file():
            model.tokenizer = CLIPTokenizer.from_folder(clip, model.cfg.text_context)
        loaded += [f"clip:{t}" for t in load_clip(model, clip)]
    if gpt2:
        load_gpt2(model, gpt2)
        loaded.append("gpt2")
    trained = "random initialisation" + (f", pretrained {'+'.join(loaded)}" if loaded else "")
    return save_base(out, model, extra_meta={"preset": preset_name, "trained": trained})


def run_pretrain(info: DistInfo, suite: str, data: str, preset_name: str, overrides: dict, out: Path,
                 cfg: TrainConfig, data_cfg: DataConfig, init_base: Path | None = None) -> dict:
    """The paper's pretraining: CLIP towers frozen with trainable LoRA, the rest learnable.

    The towers' LoRA is merged into the base at the end, so base.safetensors is a plain
    TAILPolicy that every later stage (and tail-serve) uses as is.
    """
    tasks = load_suite(data, suite, data_cfg)
    if init_base is not None:
        model, _ = load_base(init_base)
    else:
        model = build_model(preset_name, overrides, cfg.seed)
    model.to(info.device)
    torch.manual_seed(cfg.seed)
    learner = pretrain_learner(model)
    learner.aset.to(info.device)
    train, val = WindowDataset(tasks, "train", data_cfg), WindowDataset(tasks, "val", data_cfg)
    engine = Engine(model, learner, train, cfg, info, [t.instruction for t in tasks])
    log(info, f"pretrain: {len(tasks)} tasks, {len(train)} training windows, {len(val)} validation windows, "
              f"{sum(p.numel() for p in learner.params) / 1e6:.2f}M trainable parameters, "
              f"{engine.total_steps} steps")
    history = {"train_loss": [], "val_loss": [], "epoch_seconds": []}
    for epoch in range(cfg.epochs):
        t0 = time.perf_counter()
        history["train_loss"].append(engine.train_epoch(epoch))
        history["val_loss"].append(engine.validate(val))
        history["epoch_seconds"].append(round(time.perf_counter() - t0, 2))
        log(info, f"pretrain epoch {epoch + 1}/{cfg.epochs}: train {history['train_loss'][-1]:.4f} "
                  f"val {history['val_loss'][-1] if history['val_loss'][-1] is not None else float('nan'):.4f} "
                  f"({history['epoch_seconds'][-1]:.1f} s)")
        if cfg.max_steps is not None and engine.step >= cfg.max_steps:
            break
    merged = merge_lora(model, learner.aset.weights())
    result = {"suite": suite, "tasks": art.task_list(tasks), "steps": engine.step, "merged_lora_sites": merged,
              **history}
    if info.is_main:
        out.mkdir(parents=True, exist_ok=True)
        model.cpu()
        fp = save_base(out / "base.safetensors", model, extra_meta={
            "preset": preset_name, "trained": f"pretrained on {suite}", "pretrain": {
                k: v for k, v in result.items() if k != "tasks"}})
        result["fingerprint"] = fp
        art.write_json(out / "pretrain.json", result)
    barrier(info)
    return result


def run_adapt(info: DistInfo, base: Path, suite: str, method: str, data: str, out: Path, cfg: TrainConfig,
              data_cfg: DataConfig, init_from: Path | None, save_every: int | None,
              replay_suites: list[str], name: str | None = None) -> Path:
    """One stage: train `method` on `suite` and write its artefact into `out` atomically."""
    spec = parse_method(method)
    model, fp = load_base(base)
    model.to(info.device)
    tasks = load_suite(data, suite, data_cfg)
    prev_adapter, stage = None, 0
    ewc = OnlineEWC() if spec.name == "ewc" else None
    packnet = PackNet(model) if spec.name == "packnet" else None
    if init_from is not None:
        if spec.uses_adapter:
            prev_adapter, meta = load_adapter(init_from, base_fingerprint=fp, policy_cfg=model.cfg)
            stage = int(meta.get("training", {}).get("stage", 0)) + 1
        else:
            prev_model, _ = load_base(init_from)
            model.load_state_dict(prev_model.state_dict())  # copies onto the model's device
            state_path = art.method_state_path(init_from)
            if (ewc or packnet) and state_path.exists():
                tensors, meta = art.load_tensors(state_path)
                (ewc or packnet).load_state_tensors(tensors)
                stage = int(meta.get("stage", 0)) + 1
    gen = torch.Generator().manual_seed(cfg.seed * 1009 + stage)
    torch.manual_seed(cfg.seed * 1009 + stage)  # adapter initialisation: the same on every rank and run
    learner = stage_learner(spec, model, stage, prev_adapter, gen, ewc, packnet)
    replay, replay_instr = None, []
    if spec.name == "er" and not replay_suites:
        log(info, "adapt er: no --replay-suites given, so the replay buffer is empty (this is plain fft)")
    if spec.name == "er" and replay_suites:
        old = [t for s in replay_suites for t in load_suite(data, s, data_cfg)]
        replay = WindowDataset(old, "train", data_cfg, task_offset=len(tasks))
        replay_instr = [t.instruction for t in old]
    train, val = WindowDataset(tasks, "train", data_cfg), WindowDataset(tasks, "val", data_cfg)
    engine = Engine(model, learner, train, cfg, info, [t.instruction for t in tasks] + replay_instr, replay)
    target = Path(out) / f"{name or suite}.safetensors"
    training = {"method": spec.name, "suite": suite, "stage": stage, "epochs": cfg.epochs,
                "batch_size": cfg.batch_size, "lr": cfg.lr, "adapter_lr": cfg.adapter_lr, "weight_decay": cfg.weight_decay,
                "init_from": str(init_from) if init_from else None}
    log(info, f"adapt {spec.name} on {suite}: {len(tasks)} tasks, {len(train)} windows, "
              f"{sum(p.numel() for p in learner.params) / 1e6:.3f}M trainable parameters -> {target}")
    history = {"train_loss": [], "val_loss": []}
    for epoch in range(cfg.epochs):
        history["train_loss"].append(engine.train_epoch(epoch))
        history["val_loss"].append(engine.validate(val))
        log(info, f"epoch {epoch + 1}/{cfg.epochs}: train {history['train_loss'][-1]:.4f} "
                  f"val {history['val_loss'][-1] if history['val_loss'][-1] is not None else float('nan'):.4f}")
        if save_every and (epoch + 1) % save_every == 0 and epoch + 1 < cfg.epochs and info.is_main:
            art.write_artefact(target, model, learner, fp, suite, tasks, training,
                               {"epoch": epoch + 1, **{k: v[-1] for k, v in history.items()}})
            log(info, f"wrote {target} (epoch {epoch + 1})")
        if cfg.max_steps is not None and engine.step >= cfg.max_steps:
            break
    if packnet is not None:
        packnet.prune(model)
        ft_learner = type(learner)(spec.name, packnet.begin(model, stage, phase="finetune"), packnet=packnet)
        ft_epochs = max(1, cfg.epochs // 5)
        ft = Engine(model, ft_learner, train, cfg, info, [t.instruction for t in tasks], epochs=ft_epochs)
        for e in range(ft_epochs):
            history["train_loss"].append(ft.train_epoch(cfg.epochs + e))
        learner = ft_learner
    if ewc is not None:
        consolidate_ewc(ewc, model, train, engine, cfg, info, stage)
    if info.is_main:
        model.cpu()
        if learner.aset is not None:
            learner.aset.cpu()
        art.write_artefact(target, model, learner, fp, suite, tasks, training,
                           {"epochs_done": len(history["val_loss"]),
                            **{k: (v[-1] if v else None) for k, v in history.items()}})
        if ewc is not None or packnet is not None:
            art.save_tensors(art.method_state_path(target), (ewc or packnet).state_tensors(), {"stage": stage})
    barrier(info)
    return target


def parse_overrides(items: list[str]) -> dict:
    """['n_layer=2', 'dropout=0.0'] -> {'n_layer': 2, 'dropout': 0.0} (values as JSON, else str)."""
    out = {}
    for item in items or []:
        if "=" not in item:
            raise ValueError(f"--set takes KEY=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        try:
            out[k.strip()] = json.loads(v)
        except ValueError:
            out[k.strip()] = v
    return out
