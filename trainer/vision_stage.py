"""`tail-train pretrain-vision`: the image tower taught where the grasp and the release happen.

Behaviour cloning moves a from-scratch image tower slowly here: beside the arm's state the
frames explain little of the next action (the layout probe of the shipped base reads nothing of
where the bowl is from its agentview features), and a sequence step costs seconds on two cores.
This stage trains the vision tower and the WaypointHead alone, on single frames of both views:
from a frame and the task's (frozen) instruction embedding, where the hand will be when the
gripper next closes and next opens (the demo's own joint states, `trainer.data.hand_waypoints`).
A step of 64 frames takes ~0.2 s, so thousands of steps fit in minutes. Nothing else of the base moves; a behaviour-cloning pass after it
(`tail-train pretrain --init-base`) lets the fusion and the decoder read the new features.

The same stage runs inside an adapter's training (`tail-train adapt --vision-steps N`): there
only the adapter's image-tower weights (its LoRA on the vision blocks) and the training-only
WaypointHead learn, on the adapter's own tasks, before its behaviour-cloning epochs; the base's
weights stay as they are.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from policy.training_heads import masked_l1
from trainer.augment import AugmentConfig, augment
from trainer.data import DataConfig, _ImageReader, hand_waypoints, load_suite


@dataclass
class VisionStageConfig:
    steps: int = 2000
    batch_frames: int = 64
    lr: float = 1e-3
    weight_decay: float = 0.05
    warmup_steps: int = 100
    augment_geometry: str = "crop"
    eval_every: int = 250
    seed: int = 0


class FrameTargets:
    """Every frame of a split that still has a grasp or a release ahead, with its targets."""

    def __init__(self, tasks, split: str):
        rows, targets, masks = [], [], []
        for ti, task in enumerate(tasks):
            for d in task.split[split]:
                way, there = hand_waypoints(task.states[d], task.actions[d])
                for t in np.flatnonzero(there.any(1)):
                    rows.append((ti, d, t))
                    targets.append(way[t])
                    masks.append(there[t])
        self.rows = np.asarray(rows, dtype=np.int64).reshape(-1, 3)
        self.targets = torch.from_numpy(np.asarray(targets, np.float32).reshape(-1, 2, 3))
        self.masks = torch.from_numpy(np.asarray(masks, bool).reshape(-1, 2))

    def __len__(self) -> int:
        return len(self.rows)


def _frames(reader: _ImageReader, tasks, rows: np.ndarray, size: int) -> torch.Tensor:
    """uint8 frames of `rows` -> float (N, 1, V, 3, size, size) in [0, 1]."""
    x = np.stack([reader.window(int(ti), tasks[int(ti)], int(d), int(t), int(t) + 1)[0] for ti, d, t in rows])
    x = torch.from_numpy(x).permute(0, 1, 4, 2, 3).float().div_(255.0)  # (N, V, 3, H, W)
    if x.shape[-1] != size:
        n, v = x.shape[:2]
        x = torch.nn.functional.interpolate(x.flatten(0, 1), size=(size, size), mode="bilinear",
                                            align_corners=False).view(n, v, 3, size, size)
    return x[:, None]


def _predict(model, frames: torch.Tensor, task: torch.Tensor, adapter=None) -> torch.Tensor:
    """(N, 1, V, 3, H, W) frames, (N, E) task embeddings -> (N, 2, 3): each frame's predicted
    grasp and release positions."""
    n, _, v = frames.shape[:3]
    img = model.vision(frames.reshape(n * v, *frames.shape[3:]), adapter).view(n, -1)  # (N, V * E)
    return model.waypoints(img, task)


@torch.no_grad()
def evaluate(model, reader, tasks, task_emb: torch.Tensor, data: FrameTargets, size: int,
             max_frames: int = 512, adapter=None) -> dict:
    """Mean L1 (decimetres) of the grasp and of the release position over up to max_frames frames."""
    model.eval()
    pick = np.linspace(0, len(data) - 1, min(max_frames, len(data))).astype(int)
    errs = []
    for chunk in np.array_split(pick, max(1, len(pick) // 64)):
        pred = _predict(model, _frames(reader, tasks, data.rows[chunk], size), task_emb[data.rows[chunk, 0]], adapter)
        errs.append(((pred - data.targets[chunk]).abs().mean(-1), data.masks[chunk]))
    err = torch.cat([e for e, _ in errs]), torch.cat([m for _, m in errs]).float()
    per_event = (err[0] * err[1]).sum(0) / err[1].sum(0).clamp_min(1.0)
    model.train()
    return {"grasp_l1_dm": round(float(per_event[0]), 4), "release_l1_dm": round(float(per_event[1]), 4)}


def run_vision_stage(model, data: str, suite: str, data_cfg: DataConfig, cfg: VisionStageConfig,
                     say=lambda _: None, learner=None, tasks=None) -> dict:
    """Train `model.vision` and `model.waypoints` in place; returns the validation history.

    With `learner` (an adapter method's, trainer.methods.Learner), its adapter's weights and
    `model.waypoints` train instead of the image tower: the rest of the model is left frozen,
    as the learner found it. `tasks`: the suite already loaded with `data_cfg` (else read here)."""
    if model.waypoints is None:
        raise ValueError("the base has no WaypointHead: pass --set waypoint_weight=W (W > 0)")
    tasks = tasks if tasks is not None else load_suite(data, suite, data_cfg)
    train, val = FrameTargets(tasks, "train"), FrameTargets(tasks, "val")
    if not len(train):
        raise ValueError(f"no training frames with a grasp or release ahead in {data}")
    reader = _ImageReader(data_cfg.image_cache_bytes)
    size = model.cfg.image_size
    weights = learner.adapter if learner is not None else (lambda: None)
    with torch.no_grad():  # the text tower stays as it is: one embedding per task
        task_emb = model.encode_task(model.tokenize([t.instruction for t in tasks]), weights())
    tower = list(learner.params) if learner is not None else list(model.vision.parameters())
    params = tower + list(model.waypoints.parameters())  # only the vision LoRA of an adapter gets a gradient
    was = {p: p.requires_grad for p in list(model.parameters()) + params}
    for p in model.parameters():
        p.requires_grad_(False)
    for p in params:
        p.requires_grad_(True)
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: min(1.0, (s + 1) / cfg.warmup_steps) *
                                              max(0.0, 1.0 - s / cfg.steps))
    aug = AugmentConfig(geometry=cfg.augment_geometry)
    g = torch.Generator().manual_seed(cfg.seed)
    history = {"step": [], "train_l1_dm": [], "val": []}
    if len(val):
        history["start"] = evaluate(model, reader, tasks, task_emb, val, size, adapter=weights())
        say(f"vision stage: {len(train)} training frames, val before {history['start']}")
    model.train()
    start, running = time.time(), []
    for step in range(cfg.steps):
        pick = torch.randint(0, len(train), (cfg.batch_frames,), generator=g).numpy()
        frames = augment(_frames(reader, tasks, train.rows[pick], size), aug, g)
        loss = masked_l1(_predict(model, frames, task_emb[train.rows[pick, 0]], weights()),
                         train.targets[pick], train.masks[pick])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        sched.step()
        running.append(loss.item())
        if (step + 1) % cfg.eval_every == 0 or step + 1 == cfg.steps:
            scores = evaluate(model, reader, tasks, task_emb, val, size, adapter=weights()) if len(val) else {}
            history["step"].append(step + 1)
            history["train_l1_dm"].append(round(float(np.mean(running)), 4))
            history["val"].append(scores)
            say(f"vision step {step + 1}/{cfg.steps}: train L1 {np.mean(running):.3f} dm, val {scores} "
                f"({time.time() - start:.0f} s)")
            running = []
    for p, flag in was.items():
        p.requires_grad_(flag)
    reader.close()
    model.eval()
    return history


def save_history(history: dict, out: Path) -> None:
    import json
    out.write_text(json.dumps(history, indent=1) + "\n")
