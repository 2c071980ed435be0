"""`tail-sim inspect`, `recover` and `video`: the commands on one episode MCAP file.

Exit codes: 2 for input that is not usable at all (no such file, not MCAP, nothing to
recover), as tail-demos inspect for a non-hdf5 file; inspect 1 for an MCAP file with
problems (truncated, CRC, missing steps); 0 otherwise. With --json the last stdout line is
the result, or {"error": REASON}."""
from __future__ import annotations

import sys
from pathlib import Path

from toolbox.command_line import print_json

EXIT_USAGE = 2


def run(args) -> int:
    if args.command == "inspect":
        return cmd_inspect(args.file, args.json)
    if args.command == "recover":
        return cmd_recover(args.file, args.out, args.json)
    return cmd_video(args)


def _refuse(command: str, reason: str, as_json: bool) -> int:
    """Bad input: one line on stderr, exit 2."""
    print(f"tail-sim {command}: {reason}", file=sys.stderr)
    if as_json:
        print_json({"error": reason})
    return EXIT_USAGE


def cmd_inspect(path: str, as_json: bool = False) -> int:
    from sim_client.recording.mcap_inspect import format_report, inspect_mcap
    from sim_client.recording.mcap_recover import not_mcap

    if not Path(path).is_file():
        return _refuse("inspect", f"no such file: {path}", as_json)
    why = not_mcap(path)
    if why:
        return _refuse("inspect", f"{path} {why}", as_json)
    report = inspect_mcap(path)
    print(format_report(report), flush=True)
    if as_json:
        print_json(report.to_json())
    if not report.valid:
        print(f"tail-sim inspect: {path} is invalid: {report.errors[0]}", file=sys.stderr)
        return 1
    return 0


def cmd_recover(path: str, out: str | None, as_json: bool = False) -> int:
    from sim_client.recording.mcap_inspect import inspect_mcap
    from sim_client.recording.mcap_recover import RecoverError, recover

    src = Path(path)
    if not src.is_file():
        return _refuse("recover", f"no such file: {path}", as_json)
    dst = Path(out) if out else src.with_name(src.stem + ".recovered.mcap")
    try:
        got = recover(src, dst)
    except RecoverError as exc:
        return _refuse("recover", str(exc), as_json)
    except (OSError, ValueError) as exc:
        return _refuse("recover", f"{path}: {exc}", as_json)
    report = inspect_mcap(dst)
    print(f"{dst}: {got.messages} messages on {got.channels} channels, {got.metadata} metadata record(s), "
          f"{report.steps} complete steps" + (f"; the original stopped early: {got.cut}" if got.cut else ""))
    if as_json:
        print_json({"file": str(src), "recovered": str(dst), "messages": got.messages, "channels": got.channels,
                    "metadata": got.metadata, "steps": report.steps, "cut": got.cut or None})
    return 0


def cmd_video(args) -> int:
    from sim_client.recording.video import VideoError, write_video

    try:
        n = write_video(args.file, args.out, fps=args.fps, scale=args.scale)
    except (VideoError, FileNotFoundError) as e:
        return _refuse("video", str(e), args.json)
    print(f"wrote {args.out}: {n} frames")
    if args.json:
        print_json({"file": str(args.file), "video": str(args.out), "frames": n})
    return 0
