"""tail-bench step-graph: the eager and the graph engine run one episode in turn; the graph
answers the steady steps after its build, with the eager engine's actions."""
from __future__ import annotations

import json

import pytest

from bench import cli, step_graph


def test_step_graph_bench_reports_graph_steps_with_eager_actions(capsys):
    assert cli.main(["step-graph", "--steps", "40", "--skip", "30", "--kinds", "lora,prefix", "--json"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert (result["preset"], result["threads"]) == ("small", 1)
    assert [r["kind"] for r in result["rows"]] == ["lora", "prefix"]
    for row in result["rows"]:
        # steady from step 7 (context 8), built after 16 steady steps: steps 23..39 by graph
        assert 0 < row["graph_steps"] <= 40 - 23, row
        assert row["max_abs_action_diff"] < 1e-4, row
        assert row["eager_ms"] > 0 and row["graph_ms"] > 0


def test_step_graph_bench_refuses_unknown_kinds_and_a_skip_past_the_steps(capsys):
    assert step_graph.main(["--steps", "10", "--skip", "10"]) == 2
    with pytest.raises(SystemExit) as exc:
        step_graph.build_parser().parse_args(["--kinds", "lora,nope"])
    assert exc.value.code == 2
    assert "adapter kinds are" in capsys.readouterr().err
