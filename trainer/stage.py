"""One training stage: a method's learner and the loop that trains it on one suite.

`tail-train adapt` (one stage), `tail-train continual` (a stage per suite of the
curriculum) and `tail-bench train` (timed steps) all set a stage up through
`train_stage`, so the seeding, the learner, the ER replay data and the loop are the
same wherever a method trains. What each caller does with the loop, epochs with
metrics, evaluations and resume state, or timed steps, stays with the caller.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn

from trainer.baselines.ewc import OnlineEWC
from trainer.baselines.packnet import PackNet
from trainer.data import DataConfig, TaskDemos, training_data
from trainer.distributed import DistInfo
from trainer.loop import TrainingLoop, TrainConfig, consolidate_ewc
from trainer.methods import Learner, MethodSpec, stage_learner


def stage_seed(cfg: TrainConfig, index: int) -> int:
    """The seed of stage `index`'s adapter initialisation and its previous-adapter noise:
    the same on every rank and in a resumed run."""
    return cfg.seed * 1009 + index


@dataclass
class Stage:
    spec: MethodSpec
    index: int
    model: nn.Module
    learner: Learner
    loop: TrainingLoop
    instructions: list[str]        # the suite's own, per task index (without the replay's)
    ewc: OnlineEWC | None = None
    packnet: PackNet | None = None

    def packnet_finetune(self, epochs: int) -> TrainingLoop:
        """PackNet's second phase: prune the stage's free weights, then train only what was
        kept. The stage's learner and loop become the fine-tuning ones; returns the loop."""
        self.packnet.prune(self.model)
        params = self.packnet.begin(self.model, self.index, phase="finetune")
        self.learner = Learner(self.spec.name, params, packnet=self.packnet)
        self.loop = TrainingLoop(self.model, self.learner, self.loop.train, self.loop.cfg, self.loop.info,
                                 self.instructions, epochs=epochs)
        return self.loop

    def consolidate_ewc(self, n_batches: int = 20) -> int:
        """Fold this stage's Fisher, at the model's current weights, into the EWC state."""
        e = self.loop
        return consolidate_ewc(self.ewc, self.model, e.train, e, e.cfg, e.info, self.index, n_batches=n_batches)


def train_stage(spec: MethodSpec, model: nn.Module, index: int, tasks: list[TaskDemos],
                train: torch.utils.data.Dataset, cfg: TrainConfig, info: DistInfo, *,
                data_cfg: DataConfig | None = None, replay_tasks: list[TaskDemos] = (),
                prev_adapter: dict | None = None, ewc: OnlineEWC | None = None,
                packnet: PackNet | None = None) -> Stage:
    """Stage `index` of method `spec` on `tasks` (their training data `train`), ready to train.

    The model already holds the previous stage's weights, on its device. prev_adapter: the
    previous stage's adapter tensors (adapter methods start from them, plus seeded noise).
    replay_tasks: ER's buffer (every earlier suite's demos; other methods ignore it), read
    with `data_cfg` and indexed after the new tasks."""
    seed = stage_seed(cfg, index)
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)  # adapter initialisation
    learner = stage_learner(spec, model, index, prev_adapter, gen, ewc, packnet)
    instructions = [t.instruction for t in tasks]
    replay, replay_instructions = None, []
    if spec.name == "er" and replay_tasks:
        replay = training_data(list(replay_tasks), "train", data_cfg or DataConfig(), cfg.path, task_offset=len(tasks))
        replay_instructions = [t.instruction for t in replay_tasks]
    loop = TrainingLoop(model, learner, train, cfg, info, instructions + replay_instructions, replay)
    return Stage(spec, index, model, learner, loop, instructions, ewc, packnet)
