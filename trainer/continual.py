"""`tail-train continual`: the paper's curriculum of suites, for each method.

Per method and stage k: train on suite k, evaluating in simulation every `eval_every`
epochs (and after the last); keep the best model; then evaluate that kept model on every
earlier suite. TAIL and FPF evaluate suite i with suite i's own, untouched adapter file,
so their backward evaluations re-run earlier evaluations on the same files.

Resumable: after every evaluation the trained weights, the optimizer and the progress
(JSON) are saved; a re-run picks up after the last finished evaluation. Data order,
augmentations and dropout are seeded from (seed, epoch, step), so the resumed run is the
run that would have happened.

Layout of OUT/<method>/: progress.json; adapters/<suite>.safetensors (adapter methods) or
models/<suite>.safetensors (whole-model baselines) = the kept model of each stage;
eval/ (the weights under evaluation); state/ (resume state, method state per stage).
"""
from __future__ import annotations

import copy
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

from adapters.file import SUFFIX as ADAPTER_SUFFIX, adapter_id_of, load_adapter
from policy.checkpoint import load_base
from toolbox.command_line import tool_logger
from toolbox.files import atomic_copy
from trainer import artefacts as art
from sim_client.stats import format_rate, rate_record
from trainer.data import DataConfig, DataError, TaskDemos, WindowDataset, load_suite, training_data
from trainer.distributed import DistInfo, barrier
from trainer.evaluate import Evaluator, PolicySpec
from trainer.loop import TrainConfig
from trainer.methods import Method, parse_method
from trainer.stage import Stage, method_state, train_stage

LOG = tool_logger("tail-train")  # the same logger as trainer.commands'


@dataclass
class ContinualConfig:
    suites: list[str]
    methods: list[Method]
    data: str
    out: Path
    base: Path
    train: TrainConfig
    data_cfg: DataConfig = field(default_factory=DataConfig)
    eval_every: int = 5
    eval_episodes: int = 8          # 0: no simulation; keep the lowest validation loss instead
    packnet_finetune_epochs: int | None = None
    eval_placements: str = "held-out"  # or "sampled": fresh seeded layouts (any number of episodes)
    share_first_stage: bool = False  # ER takes FFT's first stage from OUT/fft (Method.first_stage_of)


# A method whose first stage trains exactly as another's (ER's as FFT's: nothing to replay
# yet) takes, with share_first_stage, that one's kept model and evaluations instead.
FIRST_STAGE_POLL_S = 30.0


@dataclass
class SuiteData:
    tasks: list[TaskDemos]
    sim_tasks: list[int]            # suite task index of each file (for simulation)
    train: torch.utils.data.Dataset  # trainer.data.training_data: windows or segments
    val: WindowDataset


def load_suites(cc: ContinualConfig, need_sim: bool) -> dict[str, SuiteData]:
    out = {}
    for suite in cc.suites:
        tasks = load_suite(cc.data, suite, cc.data_cfg)
        sim = match_files_to_tasks(suite, tasks) if need_sim else list(range(len(tasks)))
        out[suite] = SuiteData(tasks, sim, training_data(tasks, "train", cc.data_cfg, cc.train.path),
                               WindowDataset(tasks, "val", cc.data_cfg))
        if len(out[suite].val) == 0:
            if not need_sim:  # the validation loss is then the only score that picks the kept epoch
                raise DataError(f"{suite}: no validation demos and --eval-episodes 0, so nothing would score "
                                "the epochs: keep some for validation (--val-demos N >= 1) or evaluate in simulation")
            LOG.warning(f"{suite}: no validation demos (--val-demos {cc.data_cfg.val_demos}): the validation "
                        "loss is not measured (shown as -); the kept epoch is chosen by simulation")
    return out


def match_files_to_tasks(suite: str, tasks: list[TaskDemos]) -> list[int]:
    """The suite task index of each demonstration file, for simulation: the file's own
    tail_task_index, else its file stem or bddl_file_name stem (LIBERO names both after the
    task), else its instruction (the benchmark's or the BDDL `:language` text)."""
    from sim_client.hdf5_io import read_task_identity
    from sim_client.libero_file import problem_info
    from sim_client.suites import get_suite
    from trainer.evaluate import EvalError

    specs = get_suite(suite).tasks
    by_name = {t.name: t.index for t in specs}
    norm = lambda x: " ".join(x.lower().replace(",", " ").split())  # noqa: E731
    by_text = {norm(t.language): t.index for t in specs}
    by_text.update({norm(problem_info(t.bddl_file)["language_instruction"]): t.index for t in specs})
    out = []
    for task in tasks:
        ident = read_task_identity(Path(task.path))
        index = ident["task_index"] if 0 <= ident["task_index"] < len(specs) else None
        for key in (ident["stem"], ident["bddl_stem"]):
            index = by_name.get(key) if index is None else index
        index = by_text.get(norm(task.instruction)) if index is None else index
        if index is None:
            raise EvalError(f"{task.path}: no task of suite {suite!r} has its file name, bddl_file_name "
                            f"or instruction {task.instruction!r}")
        out.append(index)
    return out


class MethodRun:
    def __init__(self, cc: ContinualConfig, spec: Method, info: DistInfo, data: dict[str, SuiteData],
                 evaluator: Evaluator | None):
        self.cc, self.spec, self.info, self.data, self.evaluator = cc, spec, info, data, evaluator
        self.dir = Path(cc.out) / spec.name
        self.progress_path = self.dir / "progress.json"
        self.kept_dir = self.dir / ("adapters" if spec.uses_adapter else "models")

    # -- bookkeeping -------------------------------------------------------------------
    def load_progress(self) -> dict:
        if self.progress_path.exists():
            prog = art.read_json(self.progress_path)
            done = len(prog.get("history", [])) + (1 if prog.get("stage") else 0)
            if list(prog.get("suites", []))[:done] != self.cc.suites[:done]:
                raise art.StateError(f"{self.progress_path}: was run with suites {prog.get('suites')}; "
                                     "use a new --out or the same --suites order")
            return prog
        return {"method": self.spec.name, "suites": self.cc.suites, "history": [], "stage": None,
                "recipe": self.recipe()}

    def recipe(self) -> dict:
        """The training settings this method's stages run with, kept in its progress: methods
        of one curriculum may be run by separate invocations (in parallel, say) with their own."""
        t = self.cc.train
        return {"epochs": t.epochs, "batch_size": t.batch_size,
                "lr": t.lr_for(self.spec),
                "eval_every": self.cc.eval_every, "eval_episodes": self.cc.eval_episodes}

    def save_progress(self, prog: dict) -> None:
        if self.info.is_main:
            prog["suites"] = self.cc.suites
            art.write_json(self.progress_path, prog)

    def kept_path(self, suite: str) -> Path:
        return self.kept_dir / f"{suite}{ADAPTER_SUFFIX}"

    def method_state_file(self, stage: int) -> Path:
        """The method state stage `stage` left (Stage.save_state)."""
        return self.dir / "state" / f"method_{stage}.safetensors"

    def policy_for(self, kept_stage: int, eval_suite_stage: int) -> PolicySpec:
        """The policy that stage `kept_stage`'s model uses on suite `eval_suite_stage`."""
        suites = self.cc.suites
        if self.spec.uses_adapter:  # each suite with its own adapter file
            return PolicySpec(str(self.cc.base), str(self.kept_path(suites[eval_suite_stage])), "adapter",
                              label=f"{self.spec.name}/{suites[eval_suite_stage]}")
        spec = PolicySpec(str(self.cc.base), str(self.kept_path(suites[kept_stage])), "model",
                          label=f"{self.spec.name}/{suites[kept_stage]}")
        if self.spec.masks_per_suite:  # the owners of the stage's method state pick each suite's weights
            spec.packnet_state = str(self.method_state_file(kept_stage))
            spec.packnet_stage = eval_suite_stage
        return spec

    def evaluate(self, policy: PolicySpec, suite: str, record: list | None = None) -> float | None:
        """Success rate in simulation (rank 0 runs it; the others wait)."""
        result = None
        if self.info.is_main and self.evaluator is not None and self.cc.eval_episodes > 0:
            res = self.evaluator.evaluate(policy, suite, self.data[suite].sim_tasks, self.cc.eval_episodes)
            result = res.success
            wins = sum(e["success"] for e in res.episodes)
            LOG.info(f"  {self.spec.name}: {policy.label} on {suite}: {format_rate(wins, len(res.episodes))} "
                     f"episodes succeeded (Wilson 95%)")
            if record is not None:
                record.append({"suite": suite, "policy": policy.label, "artefact": Path(policy.artefact).name
                               if policy.artefact else None, "successes": wins, "episodes": len(res.episodes),
                               "ci95": rate_record(wins, len(res.episodes))["ci95"],
                               "per_task": res.to_json()["per_task"],
                               "steps": [e["steps"] for e in res.episodes],
                               "actions_sha256": [e["actions_sha256"] for e in res.episodes]})
        barrier(self.info)
        return result

    # -- one method through the curriculum ----------------------------------------------
    def run(self) -> dict:
        prog = self.load_progress()
        model, self.base_fp = load_base(self.cc.base)
        model.to(self.info.device)
        if self.cc.share_first_stage and self.spec.first_stage_of and not prog["history"] \
                and prog["stage"] is None:
            self._take_first_stage(prog, self.spec.first_stage_of)
        for k, suite in enumerate(self.cc.suites):
            if k < len(prog["history"]):
                continue
            self._run_stage(k, suite, model, prog, self._start_of_stage(k, model))
        return prog

    def _take_first_stage(self, prog: dict, donor_name: str) -> None:
        """Stage 0 from `donor_name`'s run in the same output folder: its kept model and its
        evaluations (relabelled, marked `taken_from`). Waits while a run beside this one is
        still training it; refuses a donor trained with another recipe."""
        donor = MethodRun(self.cc, parse_method(donor_name), self.info, self.data, None)
        waited = False
        while True:
            dprog = donor.load_progress() if donor.progress_path.exists() else None
            if dprog is not None and dprog.get("history"):
                break
            if not waited:
                LOG.info(f"  {self.spec.name}: waiting for {donor_name}'s first stage in {donor.progress_path} "
                         f"(it trains the same; --share-first-stage)")
                waited = True
            time.sleep(FIRST_STAGE_POLL_S)
        theirs, ours = dict(dprog.get("recipe") or {}), self.recipe()
        if theirs != ours:
            raise art.StateError(f"{donor.progress_path}: {donor_name}'s first stage was trained with {theirs}, "
                                 f"this run's recipe is {ours}; drop --share-first-stage or use the same settings")
        suite = self.cc.suites[0]
        stage = copy.deepcopy(dprog["history"][0])
        for e in stage.get("evals", []):
            e["policy"] = e["policy"].replace(f"{donor_name}/", f"{self.spec.name}/", 1)
        stage.update(taken_from=donor_name, state_file=None)
        if self.info.is_main:
            atomic_copy(donor.kept_path(suite), self.kept_path(suite))
        prog["history"].append(stage)
        self.save_progress(prog)
        barrier(self.info)
        LOG.info(f"  {self.spec.name}: first stage ({suite}) taken from {donor_name}: "
                 f"{stage['best']} success, kept model {self.kept_path(suite)}")

    def _start_of_stage(self, k: int, model):
        """Whole-model methods continue from the previous stage's kept model; returns the
        method state the previous stage left (fresh for the first)."""
        if k > 0 and not self.spec.uses_adapter:
            tensors, _ = art.load_tensors(self.kept_path(self.cc.suites[k - 1]))
            model.load_state_dict(tensors)
        return method_state(self.spec, model, self.method_state_file(k - 1) if k > 0 else None)[0]

    def _prev_adapter(self, k: int, model) -> dict | None:
        """The previous stage's kept adapter, checked against this base as tail-serve checks it."""
        if k == 0 or not self.spec.uses_adapter:
            return None
        path = self.kept_path(self.cc.suites[k - 1])
        return load_adapter(path, base_fingerprint=self.base_fp, policy_cfg=model.cfg)[0]

    def _training_meta(self, suite: str, stage: int) -> dict:
        t = self.cc.train
        return {"method": self.spec.name, "suite": suite, "stage": stage, "epochs": t.epochs,
                "batch_size": t.batch_size, "lr": t.lr, "adapter_lr": t.adapter_lr, "weight_decay": t.weight_decay,
                "warmup_steps": t.warmup_steps, "seed": t.seed, "curriculum": self.cc.suites}

    def _run_stage(self, k: int, suite: str, model, prog: dict, state) -> None:
        cc, sd = self.cc, self.data[suite]
        earlier = [t for s in cc.suites[:k] for t in self.data[s].tasks]  # ER's replay buffer
        stage = train_stage(self.spec, model, k, sd.tasks, sd.train, cc.train, self.info, data_cfg=cc.data_cfg,
                            replay_tasks=earlier, prev_adapter=self._prev_adapter(k, model), state=state)
        learner, loop = stage.learner, stage.loop
        st = prog["stage"]
        if st is not None and st["index"] == k and st.get("state_file"):
            tensors, meta = art.load_tensors(self.dir / "state" / st["state_file"])
            learner.load_trainable_state(model, {k2[4:]: v for k2, v in tensors.items() if k2.startswith("trn.")})
            loop.load_optimizer_state({k2: v for k2, v in tensors.items() if k2.startswith("opt.")}, meta["optimizer"])
        else:
            st = {"index": k, "suite": suite, "epoch": 0, "curve": [], "eval_epochs": [], "train_loss": [],
                  "val_loss": [], "best": None, "best_score": None, "phase": "train", "backward": []}
            prog["stage"] = st
        meta = self._training_meta(suite, k)
        eval_file = self.dir / "eval" / f"current-{suite}{ADAPTER_SUFFIX}"
        if st["phase"] == "train":
            for epoch in range(st["epoch"], cc.train.epochs):
                t0 = time.monotonic()
                st["train_loss"].append(loop.train_epoch(epoch))
                st["val_loss"].append(loop.validate(sd.val))
                if self.info.is_main:  # one line per epoch, also when the bars are off or piped
                    val = st["val_loss"][-1]
                    LOG.info(f"  {self.spec.name}/{suite} epoch {epoch + 1}/{cc.train.epochs}: train loss "
                             f"{st['train_loss'][-1]:.3f}, val loss {'-' if val is None else f'{val:.3f}'}, "
                             f"{time.monotonic() - t0:.0f} s")
                if (epoch + 1) % cc.eval_every and epoch + 1 != cc.train.epochs:
                    continue
                self._evaluate_and_keep(suite, model, learner, st, epoch + 1, eval_file, meta)
                st["epoch"] = epoch + 1
                # a new file per evaluation, named in the progress: a kill between the two
                # writes leaves the progress pointing at the state it describes
                st["state_file"] = f"train-{suite}-e{epoch + 1}.safetensors"
                self._save_train_state(self.dir / "state" / st["state_file"], learner, loop, model)
                self.save_progress(prog)
                self._remove_old_states(st["state_file"])
            st["phase"] = "finetune" if self.spec.finetune_epochs(cc.train.epochs) else "backward"
            self.save_progress(prog)
        if st["phase"] == "finetune":
            self._finetune(stage, suite, st, eval_file, meta)
            self._end_of_stage(stage)  # owners, before the backward evals use them
            st["method_state_saved"] = True
            st["phase"] = "backward"
            self.save_progress(prog)
        if st["phase"] == "backward":
            if not st.get("method_state_saved"):
                self._end_of_stage(stage)
                st["method_state_saved"] = True
                self.save_progress(prog)
            for i in range(len(st["backward"]), k):
                st["backward"].append(self.evaluate(self.policy_for(k, i), cc.suites[i], st.setdefault("evals", [])))
                self.save_progress(prog)
            prog["history"].append(st)
            prog["stage"] = None
            self.save_progress(prog)

    def _score(self, success: float | None, val_loss: float | None) -> float:
        if success is not None:
            return success
        return -val_loss if val_loss is not None else -math.inf

    def _evaluate_and_keep(self, suite, model, learner, st, epoch, eval_file, meta) -> None:
        if self.info.is_main:
            # named after the kept copy it may become, so `current-<suite>` never reaches a label
            art.write_artefact(eval_file, model, learner, self.base_fp, suite, self.data[suite].tasks, meta,
                               {"epoch": epoch}, adapter_id=adapter_id_of(self.kept_path(suite)))
        barrier(self.info)
        spec = PolicySpec(str(self.cc.base), str(eval_file), "adapter" if self.spec.uses_adapter else "model",
                          label=f"{self.spec.name}/{suite}")
        success = self.evaluate(spec, suite, st.setdefault("evals", []))
        st["curve"].append(success)
        st["eval_epochs"].append(epoch)
        score = self._score(success, st["val_loss"][-1])
        if st["best_score"] is None or score > st["best_score"] or self.spec.keeps_last:
            st["best_score"], st["best"], st["best_epoch"] = score, success, epoch
            if self.info.is_main:
                self._keep(eval_file, suite)

    def _keep(self, eval_file: Path, suite: str) -> None:
        atomic_copy(eval_file, self.kept_path(suite))  # a watching tail-serve sees the old file or the new one

    def _save_train_state(self, path: Path, learner, loop, model) -> None:
        if not self.info.is_main:
            return
        opt_t, opt_meta = loop.optimizer_state()
        tensors = {f"trn.{k}": v for k, v in learner.trainable_state(model).items()}
        tensors.update(opt_t)
        art.save_tensors(path, tensors, {"optimizer": opt_meta})

    def _remove_old_states(self, keep: str) -> None:
        if self.info.is_main:
            for f in (self.dir / "state").glob("train-*.safetensors"):
                if f.name != keep:
                    f.unlink(missing_ok=True)

    def _finetune(self, stage: Stage, suite: str, st, eval_file, meta) -> None:
        """The method's second phase (PackNet: prune the stage's free weights to 25%, fine-tune
        what was kept), from the end of the training phase; keep that model."""
        tensors, _ = art.load_tensors(self.dir / "state" / st["state_file"])  # the end of the training phase (also after a resume)
        stage.learner.load_trainable_state(stage.model, {k2[4:]: v for k2, v in tensors.items() if k2.startswith("trn.")})

        def record(loop, train_loss: float) -> None:
            st["train_loss"].append(train_loss)
            st["val_loss"].append(loop.validate(self.data[suite].val))

        epochs = stage.finetune(self.cc.packnet_finetune_epochs or None, record)  # 0 on the command line: the default
        self._evaluate_and_keep(suite, stage.model, stage.learner, st, self.cc.train.epochs + epochs, eval_file, meta)

    def _end_of_stage(self, stage: Stage) -> None:
        """Method state after the stage (EWC: Fisher at the kept model; PackNet: owners)."""
        if stage.state is not None:
            kept, _ = art.load_tensors(self.kept_path(self.cc.suites[stage.index]))
            stage.model.load_state_dict(kept)  # a stage finishes at the model it keeps
            stage.finish()
            if self.info.is_main:
                stage.save_state(self.method_state_file(stage.index))
        barrier(self.info)


def run_continual(cc: ContinualConfig, info: DistInfo, workers: int = 1, eval_max_steps: int | None = None,
                  fast_render: bool = False, log=print) -> dict:
    """Every method through the curriculum, then results.json, table.md and the plots."""
    from trainer.report import write_reports

    need_sim = cc.eval_episodes > 0
    if Path(cc.base).is_file():  # windows as long as the base's decoder context
        cc.data_cfg = cc.data_cfg.for_model(load_base(cc.base, verify=False)[0].cfg)
    data = load_suites(cc, need_sim)
    evaluator = (Evaluator(workers, eval_max_steps, fast_render, log_path=Path(cc.out) / "eval_workers.log",
                           placements=cc.eval_placements, seed=cc.train.seed)
                 if (need_sim and info.is_main) else None)
    config = {"suites": cc.suites, "methods": [m.name for m in cc.methods], "epochs": cc.train.epochs,
              "batch_size": cc.train.batch_size, "lr": cc.train.lr, "adapter_lr": cc.train.adapter_lr,
              "eval_every": cc.eval_every, "eval_episodes": cc.eval_episodes,
              "eval_max_steps": eval_max_steps, "seed": cc.train.seed, "base": str(cc.base),
              "share_first_stage": cc.share_first_stage,
              "tasks_per_suite": {s: [t.name for t in d.tasks] for s, d in data.items()},
              "train_demos_per_task": cc.data_cfg.max_demos or cc.data_cfg.train_demos, "world_size": info.world}
    progress: dict[str, dict] = {}
    try:
        for spec in cc.methods:
            run = MethodRun(cc, spec, info, data, evaluator)
            log(f"method {spec.name}: {len(cc.suites)} stages -> {run.dir}")
            progress[spec.name] = run.run()
            if info.is_main:
                write_reports(cc.out, cc.suites, progress, config)
    finally:
        if evaluator is not None:
            evaluator.close()
    results = write_reports(cc.out, cc.suites, progress, config) if info.is_main else {}
    barrier(info)
    return results
