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

from trainer.data import DataConfig, TaskDemos
from trainer.distributed import DistInfo
from trainer.loop import TrainingLoop, TrainConfig
from trainer.methods import Learner, Method


def stage_seed(cfg: TrainConfig, index: int) -> int:
    """The seed of stage `index`'s adapter initialisation and its previous-adapter noise:
    the same on every rank and in a resumed run."""
    return cfg.seed * 1009 + index


@dataclass
class Stage:
    method: Method
    index: int
    model: nn.Module
    learner: Learner
    loop: TrainingLoop
    instructions: list[str]        # the suite's own, per task index (without the replay's)
    state: object = None           # the method's cross-stage state (Method.new_state)

    def begin_finetune(self, epochs: int) -> TrainingLoop:
        """The method's second phase (PackNet: prune the stage's free weights, then train only
        what was kept). The stage's learner and loop become the fine-tuning ones; returns the loop."""
        self.learner = self.method.finetune_learner(self.state, self.model, self.index)
        self.loop = TrainingLoop(self.model, self.learner, self.loop.train, self.loop.cfg, self.loop.info,
                                 self.instructions, epochs=epochs)
        return self.loop

    def finish(self, n_batches: int = 20) -> None:
        """Fold the stage, at the model's current weights, into the method state (EWC's Fisher)."""
        self.method.finish(self.state, self.model, self.loop, self.index, n_batches=n_batches)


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
