"""`tail-sim follow`: the least-squares fits and their bootstrap intervals on synthetic points,
and the command on synthetic run summaries (no simulation)."""

from __future__ import annotations

import json

import numpy as np

from sim_client import cli
from sim_client.follow import fit_line


def _points(slope: float, n: int = 30, seed: int = 0):
    rng = np.random.default_rng(seed)
    x = rng.uniform(-0.05, 0.05, n)          # layouts a few centimetres apart
    y = 0.02 + slope * x + rng.normal(0, 0.003, n)
    return x, y


def test_fit_recovers_slope_one_and_slope_zero_with_intervals_around_the_truth():
    for truth in (1.0, 0.0):
        x, y = _points(truth)
        fit = fit_line(x, y, resamples=2000, seed=0)
        assert fit["n"] == 30 and abs(fit["slope"] - truth) < 0.1
        lo, hi = fit["slope_ci95"]
        assert lo < truth < hi and hi - lo < 0.3
        assert abs(fit["intercept"] - 0.02) < 0.003
        assert (fit["r2"] > 0.9) if truth else (fit["r2"] < 0.2)
    assert fit_line(x, y, seed=0) == fit_line(x, y, seed=0)  # seeded
    assert fit_line(x, y, seed=1)["slope_ci95"] != fit_line(x, y, seed=0)["slope_ci95"]


def test_fit_gives_nothing_where_the_points_cannot_say():
    assert fit_line([0.1], [0.2])["slope"] is None
    assert fit_line([0.1, 0.1, 0.1], [0.2, 0.3, 0.1]) == {"slope": None, "intercept": None, "r2": None,
                                                         "slope_ci95": None, "n": 3}
    assert fit_line([], [])["n"] == 0
    two = fit_line([0.0, 1.0], [1.0, 3.0])
    assert two["slope"] == 2.0 and two["slope_ci95"] is None  # no interval from two points


def _summary(path, task_slopes: dict[int, float], n: int = 25, extra_rows=()):
    rows = []
    for task, slope in task_slopes.items():
        x, y = _points(slope, n, seed=task)
        y2 = 0.01 + slope * x + np.random.default_rng(task + 10).normal(0, 0.003, n)  # the release's
        for i in range(n):
            start = [float(x[i]), float(x[i]) + 0.1, 0.9]
            rows.append({"task_index": task, "init_index": -1, "placement_seed": i, "status": "success",
                         "events": {"predicate": ["on", "bowl_1", "plate_1"], "kind": "place",
                                    "target": "bowl_1", "destination": "plate_1", "target_start": start,
                                    "destination_start": start,
                                    "grasp": {"step": 40, "hand": [float(y[i]), float(y[i]) + 0.1, 0.95],
                                              "target": start},
                                    "release": {"step": 90, "hand": [float(y2[i]), float(y2[i]) + 0.1, 1.0],
                                                "target": start, "destination": start}}})
    rows.extend(extra_rows)
    path.write_text(json.dumps({"suite": "spatial", "episodes": rows}))
    return str(path)


def test_follow_command_reports_each_task_event_axis(tmp_path, capsys):
    unevaluated = {"task_index": 0, "init_index": 40, "status": "server_gone", "events": None}
    never_closed = {"task_index": 1, "init_index": 41, "status": "policy_failure",
                    "events": {"target_start": [0, 0, 0], "grasp": None, "release": None}}
    first = _summary(tmp_path / "a.json", {0: 1.0}, extra_rows=[unevaluated])
    second = _summary(tmp_path / "b.json", {1: 0.0}, extra_rows=[never_closed])
    assert cli.main(["follow", first, second, "--json", "--resamples", "500"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    report = json.loads(out[-1])
    assert "task" in out[0] and any(line.split()[:3] == ["0", "grasp", "x"] for line in out)
    tasks = report["tasks"]
    assert sorted(tasks) == ["0", "1"] and "expert" not in report
    assert tasks["0"]["episodes"] == 25 and tasks["1"]["episodes"] == 26  # not the server_gone row
    for event in ("grasp", "release"):
        for axis in ("x", "y"):
            follows, ignores = tasks["0"][event][axis], tasks["1"][event][axis]
            assert follows["n"] == 25 and ignores["n"] == 25
            assert abs(follows["slope"] - 1) < 0.15 and follows["slope_ci95"][0] < 1 < follows["slope_ci95"][1]
            assert abs(ignores["slope"]) < 0.15 and ignores["slope_ci95"][0] < 0 < ignores["slope_ci95"][1]


def test_follow_refuses_bad_input_in_one_line(tmp_path, capsys):
    not_json = tmp_path / "x.json"
    not_json.write_text("{nope")
    old = tmp_path / "old.json"
    old.write_text(json.dumps({"suite": "spatial", "episodes": [{"task_index": 0, "status": "success"}]}))
    for argv, message in ((["follow", str(tmp_path / "missing.json")], "no such file"),
                          (["follow", str(not_json)], "not a JSON file"),
                          (["follow", str(old)], "no evaluated episode with a grasp or release event"),
                          (["follow", str(old), "--resamples", "-1"], "resamples must be >= 0")):
        assert cli.main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("tail-sim follow: ") and message in err[0], err
