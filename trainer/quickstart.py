"""tail quickstart: the whole system on the embedded default, from demonstrations to a
served, hot-swapped, recorded policy, in one command.

  tail quickstart                              # the shipped base; everything under work/quickstart/
  tail quickstart --from-scratch --fresh       # record kitchen demos and pretrain a base first

  1. demos     tail-demos generates demonstrations for the adaptation suite's tasks
  2. base      the shipped small base (results/learning/base.safetensors, pretrained on
               LIBERO-Spatial tasks 2-7); with --from-scratch, tail-demos also records a
               few kitchen tasks and tail-train pretrains a base on them
  3. serve     tail-serve starts with an empty adapter folder (peer-to-peer Zenoh on a Unix socket)
  4. live      tail-sim runs episodes against it while a separate tail-train process trains
               the suite's LoRA adapter and drops its file into the folder twice (part-way
               and final): the client's steps are answered by `base`, then version 1, then 2
  5. report    success per task, served versions, latency, and where everything is

Every finished stage is cached under --work-dir; a second run skips to serving and replays the
hot swap with the cached adapter versions. Each tool runs as its own process, exactly as
an operator would run it; this module only orchestrates them.
"""
from __future__ import annotations

import argparse
import json
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from toolbox.command_line import parser, print_json, run, subparser
from toolbox.files import atomic_copy, atomic_write_text

from trainer.quickstart_report import episode_timeline, format_report

BIN = Path(sys.executable).parent
SHIPPED_BASE = Path(__file__).resolve().parents[1] / "results" / "learning" / "base.safetensors"


@dataclass
class Plan:
    work: Path
    kitchen_tasks: str = "0,7,9"  # close / open the top drawer, bowl on the plate: short, reliable expert tasks
    suite: str = "spatial"
    suite_tasks: str = "0,1"
    demos: int = 20               # per task: 16 training + 4 validation
    workers: int = 2
    from_scratch: bool = False    # pretrain a base on kitchen demos instead of the shipped one
    pretrain_epochs: int = 8
    adapt_epochs: int = 16        # version 1 (results/learning/ABLATIONS.md section 7)
    refine_epochs: int = 12       # version 2: more epochs from version 1 at half the learning rate
    episodes: int = 5             # per task in the final round
    max_steps: int | None = None  # None: the suite's own step limit
    port: int = 7447
    namespace: str = "tail"
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def adapters(self) -> Path:
        return self.work / "adapters"

    @property
    def versions(self) -> Path:
        return self.work / "adapter_versions"

    @property
    def base(self) -> Path:
        return self.work / "base" / "base.safetensors" if self.from_scratch else SHIPPED_BASE

    @property
    def stamp(self) -> Path:
        return self.work / "stages.json"


def _tool(name: str) -> str:
    path = BIN / name
    return str(path) if path.exists() else name


def _say(msg: str) -> None:
    print(f"[tail] {msg}", flush=True)


def _stream(proc: subprocess.Popen, label: str, sink: list[str] | None = None) -> threading.Thread:
    def pump():
        for line in proc.stdout:
            line = line.rstrip("\n")
            if sink is not None:
                sink.append(line)
            print(f"[{label}] {line}", flush=True)
    t = threading.Thread(target=pump, daemon=True)
    t.start()
    return t


def _run(cmd: list[str], label: str) -> list[str]:
    out: list[str] = []
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1)
    _stream(proc, label, out).join()
    if proc.wait() != 0:
        raise SystemExit(f"tail quickstart: {label} failed (exit {proc.returncode}): {' '.join(cmd)}")
    return out


def _stages(plan: Plan) -> dict:
    return json.loads(plan.stamp.read_text()) if plan.stamp.exists() else {}


def _mark(plan: Plan, stage: str, seconds: float, **info) -> None:
    done = _stages(plan)
    done[stage] = {"seconds": round(seconds, 1), **info}
    atomic_write_text(plan.stamp, json.dumps(done, indent=2))


def _stage(plan: Plan, name: str, fn) -> None:
    if name in _stages(plan):
        plan.timings[name] = 0.0
        _say(f"stage {name}: cached ({_stages(plan)[name]['seconds']} s when it ran)")
        return
    _say(f"stage {name} ...")
    t0 = time.monotonic()
    fn()
    plan.timings[name] = time.monotonic() - t0
    _mark(plan, name, plan.timings[name])
    _say(f"stage {name}: done in {plan.timings[name]:.0f} s")


def stage_demos(plan: Plan) -> None:
    suites = ([("kitchen", plan.kitchen_tasks)] if plan.from_scratch else []) + [(plan.suite, plan.suite_tasks)]
    for suite, tasks in suites:
        _run([_tool("tail-demos"), "generate", "--suite", suite, "--tasks", tasks, "--demos", str(plan.demos),
              "--valid", str(max(1, plan.demos // 5)), "--out-dir", str(plan.work / "demos"), "--workers",
              str(plan.workers), "--fast-render"], "demos")


# results/learning/ABLATIONS.md. The adapter trains on one torch thread: tail-sim and tail-serve
# share the two cores with it during the live stage, and a second thread then costs more than it gives.
# Its epochs are scored every fourth (and the last): scoring every epoch cost ~13 s of a ~54 s epoch.
AUGMENT = ["--augment-geometry", "shift"]
TRAIN_RECIPE = [*AUGMENT, "--threads", "1", "--score-every", "4"]
ADAPTER_LR = 2e-3


def stage_pretrain(plan: Plan) -> None:
    _run([_tool("tail-train"), "pretrain", "--suite", "kitchen", "--data", str(plan.work / "demos"),
          "--preset", "small", "--out-dir", str(plan.base.parent), "--epochs", str(plan.pretrain_epochs),
          "--val-demos", str(max(1, plan.demos // 5)), "--lr", "5e-4", "--batch-size", "8", *AUGMENT, "--threads", "2"], "pretrain")


class VersionKeeper(threading.Thread):
    """Copies each new version of the suite's adapter file aside, for the cached replay."""

    def __init__(self, plan: Plan):
        super().__init__(daemon=True)
        self.plan, self.stop, self.kept = plan, threading.Event(), 0
        self.path = plan.adapters / f"{plan.suite}.safetensors"

    def run(self) -> None:
        seen = None
        while not self.stop.wait(0.2):
            try:
                st = self.path.stat()
            except FileNotFoundError:
                continue
            if (st.st_mtime_ns, st.st_size) != seen:
                seen = (st.st_mtime_ns, st.st_size)
                self.kept += 1
                shutil.copy2(self.path, self.plan.versions / f"{self.plan.suite}.v{self.kept}.safetensors")


def _sim_round(plan: Plan, mcap_dir: Path, episodes: int, seed: int, workers: int = 1) -> dict:
    """One tail-sim run (its own process, as an operator would start it); returns its summary."""
    summary_path = mcap_dir / f"summary_seed{seed}.json"
    steps = ["--episode-steps", str(plan.max_steps)] if plan.max_steps else []
    proc = subprocess.Popen([_tool("tail-sim"), "run", "--suite", plan.suite, "--tasks", plan.suite_tasks,
                             "--episodes", str(episodes), "--adapter", plan.suite, "--fallback", "base",
                             "--workers", str(workers), *steps, "--mcap-dir", str(mcap_dir),
                             "--namespace", plan.namespace, "--port", str(plan.port),
                             "--server-wait", "60", "--seed", str(seed), "--summary", str(summary_path), "--fast-render"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1)
    _stream(proc, "sim").join()
    if proc.wait() not in (0, 1):  # 1 = some episodes failed, which is a result, not an error
        raise SystemExit(f"tail quickstart: tail-sim failed (exit {proc.returncode})")
    return json.loads(summary_path.read_text())


def _drop_as_episodes_start(plan: Plan, mcap_dir: Path, versions: list[Path]) -> None:
    """Cached replay of the hot swap: version k goes in when episode k + 1 starts recording."""
    for k, v in enumerate(versions, start=1):
        while len(list(mcap_dir.glob("*.mcap"))) < k + 1:
            time.sleep(0.2)
        _say(f"dropping cached {v.name} into {plan.adapters} (copy + atomic rename)")
        atomic_copy(v, plan.adapters / f"{plan.suite}.safetensors")  # as an operator drops a file


class AdapterTraining(threading.Thread):
    """The suite's LoRA adapter in two tail-train processes, each dropping its file into the
    served folder when it ends (versions 1 and 2): `adapt_epochs` at ADAPTER_LR, then
    `refine_epochs` more from that file at half the rate (results/learning/ABLATIONS.md
    section 7: the same 28 epochs as one run at the full rate were not measured)."""

    def __init__(self, plan: Plan):
        super().__init__(daemon=True)
        self.plan, self.proc, self.failed, self._stopped = plan, None, "", False

    def _stage(self, epochs: int, lr: float, init_from: Path | None) -> bool:
        plan = self.plan
        cmd = [_tool("tail-train"), "adapt", "--base", str(plan.base), "--suite", plan.suite, "--method", "lora",
               "--data", str(plan.work / "demos"), "--out-dir", str(plan.adapters), "--epochs", str(epochs),
               "--val-demos", str(max(1, plan.demos // 5)), "--batch-size", "8", "--adapter-lr", f"{lr:g}",
               *(["--init-from", str(init_from), "--force"] if init_from else []), *TRAIN_RECIPE]  # refines in place
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1)
        _stream(self.proc, "adapt").join()
        if self.proc.wait() != 0 and not self._stopped:
            self.failed = f"tail-train adapt failed (exit {self.proc.returncode}): {' '.join(cmd)}"
        return not self.failed and not self._stopped

    def run(self) -> None:
        adapter = self.plan.adapters / f"{self.plan.suite}.safetensors"
        if self._stage(self.plan.adapt_epochs, ADAPTER_LR, None) and self.plan.refine_epochs > 0:
            self._stage(self.plan.refine_epochs, ADAPTER_LR / 2, adapter)

    def stop(self) -> None:
        self._stopped = True
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()


def stage_live(plan: Plan, cached: bool) -> dict:
    """tail-serve up; tail-sim rounds while the adapter arrives (trained now, or replayed from cache)."""
    if plan.adapters.exists():
        shutil.rmtree(plan.adapters)
    plan.adapters.mkdir(parents=True)
    plan.versions.mkdir(parents=True, exist_ok=True)
    mcap_dir = plan.work / "episodes" / time.strftime("%Y%m%d-%H%M%S")
    serve = subprocess.Popen([_tool("tail-serve"), "--base", str(plan.base), "--adapters", str(plan.adapters),
                              "--namespace", plan.namespace, "--port", str(plan.port), "--summary-s", "30"],
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1)
    serve_log: list[str] = []
    _stream(serve, "serve", serve_log)
    rounds: list[dict] = []
    trainer = None
    try:
        if cached:
            # one tail-sim run; each cached version is dropped in as the next episode starts
            versions = sorted(plan.versions.glob(f"{plan.suite}.v*.safetensors"), key=lambda p: int(p.stem.split(".v")[-1]))
            dropper = threading.Thread(target=_drop_as_episodes_start, args=(plan, mcap_dir, versions), daemon=True)
            dropper.start()
            rounds.append(_sim_round(plan, mcap_dir, plan.episodes, 100))
            dropper.join(timeout=1.0)
        else:
            for old in plan.versions.glob(f"{plan.suite}.v*.safetensors"):
                old.unlink()
            keeper = VersionKeeper(plan)
            keeper.start()
            trainer = AdapterTraining(plan)
            trainer.start()
            seed = 0
            while trainer.is_alive():  # keep the robot busy while its adapter trains
                rounds.append(_sim_round(plan, mcap_dir, 1, seed))
                seed += 1
            trainer.join()
            if trainer.failed:
                raise SystemExit(f"tail quickstart: {trainer.failed}")
            time.sleep(0.5)
            keeper.stop.set()
            keeper.join()
            time.sleep(1.0)  # the server scans its folder every 150 ms
            _say(f"final round: {plan.episodes} episodes per task with the final adapter")
            rounds.append(_sim_round(plan, mcap_dir, plan.episodes, 100, workers=plan.workers))
    finally:
        if trainer is not None:
            trainer.stop()
        serve.send_signal(signal.SIGTERM)
        try:
            serve.wait(timeout=30)
        except subprocess.TimeoutExpired:
            serve.kill()
    return {"summary": rounds[-1], "rounds": rounds, "mcap_dir": mcap_dir, "timeline": episode_timeline(mcap_dir),
            "serve_events": [line for line in serve_log if " adapter " in line]}


def main(argv: list[str] | None = None) -> int:
    return run(_main, argv)


def build_parser() -> argparse.ArgumentParser:
    ap = parser("tail", "\n\n".join(__doc__.split("\n\n")[:2]))  # what it is, and the examples
    sub = ap.add_subparsers(dest="command", required=True)
    q = subparser(sub, "quickstart", "demos -> base -> tail-serve + tail-sim with a hot-swapped adapter", __doc__)
    q.add_argument("--work-dir", default=None,
                   help="working folder; finished stages are cached here (default work/quickstart, or "
                        "work/quickstart-from-scratch with --from-scratch)")
    q.add_argument("--kitchen-tasks", default=Plan.kitchen_tasks, help="with --from-scratch: kitchen tasks to pretrain on")
    q.add_argument("--suite", default=Plan.suite, help="the suite the adapter is trained for")
    q.add_argument("--suite-tasks", default=Plan.suite_tasks, help="its tasks, e.g. 0,1")
    q.add_argument("--demos", type=int, default=Plan.demos, help="demonstrations per task")
    q.add_argument("--workers", type=int, default=Plan.workers, help="parallel demonstration workers")
    q.add_argument("--from-scratch", action="store_true",
                   help="record kitchen demos and pretrain a base on them instead of using the shipped base")
    q.add_argument("--pretrain-epochs", type=int, default=Plan.pretrain_epochs, help="with --from-scratch")
    q.add_argument("--adapt-epochs", type=int, default=Plan.adapt_epochs,
                   help="epochs of the adapter's first training run (its file is version 1)")
    q.add_argument("--refine-epochs", type=int, default=Plan.refine_epochs,
                   help="epochs of the second run, from version 1 at half the learning rate (version 2; 0: none)")
    q.add_argument("--episodes", type=int, default=Plan.episodes, help="episodes per task in the final round (one per task per round while the adapter trains)")
    q.add_argument("--episode-steps", type=int, default=Plan.max_steps, help="step limit per episode (default: the suite's)")
    q.add_argument("--port", type=int, default=Plan.port, help="tail-serve's --port (the name of its Unix socket)")
    q.add_argument("--json", action="store_true", help="print the report as one JSON object, the last stdout line")
    q.add_argument("--fresh", action="store_true", help="forget every cached stage first")
    return ap


def _main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    work = args.work_dir or ("work/quickstart-from-scratch" if args.from_scratch else "work/quickstart")
    plan = Plan(work=Path(work), kitchen_tasks=args.kitchen_tasks, suite=args.suite, suite_tasks=args.suite_tasks,
                demos=args.demos, workers=args.workers, from_scratch=args.from_scratch,
                pretrain_epochs=args.pretrain_epochs, adapt_epochs=args.adapt_epochs,
                refine_epochs=args.refine_epochs, episodes=args.episodes,
                max_steps=args.episode_steps, port=args.port)
    if not plan.from_scratch and not plan.base.is_file():
        print(f"tail quickstart: the shipped base {plan.base} is missing; pass --from-scratch to pretrain one",
              file=sys.stderr)
        return 2
    if args.fresh and plan.work.exists():
        shutil.rmtree(plan.work)
    plan.work.mkdir(parents=True, exist_ok=True)
    _say(f"base: {plan.base}" + (" (pretrained here on kitchen demos)" if plan.from_scratch else
                                 " (the shipped base, pretrained on LIBERO-Spatial tasks 2-7; --from-scratch pretrains one)"))
    t0 = time.monotonic()
    _stage(plan, "demos", lambda: stage_demos(plan))
    if plan.from_scratch:
        _stage(plan, "pretrain", lambda: stage_pretrain(plan))
    cached = "adapt" in _stages(plan) and any(plan.versions.glob(f"{plan.suite}.v*.safetensors"))
    _say("stage live: tail-serve + tail-sim" + (" (replaying cached adapter versions)" if cached else " + tail-train adapt"))
    t1 = time.monotonic()
    live = stage_live(plan, cached)
    plan.timings["live"] = time.monotonic() - t1
    if not cached:
        _mark(plan, "adapt", plan.timings["live"])
    plan.timings["total"] = time.monotonic() - t0
    print(format_report(plan, live), flush=True)
    if args.json:
        print_json({"work_dir": str(plan.work), "timings_s": plan.timings, **live})
    return 0


if __name__ == "__main__":
    sys.exit(main())
