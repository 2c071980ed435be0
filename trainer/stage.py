"""One training stage: a method's learner and the loop that trains it on one suite.

`tail-train adapt` (one stage), `tail-train continual` (a stage per suite of the
curriculum) and `tail-bench train` (timed steps) all run a stage through this module:
`method_state` builds (or reads back) the method's cross-stage state, `train_stage` sets
the stage up (the seeding, the learner, the ER replay data, the loop), and after the
caller's epochs `Stage.finetune` runs the method's second phase (PackNet's prune and
fine-tune), `Stage.finish` folds the stage into the state (EWC's Fisher) and
`Stage.save_state` writes it. What each caller does with the training epochs, metrics,
evaluations and resume state, or timed steps, stays with the caller.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import torch
import torch.nn as nn

from trainer import artefacts as art
from trainer.data import DataConfig, TaskDemos
from trainer.distributed import DistInfo
from trainer.loop import TrainingLoop, TrainConfig
from trainer.methods import Learner, Method


def stage_seed(cfg: TrainConfig, index: int) -> int:
    """The seed of stage `index`'s adapter initialisation and its previous-adapter noise:
    the same on every rank and in a resumed run."""
    return cfg.seed * 1009 + index


def method_state(method: Method, model: nn.Module, path: Path | None = None) -> tuple[object, int | None]:
    """The method's cross-stage state (EWC's Fisher and anchor, PackNet's owners; None for
    methods without one), fresh, or as the stage that wrote `path` (Stage.save_state) left
    it; and that stage's index (None for a fresh state)."""
    state = method.new_state(model)
    if state is None or path is None:
        return state, None
    tensors, meta = art.load_tensors(path)
    state.load_state_tensors(tensors)
    return state, int(meta.get("stage", 0))


@dataclass
class Stage:
    method: Method
    index: int
    model: nn.Module
    learner: Learner
    loop: TrainingLoop
    instructions: list[str]        # the suite's own, per task index (without the replay's)
    state: object = None           # the method's cross-stage state (Method.new_state)

    def finetune(self, epochs: int | None = None,
                 after_epoch: Callable[[TrainingLoop, float], None] | None = None) -> int:
        """The method's second phase after the stage's training epochs, if it has one (PackNet:
        prune the stage's free weights, then train only what was kept, for the method's number
        of epochs or `epochs`; 0 prunes alone). The stage's learner and loop become the
        fine-tuning ones; `after_epoch(loop, train_loss)` follows each epoch. Returns the
        number of fine-tuning epochs (0 for the methods without the phase)."""
        cfg = self.loop.cfg
        default = self.method.finetune_epochs(cfg.epochs)
        if not default:
            return 0
        epochs = default if epochs is None else epochs
        self.learner = self.method.finetune_learner(self.state, self.model, self.index)
        self.loop = TrainingLoop(self.model, self.learner, self.loop.train, cfg, self.loop.info,
                                 self.instructions, epochs=epochs)
        for e in range(epochs):  # numbered after the training epochs: their own seeds
            loss = self.loop.train_epoch(cfg.epochs + e)
            if after_epoch is not None:
                after_epoch(self.loop, loss)
        return epochs

    def finish(self, n_batches: int = 20) -> None:
        """Fold the stage, at the model's current weights, into the method state (EWC's Fisher)."""
        self.method.finish(self.state, self.model, self.loop, self.index, n_batches=n_batches)

    def save_state(self, path: Path) -> None:
        """The method state after this stage, for the next one (`method_state` reads it)."""
        if self.state is not None:
            art.save_tensors(path, self.state.state_tensors(), {"stage": self.index})


def train_stage(method: Method, model: nn.Module, index: int, tasks: list[TaskDemos],
                train: torch.utils.data.Dataset, cfg: TrainConfig, info: DistInfo, *,
                data_cfg: DataConfig | None = None, replay_tasks: list[TaskDemos] = (),
                prev_adapter: dict | None = None, state=None) -> Stage:
    """Stage `index` of `method` on `tasks` (their training data `train`), ready to train.

    The model already holds the previous stage's weights, on its device. prev_adapter: the
    previous stage's adapter tensors (adapter methods start from them, plus seeded noise).
    replay_tasks: ER's buffer (every earlier suite's demos; other methods ignore it), read
    with `data_cfg` and indexed after the new tasks. state: the method's cross-stage state."""
    seed = stage_seed(cfg, index)
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)  # adapter initialisation
    learner = method.learner(model, index, prev_adapter, gen, state)
    instructions = [t.instruction for t in tasks]
    replay = method.replay_data(replay_tasks, data_cfg or DataConfig(), cfg.path, len(tasks))
    replay_instructions = [t.instruction for t in replay_tasks] if replay is not None else []
    loop = TrainingLoop(model, learner, train, cfg, info, instructions + replay_instructions, replay)
    return Stage(method, index, model, learner, loop, instructions, state)
