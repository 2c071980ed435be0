"""Continual-learning report: Wilson intervals, episode counts per point and cell, the plots."""
from __future__ import annotations

import json

import pytest
from PIL import Image

from trainer.report import method_results, write_reports
from trainer.report_plots import wilson

SUITES = ["spatial", "goal"]


def _eval(suite: str, wins: int, n: int = 4) -> dict:
    return {"suite": suite, "policy": "x", "artefact": f"{suite}.safetensors", "successes": wins, "episodes": n,
            "per_task": {}, "steps": [], "actions_sha256": [f"{suite}-{wins}"]}


def _progress(method: str, backward_wins: int) -> dict:
    s0 = {"index": 0, "suite": "spatial", "curve": [0.25, 0.75], "eval_epochs": [1, 2], "best": 0.75,
          "best_epoch": 2, "backward": [], "train_loss": [1.0, 0.4], "val_loss": [1.2, 0.6],
          "evals": [_eval("spatial", 1), _eval("spatial", 3)]}
    s1 = {"index": 1, "suite": "goal", "curve": [0.5, 0.25], "eval_epochs": [1, 2], "best": 0.5, "best_epoch": 1,
          "backward": [backward_wins / 4], "train_loss": [0.9, -0.3], "val_loss": [1.0, -0.1],
          "evals": [_eval("goal", 2), _eval("goal", 1), _eval("spatial", backward_wins)]}
    return {"method": method, "suites": SUITES, "history": [s0, s1], "stage": None}


def test_wilson_interval_known_values():
    assert wilson(0, 10) == pytest.approx((0.0, 0.2775), abs=1e-4)
    assert wilson(5, 10) == pytest.approx((0.2366, 0.7634), abs=1e-4)
    assert wilson(10, 10) == pytest.approx((0.7225, 1.0), abs=1e-4)
    assert wilson(0, 0) == (0.0, 1.0)


def test_counts_follow_the_curves_and_the_success_matrix():
    r = method_results(_progress("lora", 3), len(SUITES))
    assert r["curve_counts"] == [[[1, 4], [3, 4]], [[2, 4], [1, 4]]]
    assert r["success"] == [[0.75, None], [0.75, 0.5]]
    assert r["success_counts"] == [[[3, 4], None], [[3, 4], [2, 4]]]  # kept = each stage's best evaluation


def test_reports_write_the_three_plots(tmp_path):
    progress = {"lora": _progress("lora", 3), "fft": _progress("fft", 1)}
    results = write_reports(tmp_path, SUITES, progress, {"suites": SUITES})
    for name in ("success.png", "success_matrix.png", "loss.png"):
        with Image.open(tmp_path / name) as im:
            assert im.size[0] > 300 and im.size[1] > 150, name
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["methods"]["fft"]["success_counts"][1][0] == [1, 4]
    assert results["methods"]["lora"]["bwt"][1] == 0.0 and results["methods"]["fft"]["bwt"][1] == -0.5
