"""toolbox/files.py: the one atomic write."""
from __future__ import annotations

import pytest

from toolbox.files import atomic_copy, atomic_write_bytes, atomic_write_text


def test_atomic_writes_replace_whole_files_and_leave_no_temporaries(tmp_path):
    target = tmp_path / "sub" / "a.json"
    atomic_write_text(target, "old")
    atomic_write_bytes(target, b"new")
    assert target.read_bytes() == b"new"
    atomic_copy(target, tmp_path / "b.safetensors")
    assert (tmp_path / "b.safetensors").read_bytes() == b"new"
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["a.json", "b.safetensors", "sub"]


def test_a_failed_write_keeps_the_old_file(tmp_path):
    target = tmp_path / "a.json"
    atomic_write_text(target, "old")
    with pytest.raises(TypeError):
        atomic_write_bytes(target, "not bytes")  # the write fails after the temporary exists
    assert target.read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["a.json"]
    with pytest.raises(FileNotFoundError):
        atomic_copy(tmp_path / "missing", target)
    assert target.read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["a.json"]


def test_written_files_honour_the_umask_not_mkstemps_0600(tmp_path):
    import os
    old = os.umask(0o022)
    try:
        atomic_write_bytes(tmp_path / "a.safetensors", b"x")
        os.umask(0o077)
        atomic_write_text(tmp_path / "b.json", "{}")
    finally:
        os.umask(old)
    assert (tmp_path / "a.safetensors").stat().st_mode & 0o777 == 0o644  # another user can read it
    assert (tmp_path / "b.json").stat().st_mode & 0o777 == 0o600  # a strict umask is kept
