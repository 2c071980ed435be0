"""What every tail-* command line shares: `--version`, help that shows the module's usage
examples (its docstring, kept as written), a quiet end when stdout is a closed pipe
(`tail-sim inspect FILE | head`), and the tool's logger (its progress lines on stderr, as
text or, with `--log-json`, one JSON object a line for a log collector)."""
from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from importlib.metadata import PackageNotFoundError, version
from typing import Any, Callable

EXIT_CLOSED_PIPE = 141  # 128 + SIGPIPE, what a C tool killed by the signal reports


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """The description as written (examples stay examples); each option's default said once:
    appended unless its help already says it, or there is none worth saying."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if ("default" in text or not action.option_strings or action.default in (None, False, "", [])
                or action.default is argparse.SUPPRESS):
            return text
        return text + " (default: %(default)s)"


def package_version() -> str:
    try:
        return version("tail-robot")
    except PackageNotFoundError:
        return "0+unknown"


def parser(prog: str, doc: str | None, **kwargs: Any) -> argparse.ArgumentParser:
    """An ArgumentParser with the module docstring as its description and `--version`."""
    p = argparse.ArgumentParser(prog=prog, description=doc, formatter_class=HelpFormatter, **kwargs)
    p.add_argument("--version", action="version", version=f"{prog} {package_version()}")
    return p


def subparser(sub: Any, name: str, help: str, doc: str | None = None, **kwargs: Any) -> argparse.ArgumentParser:
    """A subcommand whose --help shows `doc` (default: its one-line help) as written."""
    return sub.add_parser(name, help=help, description=doc or help, formatter_class=HelpFormatter, **kwargs)


def print_json(obj: Any) -> None:
    """The machine-readable result: one JSON object as the last line of stdout."""
    print(json.dumps(obj, sort_keys=True, default=str), flush=True)


def run(main: Callable[[list[str] | None], int], argv: list[str] | None = None) -> int:
    """Call `main`; if the reader of stdout went away, stop quietly instead of a traceback."""
    try:
        return main(argv)
    except BrokenPipeError:
        # Python flushes stdout again at exit; point it at /dev/null so that flush is silent too
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return EXIT_CLOSED_PIPE


class JsonFormatter(logging.Formatter):
    """One JSON object a record: time, level, msg, and the record's `fields`
    (`log.info(..., extra={"fields": {...}})`)."""

    def format(self, record: logging.LogRecord) -> str:
        doc = {"time": round(record.created, 3), "level": record.levelname.lower(), "msg": record.getMessage()}
        doc.update(getattr(record, "fields", {}))
        return json.dumps(doc, default=str)


def add_log_json(p: argparse.ArgumentParser) -> None:
    """`--log-json`, the same option in every tool that runs as a service or a long job."""
    p.add_argument("--log-json", action="store_true",
                   help="log lines on stderr as one JSON object each (time, level, msg, ...)")


class _StderrHandler(logging.StreamHandler):
    """Writes to whatever sys.stderr is when a record comes (a test may have replaced it)."""

    def __init__(self, prefix: str = ""):
        super().__init__()
        self.text = logging.Formatter(prefix + "%(message)s")
        self.setFormatter(self.text)

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, value) -> None:
        pass


def tool_logger(name: str, prefix: str = "") -> logging.Logger:
    """The logger of tool `name` (tail-train, tail-sim): INFO and above to stderr as
    `prefix + message`. Only this logger is set up, once; the root logger is left alone, so
    library messages are not doubled. tail-serve sets up its own (text or --log-json)."""
    logger = logging.getLogger(name)
    if not logger.handlers:
        logger.addHandler(_StderrHandler(prefix))
        logger.setLevel(logging.INFO)
        logger.propagate = False
    return logger


def log_json(name: str, as_json: bool) -> logging.Logger:
    """Tool `name`'s lines as JSON objects (`--log-json`) or as its prefixed text (the default)."""
    logger = tool_logger(name)
    for handler in logger.handlers:
        if isinstance(handler, _StderrHandler):
            handler.setFormatter(JsonFormatter() if as_json else handler.text)
    return logger
