"""The training loop shared by pretraining, adaptation and the curriculum.

AdamW (lr 1e-4, weight decay 0.1), linear warm-up then linear decay, gradient clipping,
bf16 autocast (on CPU the bf16 matmuls run ~5x faster, AMX), GMM NLL over the valid
steps of each window. Batches are planned globally from (seed, epoch) and sliced per
rank, so one process and N data-parallel processes see the same samples, the same
augmentations and, after the gradient all-reduce, the same update.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from toolbox.hardware import native_bf16
from toolbox.progress import Progress
from trainer.augment import AugmentConfig, augment
from policy.gmm import gmm_mode_mean
from trainer.data import WindowDataset, collate
from trainer.distributed import DistInfo, all_reduce_grads, all_reduce_sum, broadcast_params


@dataclass
class TrainConfig:
    epochs: int = 100
    batch_size: int = 16          # global: split across data-parallel ranks
    lr: float = 1e-4
    adapter_lr: float | None = None  # lr of the frozen-base methods (TAIL kinds, FPF); None: lr
    weight_decay: float = 0.1
    warmup_steps: int = 500
    grad_clip: float = 1.0
    max_steps: int | None = None  # stop a stage after this many optimizer steps (smoke runs)
    bf16: bool | None = None      # None: bf16 autocast where it helps (wide models), else fp32
    seed: int = 0
    num_workers: int = 0
    augment: bool = True
    progress: bool = True
    path: str = "windows"         # "windows" (every 8-step window) or "segments" (trainer/data.py)
    augment_geometry: str = "affine"  # "affine" (the paper's), "shift" (cheap random shifts), "crop" (small ones) or "none"

    def lr_for(self, method) -> float:
        """The peak learning rate a learner of `method` (a trainer.methods.Method) trains at:
        `adapter_lr` for the frozen-base methods when it is set, else `lr`."""
        return self.adapter_lr if self.adapter_lr is not None and method.uses_adapter else self.lr


def plan_epoch(n_new: int, batch_size: int, seed: int, epoch: int, n_replay: int = 0) -> list[list[int]]:
    """Global batches of dataset indices for one epoch.

    Without replay: a permutation of the new data in batches of `batch_size`. With replay
    (ER): each batch is half new data (the permutation, walked once per epoch) and half
    drawn uniformly from the replay items, which are indexed after the new ones.
    """
    g = torch.Generator().manual_seed(seed * 100_003 + epoch)
    perm = torch.randperm(n_new, generator=g).tolist()
    per = batch_size if n_replay == 0 else max(1, batch_size // 2)
    batches = [perm[i: i + per] for i in range(0, n_new, per)]
    if n_replay:
        for b in batches:
            b += (n_new + torch.randint(0, n_replay, (batch_size - len(b) if len(b) == per else len(b),),
                                        generator=g)).tolist()
    return batches


def rank_slice(batch: list[int], info: DistInfo) -> tuple[list[int], int]:
    """This rank's contiguous share of a global batch, and its offset in it."""
    per = math.ceil(len(batch) / info.world)
    start = min(info.rank * per, len(batch))
    return batch[start: start + per], start


class TokenTable:
    """Instruction token ids per task index, tokenized once."""

    def __init__(self, model, instructions: list[str], device: torch.device):
        self.ids = model.tokenize(instructions).to(device) if instructions else None

    def __call__(self, task: torch.Tensor) -> torch.Tensor:
        return self.ids[task.to(self.ids.device)]


def to_model_batch(raw: dict, model, tokens: TokenTable, device: torch.device, aug: AugmentConfig | None,
                   generator: torch.Generator | None, global_batch: int | None = None, offset: int = 0) -> dict:
    """uint8 (B, T, V, H, W, 3) windows -> the model's batch dict (float images in [0, 1])."""
    imgs = raw["images"].to(device).permute(0, 1, 2, 5, 3, 4).float().div_(255.0)  # (B, T, V, 3, H, W)
    size = model.cfg.image_size
    if imgs.shape[-1] != size or imgs.shape[-2] != size:
        b, t, v = imgs.shape[:3]
        imgs = F.interpolate(imgs.flatten(0, 2), size=(size, size), mode="bilinear",
                             align_corners=False).view(b, t, v, 3, size, size)
    if aug is not None:
        imgs = augment(imgs, aug, generator, global_batch=global_batch, offset=offset)
    batch = {"images": imgs, "state": raw["state"].to(device), "actions": raw["actions"].to(device),
             "mask": raw["mask"].to(device), "token_ids": tokens(raw["task"])}
    # segments (trainer/data.py SegmentDataset), and the training-only heads' targets
    for key in ("window_index", "window_last", "future", "future_mask", "waypoints", "waypoint_mask"):
        if key in raw:
            batch[key] = raw[key].to(device)
    return batch


def bf16_helps(model_cfg, device: torch.device) -> bool:
    """bf16 autocast pays off for wide matmuls (AMX / tensor cores); on the 128-wide small
    preset the casts cost more than they save on CPU (measured: fp32 steps ~1.3x faster),
    and on a CPU without native bf16 (toolbox.hardware) it is emulated, several times slower."""
    return device.type == "cuda" or (min(model_cfg.vision_width, model_cfg.n_embd) >= 512 and native_bf16(device))


def linear_schedule(warmup: int, total: int):
    def factor(step: int) -> float:
        if step < warmup:
            return (step + 1) / warmup
        return max(0.0, (total - step) / max(1, total - warmup))
    return factor


class TrainingLoop:
    """Trains one learner (a trainer.methods.Learner: its parameters, adapter and per-step
    hooks) on one dataset (optionally with an ER replay dataset)."""

    def __init__(self, model: nn.Module, learner, train: WindowDataset, cfg: TrainConfig,
                 info: DistInfo, instructions: list[str], replay: WindowDataset | None = None,
                 epochs: int | None = None):
        self.model, self.learner, self.cfg, self.info = model, learner, cfg, info
        self.train, self.replay = train, replay
        self.data = torch.utils.data.ConcatDataset([train, replay]) if replay is not None else train
        self.tokens = TokenTable(model, instructions, info.device)
        self.aug = AugmentConfig(geometry=cfg.augment_geometry) if cfg.augment else None
        self.epochs = cfg.epochs if epochs is None else epochs
        self.steps_per_epoch = len(plan_epoch(len(train), cfg.batch_size, cfg.seed, 0, len(replay) if replay else 0))
        total = self.steps_per_epoch * self.epochs
        if cfg.max_steps is not None:
            total = min(total, cfg.max_steps)
        self.total_steps = max(1, total)
        # the paper's 500 warm-up steps, capped at a fifth of a (short) run so it still decays
        self.warmup = max(1, min(cfg.warmup_steps, self.total_steps // 5))
        decay = [p for p in learner.params if p.ndim >= 2]
        no_decay = [p for p in learner.params if p.ndim < 2]
        self.lr = cfg.lr_for(learner.method)
        self.optimizer = torch.optim.AdamW(
            [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}],
            lr=self.lr, betas=(0.9, 0.999))
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, linear_schedule(self.warmup, self.total_steps))
        self.step = 0
        self.bf16 = cfg.bf16 if cfg.bf16 is not None else bf16_helps(model.cfg, info.device)
        broadcast_params(info, learner.params)

    # -- one epoch ---------------------------------------------------------------------
    def _loader(self, batches: list[list[int]], dataset) -> torch.utils.data.DataLoader:
        mine = [rank_slice(b, self.info)[0] for b in batches]
        return torch.utils.data.DataLoader(dataset, batch_sampler=mine, collate_fn=collate,
                                           num_workers=self.cfg.num_workers,
                                           persistent_workers=False)

    def _autocast(self):
        kind = "cuda" if self.info.device.type == "cuda" else "cpu"
        return torch.autocast(kind, dtype=torch.bfloat16, enabled=self.bf16)

    def _loss_terms(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """(sum of NLL over valid steps, number of valid steps) for this rank's slice."""
        with self._autocast():
            loss, _ = self.model.objective(batch, adapter=self.learner.adapter())
        n = batch["mask"].sum().float()
        return loss.float() * n, n

    def train_epoch(self, epoch: int) -> float:
        """One pass over the training data; returns the mean training loss (global)."""
        cfg, info = self.cfg, self.info
        self.model.train()
        torch.manual_seed(cfg.seed * 7919 + epoch * 31 + info.rank)  # dropout: a resume replays it exactly
        batches = plan_epoch(len(self.train), cfg.batch_size, cfg.seed, epoch,
                             len(self.replay) if self.replay is not None else 0)
        batches = [b for b in batches if len(b) >= info.world]
        loss_sum, count = torch.zeros(()), torch.zeros(())
        progress = Progress(enabled=cfg.progress and info.is_main)
        bar = progress.bar(len(batches), f"epoch {epoch + 1}/{self.epochs}", leave=False,
                           in_logs=True)  # a log file gets a line per 30 s, not per step
        for i, raw in enumerate(self._loader(batches, self.data)):
            if cfg.max_steps is not None and self.step >= cfg.max_steps:
                break
            _, offset = rank_slice(batches[i], info)
            nll_sum, n = self.train_step(raw, epoch, i, len(batches[i]), offset)
            loss_sum += nll_sum
            count += n
            bar.set_postfix(loss=f"{float(nll_sum / n.clamp_min(1)):.3f}", refresh=False)
            bar.update(1)
        bar.close()
        loss_sum, count = all_reduce_sum(info, loss_sum), all_reduce_sum(info, count)
        return float(loss_sum / count.clamp_min(1.0))

    def train_step(self, raw: dict, epoch: int, index: int, global_batch: int, offset: int) -> tuple[torch.Tensor, torch.Tensor]:
        """One optimizer step on this rank's slice of global batch `index` of `epoch`."""
        cfg, info = self.cfg, self.info
        gen = torch.Generator().manual_seed(cfg.seed * 1_000_003 + epoch * 10_007 + index)
        batch = to_model_batch(raw, self.model, self.tokens, info.device, self.aug, gen,
                               global_batch=global_batch, offset=offset)
        nll_sum, n = self._loss_terms(batch)
        n_global = all_reduce_sum(info, n.detach())
        loss = nll_sum / n_global.clamp_min(1.0)  # summed over ranks -> the global mean
        pen = self.learner.penalty(self.model)
        if pen is not None:
            loss = loss + pen / info.world
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        all_reduce_grads(info, self.learner.params)
        self.learner.after_backward(self.model)
        if cfg.grad_clip:
            torch.nn.utils.clip_grad_norm_(self.learner.params, cfg.grad_clip)
        self.optimizer.step()
        self.learner.after_step(self.model)
        self.scheduler.step()
        self.step += 1
        return nll_sum.detach(), n.detach()

    def validate(self, val) -> float | None:
        """Mean NLL over a validation split (no augmentation, eval mode)."""
        return self.score(val)[0]

    def _eval_batches(self, data, max_items: int | None) -> list[list[int]]:
        """Consecutive index batches over the first `max_items` items, each with a row per rank."""
        n = len(data) if max_items is None else min(len(data), max_items)
        batches = [list(range(i, min(i + self.cfg.batch_size, n))) for i in range(0, n, self.cfg.batch_size)]
        return [b for b in batches if len(b) >= self.info.world]

    def _eval_pass(self, batches: list[list[int]], data):
        """(raw, model batch) per batch, no augmentation; the model is in eval mode meanwhile."""
        self.model.eval()
        try:
            for raw in self._loader(batches, data):
                yield raw, to_model_batch(raw, self.model, self.tokens, self.info.device, None, None)
        finally:
            self.model.train()

    @torch.no_grad()
    def score(self, data, max_items: int | None = None) -> tuple[float | None, list[float] | None]:
        """(mean NLL, teacher-forced mean |action error| per action dimension) over the first
        `max_items` items of `data`, no augmentation, eval mode.

        The action error compares the acted mode's mean with the demonstrated action (x, y, z,
        3 rotations, gripper), every step fed the true observations of its window. Unlike the
        NLL, which near-constant dimensions dominate, it is in action units per dimension."""
        batches = self._eval_batches(data, max_items)
        if not batches:
            return None, None
        nll_sum, count = torch.zeros(()), torch.zeros(())
        err_sum = torch.zeros(self.model.cfg.action_dim, dtype=torch.float64)
        for _, batch in self._eval_pass(batches, data):
            with self._autocast():
                dist = self.model(batch, adapter=self.learner.adapter())
            dist = type(dist)(*(t.float() for t in dist))
            m = batch["mask"].float()
            nll_sum += self.model.loss(dist, batch["actions"], batch["mask"]).cpu() * m.sum().cpu()
            count += m.sum().cpu()
            err = (gmm_mode_mean(dist) - batch["actions"].float()).abs() * m[..., None]
            err_sum += err.sum(dim=(0, 1)).double().cpu()
        nll_sum, count = all_reduce_sum(self.info, nll_sum), all_reduce_sum(self.info, count)
        err_sum = all_reduce_sum(self.info, err_sum)
        per_dim = [round(float(v), 4) for v in err_sum / max(float(count), 1.0)]
        return float(nll_sum / count.clamp_min(1.0)), per_dim

    @torch.no_grad()
    def reliance(self, data, max_items: int = 16) -> dict[str, float | None]:
        """How much the acted mode's mean moves (mean |change| over dimensions and valid steps)
        when every camera frame of an item is replaced by its first one ("images"), when the
        frames are another demonstration's at the same steps ("layout": the same task and
        time in another layout, so only where things are differs), and when the instruction
        is another task's ("instruction"; None with one task). A policy that reads only the
        state history scores ~0 on all (measured: 0.004 and 0.002); frozen frames measure the
        use of *changing* frames, another layout the use of where the objects are."""
        batches = self._eval_batches(data, max_items)
        none = {"images": None, "layout": None, "instruction": None}
        if not batches or self.info.world > 1:
            return none
        sums, counts, adapter = dict.fromkeys(none, 0.0), dict.fromkeys(none, 0.0), self.learner.adapter()
        n_tasks = len(self.tokens.ids)
        for rows, (raw, batch) in zip(batches, self._eval_pass(batches, data)):
            m = batch["mask"].float()
            with self._autocast():
                acted = gmm_mode_mean(self.model(batch, adapter=adapter)).float()
                frozen = dict(batch, images=batch["images"][:, :1].expand_as(batch["images"]))
                moved = {"images": (gmm_mode_mean(self.model(frozen, adapter=adapter)).float(), m)}
                swapped = self._other_layouts(data, rows, raw)
                if swapped is not None:
                    other_raw, other_mask = swapped
                    other = to_model_batch(other_raw, self.model, self.tokens, self.info.device, None, None)
                    moved["layout"] = (gmm_mode_mean(self.model(dict(batch, images=other["images"]),
                                                                adapter=adapter)).float(), m * other_mask)
                if n_tasks > 1:
                    other = dict(batch, token_ids=self.tokens((raw["task"] + 1) % n_tasks))
                    moved["instruction"] = (gmm_mode_mean(self.model(other, adapter=adapter)).float(), m)
            for k, (a, mk) in moved.items():
                sums[k] += float(((a - acted).abs().mean(-1) * mk).sum())
                counts[k] += float(mk.sum())
        return {k: (round(sums[k] / counts[k], 4) if counts[k] else None) for k in none}

    @staticmethod
    def _other_layouts(data, rows: list[int], raw: dict) -> tuple[dict, torch.Tensor] | None:
        """`raw` with each row's frames taken from another demo of its task at the same steps,
        and the mask of steps valid in both; None if the data has no other demo to take."""
        if not hasattr(data, "other_layout"):
            return None
        others = [data.other_layout(i) for i in rows]
        if any(o is None for o in others):
            return None
        images = torch.stack([o["images"] for o in others])
        return dict(raw, images=images), torch.stack([o["mask"] for o in others]).float()

    # -- resume --------------------------------------------------------------------------
    def optimizer_state(self) -> tuple[dict[str, torch.Tensor], dict]:
        tensors, meta = {}, {"step": self.step, "scheduler": self.scheduler.state_dict()}
        index = {id(p): i for i, p in enumerate(self.learner.params)}
        for p, st in self.optimizer.state.items():
            i = index[id(p)]
            for k, v in st.items():
                tensors[f"opt.{i}.{k}"] = v if torch.is_tensor(v) else torch.tensor(v)
        return tensors, meta

    def load_optimizer_state(self, tensors: dict[str, torch.Tensor], meta: dict) -> None:
        self.step = int(meta["step"])
        for i, p in enumerate(self.learner.params):
            st = {k.split(".", 2)[2]: v.to(p.device) for k, v in tensors.items() if k.startswith(f"opt.{i}.")}
            if st:
                self.optimizer.state[p] = st
        self.scheduler.load_state_dict(meta["scheduler"])
        for group, lr in zip(self.optimizer.param_groups, self.scheduler.get_last_lr()):
            group["lr"] = lr  # the scheduler's state does not carry the groups' current lr

