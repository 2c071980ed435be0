"""Trainer: the curriculum end to end, resume after a kill, 2-process DDP, simulation evaluation."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from trainer import commands
from trainer.synthetic import write_suite

ROOT = Path(__file__).resolve().parent.parent
TINY = dict(image_size=32, patch_size=16, vision_width=32, vision_layers=1, vision_heads=2, text_width=32,
            text_layers=1, text_heads=2, embed_dim=32, state_width=16, film_hidden=16, n_embd=32, n_layer=2,
            n_head=2, head_hidden=32, dropout=0.0)
ENV = dict(os.environ, OMP_NUM_THREADS="1", MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("cl")
    for i, suite in enumerate(("spatial", "goal")):
        write_suite(root / "demos", suite, n_tasks=1, n_demos=4, steps=8, image_size=32, seed=i)
    base = root / "base.safetensors"
    # no state noise: its draws differ per rank, and the DDP test compares one process with two
    commands.run_init("small", {**TINY, "state_noise": 0.0}, base, seed=0)
    return root, base


def _continual(root: Path, base: Path, out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "trainer", "continual", "--suites", "spatial,goal", "--methods", "lora,fft",
            "--data", str(root / "demos"), "--out-dir", str(out), "--base", str(base), "--epochs", "3",
            "--eval-every", "1", "--batch-size", "8", "--no-progress", "--precision", "fp32", *extra]


def _kept(out: Path) -> dict[str, torch.Tensor]:
    tensors = {}
    for f in sorted(out.glob("*/*/*.safetensors")):
        if f.parent.name in ("adapters", "models"):
            tensors.update({f"{f.parent.parent.name}/{f.stem}/{k}": v for k, v in load_file(f).items()})
    return tensors


def _strip(results: dict) -> dict:
    return {m: {k: r[k] for k in ("curves", "train_loss", "val_loss", "success")} for m, r in results["methods"].items()}


def test_resume_after_kill_gives_the_uninterrupted_result(setup):
    root, base = setup
    full, cut = root / "full", root / "cut"
    done = subprocess.run(_continual(root, base, full, "--eval-episodes", "0"), env=ENV, cwd=ROOT,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    proc = subprocess.Popen(_continual(root, base, cut, "--eval-episodes", "0"), env=ENV, cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    progress = cut / "lora" / "progress.json"
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:  # kill after the first saved evaluation
        try:
            if json.loads(progress.read_text())["stage"]["epoch"] >= 1:
                break
        except (OSError, ValueError, KeyError, TypeError):
            pass
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (cut / "results.json").exists() or proc.returncode == 0
    again = subprocess.run(_continual(root, base, cut, "--eval-episodes", "0"), env=ENV, cwd=ROOT,
                           capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr[-2000:]
    a, b = json.loads((full / "results.json").read_text()), json.loads((cut / "results.json").read_text())
    assert _strip(a) == _strip(b)
    # each method's results say what it was trained with (kept in its progress across the kill)
    assert a["methods"]["lora"]["recipe"] == b["methods"]["lora"]["recipe"]
    assert b["methods"]["fft"]["recipe"] == {"epochs": 3, "batch_size": 8, "lr": 1e-4, "eval_every": 1, "eval_episodes": 0}
    ka, kb = _kept(full), _kept(cut)
    assert ka.keys() == kb.keys() and len(ka) > 0
    assert all(torch.equal(ka[k], kb[k]) for k in ka)
    assert (cut / "table.md").exists() and (cut / "success.png").exists() and (cut / "loss.png").exists()


@pytest.mark.slow
def test_two_process_ddp_matches_one_process(setup):
    root, base = setup
    args = ["adapt", "--base", str(base), "--suite", "spatial", "--method", "lora", "--data", str(root / "demos"),
            "--epochs", "1", "--max-steps", "3", "--batch-size", "4", "--no-progress", "--precision", "fp32"]
    one = subprocess.run([sys.executable, "-m", "trainer", *args, "--out-dir", str(root / "one")], env=ENV, cwd=ROOT,
                         capture_output=True, text=True, timeout=300)
    assert one.returncode == 0, one.stderr[-2000:]
    torchrun = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", "-m", "trainer"]
    two = subprocess.run([*torchrun, *args, "--out-dir", str(root / "two")], env=ENV, cwd=ROOT,
                         capture_output=True, text=True, timeout=300)
    assert two.returncode == 0, two.stderr[-2000:]
    a, b = load_file(root / "one" / "spatial.safetensors"), load_file(root / "two" / "spatial.safetensors")
    assert a.keys() == b.keys()
    assert max((a[k] - b[k]).abs().max().item() for k in a) < 1e-5
    assert any((v != 0).any() for k, v in a.items() if k.endswith(".lora.B"))  # it trained (B starts at 0)


@pytest.mark.slow
def test_continual_with_simulation_reevaluates_earlier_adapters(setup):
    root, base = setup
    out = root / "sim"
    res = subprocess.run(_continual(root, base, out, "--eval-episodes", "1", "--episode-steps", "2",
                                    "--epochs", "2"), env=ENV, cwd=ROOT, capture_output=True, text=True, timeout=600)
    workers_log = out / "eval_workers.log"   # the evaluation workers' stderr: says why an episode could not run
    assert res.returncode == 0, (res.stderr[-2000:], workers_log.read_text()[-2000:] if workers_log.exists() else "")
    results = json.loads((out / "results.json").read_text())
    lora = results["methods"]["lora"]
    assert len(lora["success"]) == 2 and lora["success"][1][0] is not None and lora["bwt"][1] == 0.0
    prog = json.loads((out / "lora" / "progress.json").read_text())
    backward = [e for e in prog["history"][1]["evals"] if e["suite"] == "spatial"]
    assert backward and backward[0]["artefact"] == "spatial.safetensors"  # suite 0's own adapter file, re-run
    e1, e2 = prog["history"][0]["evals"]  # epochs 1 and 2 of stage 0: the weights changed, so did the actions
    assert e1["actions_sha256"] != e2["actions_sha256"], prog["history"][0]["evals"]
    best = e2 if prog["history"][0]["best_epoch"] == 2 else e1  # the evaluation that gave F_0
    assert backward[0]["actions_sha256"] == best["actions_sha256"], (backward, best)  # the re-run acted identically
    assert results["methods"]["fft"]["fwt"] is not None


def test_er_taking_ffts_first_stage_ends_where_er_training_it_ends(setup):
    """--share-first-stage: ER's first stage (nothing to replay yet) is FFT's; taking it from
    OUT/fft gives the kept models of an ER run that trains it itself, and a donor trained
    with another recipe is refused."""
    root, base = setup
    own, shared = root / "er-own", root / "er-shared"
    for out, methods, extra in ((own, "fft,er", ()), (shared, "fft,er", ("--share-first-stage",))):
        cmd = [a if a != "lora,fft" else methods for a in _continual(root, base, out, "--eval-episodes", "0", *extra)]
        res = subprocess.run(cmd, env=ENV, cwd=ROOT, capture_output=True, text=True, timeout=300)
        assert res.returncode == 0, res.stderr[-2000:]
    a, b = _kept(own), _kept(shared)
    assert a.keys() == b.keys() and any(k.startswith("er/goal/") for k in a)
    assert all(torch.equal(a[k], b[k]) for k in a)  # stage 0 taken, stage 1 trained from it: the same weights
    stage0 = json.loads((shared / "er" / "progress.json").read_text())["history"][0]
    assert stage0["taken_from"] == "fft"
    own0 = json.loads((own / "er" / "progress.json").read_text())["history"][0]
    assert stage0["train_loss"] == own0["train_loss"] and "taken_from" not in own0
    # a third run whose recipe differs from the FFT run already in the folder is refused, in one line
    bad = [a if a != "lora,fft" else "er" for a in _continual(root, base, shared, "--eval-episodes", "0",
                                                              "--share-first-stage", "--lr", "3e-4")]
    (shared / "er" / "progress.json").unlink()
    res = subprocess.run(bad, env=ENV, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode != 0 and "drop --share-first-stage" in res.stderr, res.stderr[-2000:]
