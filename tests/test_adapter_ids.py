"""An adapter's id is its file name, and its version the server's notion (1 for the first
file of an id), whichever back end reports them; the client reads the one listing shape
tail-serve sends."""
from __future__ import annotations

from toolbox.files import atomic_copy
from bench.testkit import make_adapter, make_base
from sim_client.episode import LocalPolicy
from tail_client.client import find_adapter, listed_ids


def test_a_kept_copy_is_reported_under_its_own_name_and_version_1(tmp_path):
    model, fp = make_base(tmp_path / "base.safetensors")
    make_adapter(tmp_path / "current-spatial.safetensors", model, fp)   # its metadata says current-spatial
    atomic_copy(tmp_path / "current-spatial.safetensors", tmp_path / "spatial.safetensors")
    local = LocalPolicy.from_files(str(tmp_path / "base.safetensors"), str(tmp_path / "spatial.safetensors"))
    assert (local.adapter_id, local.adapter_version) == ("spatial", "1")
    base_only = LocalPolicy.from_files(str(tmp_path / "base.safetensors"))
    assert (base_only.adapter_id, base_only.adapter_version) == ("base", "1")


def test_the_listing_parser_reads_the_servers_rows():
    page = {"adapters": [{"id": "a", "version": 2, "base_fingerprint": "f"},
                         {"id": "b", "version": None, "resident": False, "rejected": "bad header"}],
            "total": 2, "offset": 0, "next_offset": None}
    assert find_adapter(page, "a")["version"] == 2 and find_adapter(page, "b")["rejected"] == "bad header"
    assert find_adapter(page, "c") is None and listed_ids(page) == ["a", "b"]
