"""An episode file cut by kill -9: inspect says what is readable, `tail-sim recover` rewrites it valid."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

from sim_client import cli
from sim_client.recording.mcap_inspect import inspect_mcap
from sim_client.recording.mcap_log import END_METADATA, PER_STEP_TOPICS
from tests.test_mcap import KILLED_WRITER

REPO = Path(__file__).resolve().parent.parent
WRITER = KILLED_WRITER  # ten steps logged, then killed before it closes the file


def test_killed_file_is_reported_and_recovered(tmp_path, capsys):
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(path)], cwd=REPO, stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ten steps logged"
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    report = inspect_mcap(path)
    assert report.truncated and report.steps == 9          # chunks every 3 steps: 0-8 on disk
    why = report.errors[0]
    assert "3 complete chunk(s)" in why and "9 complete steps" in why and "tail-sim recover" in why

    assert cli.main(["recover", str(path)]) == 0
    fixed = tmp_path / "killed.recovered.mcap"
    assert "9 complete steps" in capsys.readouterr().out
    again = inspect_mcap(fixed)
    assert not again.truncated and again.steps == 9 and again.result is None
    assert {t: again.counts[t] for t in PER_STEP_TOPICS} == {t: 9 for t in PER_STEP_TOPICS}
    assert again.metadata["tail.episode_start"]["suite"] == "spatial"
    # what is missing is the episode's end, nothing else
    assert all(END_METADATA in e or "result" in e for e in again.errors), again.errors
    assert cli.main(["recover", str(tmp_path / "missing.mcap")]) == 2


def test_files_with_nothing_to_recover_are_one_line_errors_with_exit_2_and_no_leftovers(tmp_path, capsys):
    import json

    from tests.test_mcap import write_episode

    whole = tmp_path / "ep.mcap"
    write_episode(whole, 3)
    bad = {"empty": b"", "other": b"hello, not an MCAP file at all", "cut": whole.read_bytes()[:100]}
    for name, data in bad.items():
        path = tmp_path / f"{name}.mcap"
        path.write_bytes(data)
        assert cli.main(["recover", str(path), "--json"]) == 2, name
        got = capsys.readouterr()
        err = got.err.strip()
        assert err.startswith(f"tail-sim recover: {path} ") and "nothing to recover" in err and "\n" not in err
        assert json.loads(got.out.strip().splitlines()[-1])["error"] in err
        assert cli.main(["inspect", str(path)]) == (1 if name == "cut" else 2), name  # as tail-demos inspect
        capsys.readouterr()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cut.mcap", "empty.mcap", "ep.mcap", "other.mcap"]
    assert cli.main(["recover", str(whole), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert doc["messages"] > 0 and doc["steps"] == 3 and doc["recovered"] == str(tmp_path / "ep.recovered.mcap")
