"""--log-json: one helper (toolbox/command_line.py) for every tool that runs as a service or a
long job; the lines are JSON objects, and the option is the same everywhere."""
from __future__ import annotations

import json

from toolbox.command_line import log_json, tool_logger


def test_a_tool_logger_switches_between_json_lines_and_its_text(capsys):
    logger = tool_logger("tail-test-json", prefix="tail-test: ")
    log_json("tail-test-json", True)
    logger.info("epoch done", extra={"fields": {"epoch": 3}})
    doc = json.loads(capsys.readouterr().err.strip())
    assert doc["msg"] == "epoch done" and doc["level"] == "info" and doc["epoch"] == 3 and doc["time"] > 0
    log_json("tail-test-json", False)
    logger.info("plain again")
    assert capsys.readouterr().err.strip() == "tail-test: plain again"


def test_service_and_long_job_tools_take_log_json(tmp_path):
    from server.process import cli as serve_cli
    from sim_client import cli as sim_cli
    from trainer import cli as train_cli

    (tmp_path / "b").write_bytes(b"")   # tail-serve checks that --base is a file and --adapters a folder
    assert serve_cli.build_parser().parse_args(["--base", str(tmp_path / "b"), "--adapters", str(tmp_path),
                                                "--log-json"]).log_json
    assert sim_cli.build_parser().parse_args(["run", "--suite", "spatial", "--adapter", "x", "--log-json"]).log_json
    assert train_cli.build_parser().parse_args(["init", "--out", "b.safetensors", "--log-json"]).log_json
