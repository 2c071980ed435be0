"""Every tail-* command line follows the same conventions: --version, help on every option,
one meaning per flag name, preset choices from PRESETS, --json where a result is printed,
and a quiet end when stdout is a closed pipe."""
from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import pytest

from policy.config import PRESETS

ROOT = Path(__file__).resolve().parent.parent


def _parsers() -> dict[str, argparse.ArgumentParser]:
    from bench import cpu_profile, fuzz, gpu, overfit, params, render, serve, step_graph, train
    from server.process import cli as serve_cli
    from server.wire import router
    from sim_client import cli as sim_cli
    from sim_client.demos import cli as demos_cli
    from trainer import cli as train_cli, quickstart

    return {"tail": quickstart.build_parser(), "tail-serve": serve_cli.build_parser(),
            "tail-router": router.build_parser(), "tail-sim": sim_cli.build_parser(),
            "tail-demos": demos_cli._parser(), "tail-train": train_cli.build_parser(),
            "tail-bench fuzz": fuzz.build_parser(), "tail-bench params": params.build_parser(),
            "tail-bench overfit": overfit.build_parser(),
            "tail-bench render": render.build_parser(), "tail-bench serve": serve.build_parser(),
            "tail-bench train": train.build_parser(), "tail-bench gpu": gpu.build_parser(),
            "tail-bench step-graph": step_graph.build_parser(), "tail-bench cpu-profile": cpu_profile.build_parser()}


def _commands(name: str, p: argparse.ArgumentParser):
    """(command name, parser) for a parser and each of its subcommands, recursively."""
    yield name, p
    for action in p._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub_name, sub in action.choices.items():
                if not sub_name.startswith("_"):  # internal worker entry points
                    yield from _commands(f"{name} {sub_name}", sub)


def _options(p: argparse.ArgumentParser):
    for action in p._actions:
        if isinstance(action, (argparse._HelpAction, argparse._VersionAction, argparse._SubParsersAction)):
            continue
        if action.help == argparse.SUPPRESS:
            continue
        yield action


ALL = [(cmd, p) for name, top in _parsers().items() for cmd, p in _commands(name, top)]
# a flag name means one thing everywhere: what its help must say
MEANINGS = {"--max-steps": "optimizer steps", "--episode-steps": "per episode", "--out": "file", "--out-dir": "folder"}
RETIRED = ("--work", "--workdir", "--no-bf16", "--eval-max-steps", "--bf16")


def test_every_command_has_version_and_every_option_help():
    for name, top in _parsers().items():
        assert any(isinstance(a, argparse._VersionAction) for a in top._actions), f"{name}: no --version"
    missing = [f"{cmd} {a.option_strings or a.dest}" for cmd, p in ALL for a in _options(p) if not (a.help or "").strip()]
    assert not missing, f"options without help: {missing}"


def test_one_meaning_per_flag_and_presets_from_one_place():
    for cmd, p in ALL:
        for a in _options(p):
            for flag in a.option_strings:
                assert flag not in RETIRED, f"{cmd}: {flag} is retired"
                if flag in MEANINGS:
                    assert MEANINGS[flag] in a.help, f"{cmd} {flag}: {a.help!r} (must say {MEANINGS[flag]!r})"
                if flag == "--preset":
                    assert sorted(a.choices or []) == sorted(PRESETS), f"{cmd} --preset choices {a.choices}"


def test_result_printing_commands_have_json():
    want = {"tail quickstart", "tail-sim inspect", "tail-sim run", "tail-sim recover", "tail-sim video",
            "tail-demos generate", "tail-demos inspect",
            "tail-bench fuzz", "tail-bench overfit", "tail-bench params", "tail-bench render", "tail-bench serve", "tail-bench train",
            "tail-bench step-graph", "tail-bench cpu-profile"}
    want |= {cmd for cmd, _ in ALL if cmd.startswith("tail-train ")}
    have = {cmd for cmd, p in ALL if any("--json" in a.option_strings for a in _options(p))}
    assert want <= have, sorted(want - have)


def test_help_shows_the_module_examples():
    from trainer import cli as train_cli

    text = train_cli.build_parser().format_help()
    assert "tail-train adapt     --base runs/base/base.safetensors" in text  # as written, not re-wrapped


def test_every_help_shows_an_example():
    """docs/TOOLS.md: every tail* command's --help has examples: an indented line that runs it
    (or, in running text, `COMMAND ...` in backquotes)."""
    def has_example(cmd: str, p: argparse.ArgumentParser) -> bool:
        text = f"{p.description or ''}\n{p.epilog or ''}"
        return any(x.startswith(" ") and (x.strip() + " ").startswith(cmd + " ") for x in text.splitlines()) \
            or f"`{cmd} " in text
    assert not [cmd for cmd, p in ALL if not has_example(cmd, p)]


def test_no_mcap_help_says_the_summary_is_still_written():
    from sim_client import cli as sim_cli

    run = next(a for a in sim_cli.build_parser()._actions if isinstance(a, argparse._SubParsersAction)).choices["run"]
    text = next(a.help for a in run._actions if "--no-mcap" in a.option_strings)
    assert "record nothing" not in text and "summary JSON is still written" in text


@pytest.mark.parametrize("module,argv,code", [("trainer.cli", ["init", "--out", "{tmp}/base.safetensors", "--json"], 141),
                                              ("sim_client.cli", ["--help"], 0), ("server.process.cli", ["--help"], 0)])
def test_a_closed_pipe_ends_quietly(module, argv, code, tmp_path):
    """stdout's reader is gone (`| head` that exited): no traceback, 141 as a C tool would
    report (argparse's own --help already swallows the error and exits 0)."""
    argv = [a.format(tmp=tmp_path) for a in argv]
    script = ("import os, sys; r, w = os.pipe(); os.close(r); os.dup2(w, 1); "
              f"from {module} import main; sys.exit(main({argv!r}))")
    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert res.returncode == code and res.stderr == "", (res.returncode, res.stderr[-500:])
