"""The work behind each `tail-train` subcommand (argument parsing lives in trainer/cli.py)."""
from __future__ import annotations

import dataclasses
import shutil
import time
from pathlib import Path

import torch

from adapters.file import SUFFIX as ADAPTER_SUFFIX, load_adapter
from adapters.merge import merge_lora
from policy.checkpoint import FORMAT as BASE_FORMAT, FORMAT_VERSION as BASE_FORMAT_VERSION
from policy.checkpoint import CheckpointError, load_base, save_base
from toolbox.command_line import tool_logger
from toolbox.safetensors_io import read_tail_file
from policy.config import PolicyConfig, preset
from policy.model import TAILPolicy
from trainer import artefacts as art
from trainer.data import DataConfig, SegmentDataset, load_suite, training_data
from trainer.distributed import DistInfo, barrier
from trainer.loop import TrainingLoop, TrainConfig
from trainer.methods import parse_method, pretrain_learner
from trainer.stage import method_state, train_stage


LOG = tool_logger("tail-train")  # the progress lines of every tail-train command, on stderr


def log(info: DistInfo, msg: str) -> None:
    if info.is_main:  # one line per step of the job, not one per rank
        LOG.info(msg)


def build_model(preset_name: str, overrides: dict, seed: int) -> TAILPolicy:
    torch.manual_seed(seed)
    return TAILPolicy(preset(preset_name, **overrides))


# what a base's weights do not fix: training-time settings, and the FutureHead (trained only)
RETRAINABLE = ("state_noise", "state_dropout", "aux_l1", "dropout", "future_steps", "future_weight",
               "waypoint_weight")


def training_settings(cfg) -> str:
    """The base's training-only fields away from their defaults, which every stage on it trains with
    (they live in the base file), as a note for the log; '' when all are at their defaults."""
    defaults = PolicyConfig()
    changed = [f"{k}={getattr(cfg, k)}" for k in RETRAINABLE if getattr(cfg, k) != getattr(defaults, k)]
    return f"; trains with the base's {', '.join(changed)}" if changed else ""


def with_overrides(model: TAILPolicy, overrides: dict) -> TAILPolicy:
    """`model` with these PolicyConfig fields changed and every weight kept (a training-only
    head the base lacked starts fresh; one that a zero setting removes is dropped)."""
    fixed = sorted(set(overrides) - set(RETRAINABLE))
    if fixed:
        raise ValueError(f"--set {', '.join(fixed)}: fixed by the --init-base's weights; on a base only "
                         f"{', '.join(RETRAINABLE)} can change")
    new = TAILPolicy(dataclasses.replace(model.cfg, **overrides), model.tokenizer)
    missing, unexpected = new.load_state_dict(model.state_dict(), strict=False)
    left = [k for k in missing + unexpected if not k.startswith(("future.", "waypoints."))]
    assert not left, f"weights that do not carry over: {left}"  # only the training-only heads may differ
    return new.train(model.training)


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


def towers_from_clip(base: Path | None) -> bool:
    """Whether a base's image and text towers were initialised from CLIP weights."""
    if base is None:
        return False
    _, meta = read_tail_file(Path(base), BASE_FORMAT, BASE_FORMAT_VERSION, "base checkpoint", CheckpointError)
    return "clip:" in str(meta.get("trained", ""))


class EpochMetrics:
    """Per epoch: the GMM loss (training and validation) and the teacher-forced action error
    per dimension on training and validation demos (TrainingLoop.score), logged and kept. Scored
    on segments: every step once, over the window tail-serve would hold."""

    TRAIN_ITEMS = 40  # segments of the training split scored each epoch (~1,000 steps)

    def __init__(self, info: DistInfo, tasks, data_cfg: DataConfig):
        self.info = info
        self.train, self.val = SegmentDataset(tasks, "train", data_cfg), SegmentDataset(tasks, "val", data_cfg)
        if len(self.val) == 0:  # once per run: every epoch's validation figures are then "-" (None in the file)
            if info.is_main:
                LOG.warning(f"no validation demos in {len(tasks)} task file(s) (--val-demos {data_cfg.val_demos}): "
                            "validation loss, action error and input reliance are not measured (shown as -); "
                            "keep some for validation (tail-demos generate --valid N, or --val-demos N >= 1)")
        self.history = {"train_loss": [], "val_loss": [], "train_action_error": [], "val_action_error": [],
                        "image_reliance": [], "layout_reliance": [], "instruction_reliance": [],
                        "epoch_seconds": []}

    def record(self, loop: TrainingLoop, epoch: int, train_loss: float, seconds: float, label: str,
               scored: bool = True) -> None:
        """`scored=False` keeps the training loss and time only (the rest None): scoring costs about
        a quarter of a small adapter epoch on 2 cores, which a short run like the quickstart's saves."""
        h = self.history
        if not scored:
            h["train_loss"].append(train_loss)
            h["epoch_seconds"].append(round(seconds, 2))
            for k in h.keys() - {"train_loss", "epoch_seconds"}:
                h[k].append(None)
            log(self.info, f"{label} epoch {epoch + 1}/{loop.epochs}: train {train_loss:.4f} (not scored; {seconds:.1f} s)")
            return
        val_loss, val_error = loop.score(self.val)
        h["train_loss"].append(train_loss)
        h["val_loss"].append(val_loss)
        h["train_action_error"].append(loop.score(self.train, self.TRAIN_ITEMS)[1])
        h["val_action_error"].append(val_error)
        reliance = loop.reliance(self.val)
        h["image_reliance"].append(reliance["images"])
        h["layout_reliance"].append(reliance["layout"])
        h["instruction_reliance"].append(reliance["instruction"])
        h["epoch_seconds"].append(round(seconds, 2))
        fmt = lambda e: "-" if e is None else "/".join(f"{v:.3f}" for v in e[:3]) + f" rot {max(e[3:6]):.3f} grip {e[6]:.3f}"  # noqa: E731
        log(self.info, f"{label} epoch {epoch + 1}/{loop.epochs}: train {train_loss:.4f} "
                       f"val {'-' if val_loss is None else f'{val_loss:.4f}'}; |action error| x/y/z "
                       f"train {fmt(h['train_action_error'][-1])}, val {fmt(h['val_action_error'][-1])}; action change "
                       f"with frozen frames {reliance['images']}, another layout's frames {reliance['layout']}, another instruction {reliance['instruction']} "
                       f"({seconds:.1f} s)")

    def last(self) -> dict:
        return {k: (v[-1] if v else None) for k, v in self.history.items() if k != "epoch_seconds"}


def run_pretrain(info: DistInfo, suite: str, data: str, preset_name: str, overrides: dict, out: Path,
                 cfg: TrainConfig, data_cfg: DataConfig, init_base: Path | None = None, towers: str = "auto") -> dict:
    """The paper's pretraining: CLIP towers frozen with trainable LoRA, the rest learnable.

    Towers that did not come from CLIP train with the rest (`towers="auto"`). The towers'
    LoRA is merged into the base at the end, so base.safetensors is a plain TAILPolicy that
    every later stage (and tail-serve) uses as is.
    """
    tasks = load_suite(data, suite, data_cfg)
    if init_base is not None:
        model = with_overrides(load_base(init_base)[0], overrides)
    else:
        model = build_model(preset_name, overrides, cfg.seed)
    data_cfg = data_cfg.for_model(model.cfg)
    train_towers = towers == "train" or (towers == "auto" and not towers_from_clip(init_base))
    if model.state_encoder.standardised:  # the state encoder's standardisation: statistics of this training data
        model.state_encoder.set_statistics(torch.cat([torch.from_numpy(t.states[d]) for t in tasks
                                                      for d in t.split["train"]]))
    model.to(info.device)
    torch.manual_seed(cfg.seed)
    learner = pretrain_learner(model, train_towers)
    learner.aset.to(info.device)
    train = training_data(tasks, "train", data_cfg, cfg.path)
    loop = TrainingLoop(model, learner, train, cfg, info, [t.instruction for t in tasks])
    metrics = EpochMetrics(info, tasks, data_cfg)
    log(info, f"pretrain: {len(tasks)} tasks, {len(train)} training {cfg.path}, {len(metrics.val)} validation segments, "
              f"{sum(p.numel() for p in learner.params) / 1e6:.2f}M trainable parameters "
              f"(towers {'trained' if train_towers else 'frozen, with LoRA'}), {loop.total_steps} steps")
    instructions = [t.instruction for t in tasks]
    for epoch in range(cfg.epochs):
        t0 = time.perf_counter()
        if model.cfg.task_standardise:  # follows the text tower as it trains
            model.set_task_statistics(instructions)
        train_loss = loop.train_epoch(epoch)
        metrics.record(loop, epoch, train_loss, time.perf_counter() - t0, "pretrain")
        if cfg.max_steps is not None and loop.step >= cfg.max_steps:
            break
    history = metrics.history
    merged = merge_lora(model, learner.aset.weights())
    if merged and model.cfg.task_standardise:  # the towers' LoRA is now in the weights
        model.set_task_statistics(instructions)
    result = {"suite": suite, "tasks": art.task_list(tasks), "steps": loop.step, "merged_lora_sites": merged,
              "towers": "trained" if train_towers else "frozen", "train_path": cfg.path, **history}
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


def adapter_vision_stage(info: DistInfo, model: TAILPolicy, learner, tasks: list, data: str, suite: str,
                         data_cfg: DataConfig, vision) -> dict:
    """The single-frame stage on an adapter's image-tower weights (one process: its steps are
    ~0.2 s on CPU); returns what the adapter file records of it."""
    from trainer.vision_stage import run_vision_stage

    if learner.aset is None or not any(n.startswith("vision.") for n in learner.aset.names):
        raise ValueError("--vision-steps needs an adapter with weights in the image tower (towers include vision)")
    if info.world > 1:
        raise ValueError("--vision-steps runs in one process; leave out torchrun for it")
    history = run_vision_stage(model, data, suite, data_cfg, vision, say=lambda m: log(info, m), learner=learner,
                               tasks=tasks)
    return {"steps": vision.steps, "lr": vision.lr, "batch_frames": vision.batch_frames,
            "val_before": history.get("start"), "val_after": history["val"][-1] if history["val"] else None}


def run_adapt(info: DistInfo, base: Path, suite: str, method: str, data: str, out: Path, cfg: TrainConfig,
              data_cfg: DataConfig, init_from: Path | None, save_every: int | None,
              replay_suites: list[str], name: str | None = None, score_every: int = 1,
              force: bool = False, vision=None) -> Path:
    """One stage: train `method` on `suite` and write its artefact into `out` atomically.

    `vision` (a VisionStageConfig): first train the adapter's image-tower weights on single frames
    of the suite's demos (trainer/vision_stage.py), then the behaviour-cloning epochs.
    Epochs are scored (EpochMetrics) every `score_every` epochs, at every snapshot and at the last.
    An existing artefact of that name is replaced only with `force` (a watching tail-serve would
    swap to whatever this run writes, a 1-epoch smoke run included), checked before any training."""
    spec = parse_method(method)
    target = Path(out) / f"{name or suite}{ADAPTER_SUFFIX}"
    replacing = target.exists()
    if replacing and not force:
        raise FileExistsError(f"{target} already exists; pass --force to replace it, or --name N / --out-dir D "
                              f"to write beside it")
    model, fp = load_base(base)
    model.to(info.device)
    data_cfg = data_cfg.for_model(model.cfg)
    tasks = load_suite(data, suite, data_cfg)
    prev_adapter, index, state_file = None, 0, None
    if init_from is not None:
        if spec.uses_adapter:
            prev_adapter, meta = load_adapter(init_from, base_fingerprint=fp, policy_cfg=model.cfg)
            index = int(meta.get("training", {}).get("stage", 0)) + 1
        else:
            prev_model, _ = load_base(init_from)
            model.load_state_dict(prev_model.state_dict())  # copies onto the model's device
            state_file = art.method_state_path(init_from)  # the stage that wrote it left its method state there
            state_file = state_file if state_file.exists() else None
    state, done = method_state(spec, model, state_file)  # EWC's Fisher and anchor, PackNet's owners
    if done is not None:
        index = done + 1
    if spec.replays and not replay_suites:
        log(info, f"adapt {spec.name}: no --replay-suites given, so the replay buffer is empty (this is plain fft)")
    old = [t for s in replay_suites for t in load_suite(data, s, data_cfg)] if spec.replays else []
    train = training_data(tasks, "train", data_cfg, cfg.path)
    stage = train_stage(spec, model, index, tasks, train, cfg, info, data_cfg=data_cfg, replay_tasks=old,
                        prev_adapter=prev_adapter, state=state)
    loop = stage.loop
    metrics = EpochMetrics(info, tasks, data_cfg)
    training = {"method": spec.name, "suite": suite, "stage": index, "epochs": cfg.epochs,
                "batch_size": cfg.batch_size, "lr": cfg.lr, "adapter_lr": cfg.adapter_lr, "weight_decay": cfg.weight_decay,
                "init_from": str(init_from) if init_from else None}
    if vision is not None and vision.steps:
        training["vision_stage"] = adapter_vision_stage(info, model, stage.learner, tasks, data, suite, data_cfg, vision)
    log(info, f"adapt {spec.name} on {suite}: {len(tasks)} tasks, {len(train)} training {cfg.path}, "
              f"{sum(p.numel() for p in stage.learner.params) / 1e6:.3f}M trainable parameters -> {target}"
              + training_settings(model.cfg))
    history = metrics.history
    for epoch in range(cfg.epochs):
        t0 = time.perf_counter()
        train_loss = loop.train_epoch(epoch)
        snapshot = bool(save_every) and (epoch + 1) % save_every == 0 and epoch + 1 < cfg.epochs
        scored = snapshot or (epoch + 1) % max(1, score_every) == 0 or epoch + 1 == cfg.epochs
        metrics.record(loop, epoch, train_loss, time.perf_counter() - t0, "adapt", scored)
        if snapshot and info.is_main:
            # the file itself, and a copy kept per epoch (out of a served folder's top level) so that a
            # snapshot can be chosen afterwards on validation demos or tuning episodes
            kept = target.parent / "snapshots" / f"{target.name[:-len(ADAPTER_SUFFIX)]}-e{epoch + 1:03d}{ADAPTER_SUFFIX}"
            art.write_artefact(target, model, stage.learner, fp, suite, tasks, training,
                               {"epoch": epoch + 1, **metrics.last()})
            kept.parent.mkdir(exist_ok=True)
            shutil.copyfile(target, kept)  # the same bytes, not serialised twice
            log(info, f"wrote {target} and {kept} (epoch {epoch + 1})")
        if cfg.max_steps is not None and loop.step >= cfg.max_steps:
            break
    stage.finetune(after_epoch=lambda _, train_loss: history["train_loss"].append(train_loss))
    stage.finish()
    if info.is_main:
        model.cpu()
        if stage.learner.aset is not None:
            stage.learner.aset.cpu()
        art.write_artefact(target, model, stage.learner, fp, suite, tasks, training,
                           {"epochs_done": len(history["val_loss"]),
                            **{k: (v[-1] if v else None) for k, v in history.items()}})
        stage.save_state(art.method_state_path(target))
        log(info, f"wrote {target}" + (" (replaced the file that was there: --force)" if replacing else ""))
    barrier(info)
    return target
