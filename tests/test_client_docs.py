"""What the client-side docs promise, held to the code: robomimic's settings for our files, the
TLS example's namespace, and the tools' exit codes as docs/TOOLS.md states them."""
from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _text(path: str) -> str:
    return " ".join((ROOT / path).read_text().split())


def test_interop_says_what_robomimic_needs_for_our_files():
    text = _text("docs/INTEROP.md")
    assert "`config.train.hdf5_load_next_obs = False`" in text  # the default True reads next_obs we do not store
    assert "six" in text and "torchvision" in text and "robomimic.utils.file_utils" in text
    test = (ROOT / "tests" / "test_libero_compat.py").read_text()
    assert "load_next_obs=False" in test  # the setting the docs name is the one the check uses


def test_tls_example_says_the_namespace_changes_its_key_expressions():
    text = _text("docs/SERVING_SECURITY.md")
    assert "`--namespace NS`" in text and "`NS/**` in every rule of both files" in text
    for name in ("tls-client.json5", "tls-server.json5"):
        config = (ROOT / "docs" / "zenoh" / name).read_text()
        assert "tail/**" in config and "--namespace NS write NS/**" in config


def test_tools_md_states_the_exit_codes_tail_sim_inspect_gives(tmp_path):
    from sim_client import cli

    text = _text("docs/TOOLS.md")
    assert re.search(r"inspect, recover and video exit 2 for input that is not an MCAP file", text)
    junk = tmp_path / "junk.mcap"
    junk.write_text("not mcap")
    assert cli.main(["inspect", str(junk), "--json"]) == 2
