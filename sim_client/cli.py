"""tail-sim: LIBERO episodes through tail-serve, recorded to MCAP; inspect, recover and video.

  tail-sim run --suite spatial --tasks 0,2 --episodes 5 --adapter spatial --workers 2
  tail-sim inspect runs/sim/.../spatial_t0_init40_ep0.mcap
  tail-sim recover FILE.mcap [--out FIXED.mcap]     # a file whose writer was killed
  tail-sim video FILE.mcap --out episode.gif
  tail-sim follow runs/sim/summary.json --expert    # does the hand follow the objects?
  tail-sim placements --suite spatial --tasks 0,1 --scale 2 --expert   # how wide is --placements wide?

`run` spawns W worker processes (`tail-sim _worker`, one Zenoh session each, opened after
the spawn). Jobs and results travel as JSON lines over the workers' stdin/stdout (no
pickle); the parent hands each worker jobs of the task whose env it already built.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from toolbox.command_line import add_log_json, log_json, parser, print_json, run, subparser, tool_logger
from sim_client.run_pool import RunConfig
from tail_client.client import RetryConfig
from tail_client.zenoh_config import local_endpoint

RETRY = RetryConfig()  # the default retries, said in --help

EXIT_OK, EXIT_INCOMPLETE, EXIT_USAGE, EXIT_NO_SERVER, EXIT_INTERRUPTED = 0, 1, 2, 3, 130


def build_parser() -> argparse.ArgumentParser:
    p = parser("tail-sim", __doc__)
    sub = p.add_subparsers(dest="command", required=True, metavar="{run,inspect,recover,video,follow,placements}")
    examples = {line.split()[1]: line.strip() for line in __doc__.splitlines() if line.startswith("  tail-sim ")}

    def command(name: str, help: str) -> argparse.ArgumentParser:
        return subparser(sub, name, help, f"{help}\n\n  {examples[name]}" if name in examples else help)

    r = command("run", "run LIBERO episodes against tail-serve")
    r.add_argument("--suite", required=True, help="TAIL suite, e.g. spatial, goal, kitchen")
    r.add_argument("--tasks", default=None, help="task indices, e.g. 0,2 or 0-3 (default: all)")
    r.add_argument("--episodes", type=int, default=1,
                   help="episodes per task (held-out init states 40-49, or any number with --placements sampled)")
    r.add_argument("--placements", choices=("held-out", "sampled", "wide", "train"), default="held-out",
                   help="held-out: the 10 init states no demonstration uses (default); sampled: fresh object "
                        "layouts from the benchmark's placement sampler, seeded by --seed; wide: the same with "
                        "every object's region widened --placement-scale times; train: the 40 init "
                        "states demonstrations start from (an overfit check, not an evaluation)")
    r.add_argument("--placement-scale", type=float, default=2.0,
                   help="with --placements wide: how much each object's region widens about its centre (default 2)")
    r.add_argument("--adapter", default=None, help="adapter id to ask for (default: the suite name)")
    r.add_argument("--fallback", default=None, metavar="ID",
                   help="adapter to ask while --adapter is not served yet (e.g. base); "
                        "--adapter is tried again every step")
    r.add_argument("--workers", type=int, default=1, help="parallel worker processes")
    r.add_argument("--mcap-dir", default=None, help="where episode MCAP files go (default runs/sim/<run>)")
    r.add_argument("--no-mcap", action="store_true",
                   help="write no episode MCAP files (the summary JSON is still written: --summary, default "
                        "runs/sim/summary-<time>.json)")
    r.add_argument("--episode-steps", type=int, default=0, help="step limit per episode (default: the suite's)")
    r.add_argument("--namespace", default="tail", help="Zenoh key namespace of tail-serve")
    r.add_argument("--zenoh-config", default=None, help="json5 Zenoh config (routers, TLS, ...)")
    r.add_argument("--port", type=int, default=7447,
                   help="dial the tail-serve started with this --port on this machine (its Unix socket)")
    r.add_argument("--connect", action="append", default=None,
                   help="endpoint to dial instead of --port's, e.g. tcp/HOST:7446 (repeatable)")
    r.add_argument("--seed", type=int, default=0,
                   help="offsets which held-out init states are used; seeds the sampled placements")
    r.add_argument("--json", action="store_true", help="print the summary JSON as the last stdout line")
    r.add_argument("--summary", default=None, help="summary JSON path (default <mcap-dir>/summary.json)")
    r.add_argument("--server-wait", type=float, default=10.0, help="seconds to wait for tail-serve at start")
    r.add_argument("--request-timeout", type=float, default=5.0, help="seconds per action request")
    r.add_argument("--retries", type=int, default=RETRY.attempts,
                   help=f"tries per step when the server is gone or busy, waiting 0.25 s, then twice as long each "
                        f"time up to 2 s (default {RETRY.attempts}: {RETRY.total_wait_s():g} s of waits, longer than "
                        f"a tail-serve restart, ~5 s plus loading the base)")
    r.add_argument("--image-format", choices=("png", "jpeg"), default="png", help="how camera frames are stored in the MCAP")
    r.add_argument("--fast-render", action="store_true",
                   help="render with simplified meshes (faster; images differ slightly from stock)")
    r.add_argument("--local-base", default=None, metavar="FILE",
                   help="no server: run this base.safetensors in each worker (local back end)")
    r.add_argument("--local-adapter", default=None, metavar="FILE",
                   help="with --local-base: the adapter file to apply")
    add_log_json(r)
    i = command("inspect", "validate an episode MCAP file and print its summary")
    i.add_argument("file", help="an episode .mcap file")
    i.add_argument("--json", action="store_true", help="print the report as one JSON object, the last stdout line")
    c = command("recover", "rewrite a file cut by a killed writer into a valid indexed one")
    c.add_argument("file", help="the cut .mcap file")
    c.add_argument("--out", default=None, help="output file (default: FILE with .recovered.mcap)")
    c.add_argument("--json", action="store_true",
                   help="print what was recovered (or the error) as one JSON object, the last stdout line")
    v = command("video", "render both camera views side by side")
    v.add_argument("file", help="an episode .mcap file")
    v.add_argument("--out", required=True, help="output file, .gif or .mp4")
    v.add_argument("--fps", type=float, default=None, help="frames per second (default: control rate, 20)")
    v.add_argument("--scale", type=int, default=2, help="integer upscale factor")
    v.add_argument("--json", action="store_true",
                   help="print the written file and its frame count (or the error) as one JSON object, the last stdout line")
    f = command("follow", "fit the hand's grasp and release positions against the objects' positions, per task")
    f.add_argument("summaries", nargs="+", metavar="SUMMARY.json", help="summary files of tail-sim run")
    f.add_argument("--json", action="store_true", help="print the figures as one JSON object, the last stdout line")
    f.add_argument("--expert", action="store_true",
                   help="also run the scripted expert on the same layouts (camera-less) and fit its events")
    f.add_argument("--expert-seed", type=int, default=0, help="the scripted expert's seed")
    f.add_argument("--resamples", type=int, default=2000, help="bootstrap resamples for the slopes' intervals")
    f.add_argument("--seed", type=int, default=0, help="bootstrap seed")
    pl = command("placements", "how far --placements wide moves each task's target, and the expert's rate there")
    pl.add_argument("--suite", required=True, help="TAIL suite, e.g. spatial")
    pl.add_argument("--tasks", default=None, help="task indices (default: all)")
    pl.add_argument("--scale", type=float, default=2.0, help="region widening factor (default 2)")
    pl.add_argument("--layouts", type=int, default=20, help="layouts per task and sampler (default 20)")
    pl.add_argument("--seed", type=int, default=0, help="run seed of the placement seeds, as tail-sim run --seed")
    pl.add_argument("--expert", action="store_true", help="also run the scripted expert on the wide layouts")
    pl.add_argument("--json", action="store_true", help="print the report as one JSON object, the last stdout line")
    w = sub.add_parser("_worker")  # internal: one worker process of `run`
    w.add_argument("--config", required=True, help="the worker's RunConfig as JSON")
    return p


def main(argv: list[str] | None = None) -> int:
    return run(_main, argv)


def _main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    _setup_logging()
    if args.command in ("inspect", "recover", "video"):
        from sim_client.recording import file_commands

        return file_commands.run(args)
    if args.command == "follow":
        return cmd_follow(args)
    if args.command == "placements":
        return cmd_placements(args)
    if args.command == "_worker":
        from sim_client.run_pool import worker_main

        config = RunConfig(**json.loads(args.config))
        log_json("tail-sim", config.log_json)
        return worker_main(config)
    log_json("tail-sim", args.log_json)
    try:
        return cmd_run(args)
    except KeyboardInterrupt:  # before the workers started: nothing to finish
        print("tail-sim run: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


def _setup_logging() -> None:
    tool_logger("tail-sim", prefix="tail-sim: ")  # what sim_client.episode logs to


def cmd_follow(args) -> int:
    from sim_client.follow import FollowError, follow_report, format_table

    def say(line: str) -> None:
        print(f"tail-sim follow: {line}", file=sys.stderr, flush=True)

    try:
        report = follow_report(args.summaries, expert=args.expert, resamples=args.resamples, seed=args.seed,
                               expert_seed=args.expert_seed, say=say)
    except FollowError as e:
        print(f"tail-sim follow: {e}", file=sys.stderr)
        return EXIT_USAGE
    print(format_table(report), flush=True)
    if args.json:
        print_json(report)
    return EXIT_OK


def cmd_placements(args) -> int:
    from sim_client.placement_report import format_table, placement_report
    from sim_client.placements import scale_problem
    from sim_client.suites import SuiteError, get_suite, parse_task_list

    try:
        suite = get_suite(args.suite)
        tasks = parse_task_list(args.suite, args.tasks)
    except SuiteError as e:
        print(f"tail-sim placements: {e}", file=sys.stderr)
        return EXIT_USAGE
    problem = scale_problem(args.scale, "--scale") or ("--layouts must be >= 2" if args.layouts < 2 else None)
    if problem:
        print(f"tail-sim placements: {problem}", file=sys.stderr)
        return EXIT_USAGE
    report = placement_report(suite, tasks, args.layouts, args.scale, args.seed, args.expert,
                              say=lambda line: print(f"tail-sim placements: {line}", file=sys.stderr, flush=True))
    print(format_table(report), flush=True)
    if args.json:
        print_json(report)
    return EXIT_OK


def _fail(msg: str, code: int = EXIT_USAGE) -> int:
    print(f"tail-sim run: {msg}", file=sys.stderr)
    return code


def cmd_run(args) -> int:
    from sim_client.env import EVAL_INIT
    from sim_client.placements import scale_problem
    from sim_client.run_pool import MAX_RUN_SEED, make_jobs, run_pool
    from sim_client.run_summary import format_table, summarize
    from sim_client.suites import SuiteError, get_suite, parse_task_list

    if args.episodes < 1 or args.workers < 1 or args.episode_steps < 0:
        return _fail("--episodes and --workers must be >= 1 and --episode-steps >= 0")
    if args.request_timeout <= 0 or args.server_wait < 0:
        return _fail("--request-timeout must be > 0 and --server-wait >= 0")
    try:
        suite = get_suite(args.suite)
        tasks = parse_task_list(args.suite, args.tasks)
    except SuiteError as e:
        return _fail(str(e))
    if not 0 <= args.seed <= MAX_RUN_SEED:
        return _fail(f"--seed must be in 0-{MAX_RUN_SEED} (higher placement seeds are the demonstrations')")
    if args.placements == "wide" and (problem := scale_problem(args.placement_scale, "--placement-scale")):
        return _fail(problem)
    if args.zenoh_config and not Path(args.zenoh_config).is_file():
        return _fail(f"zenoh config file {args.zenoh_config} does not exist")
    stamp = time.strftime("%Y%m%d-%H%M%S")
    adapter = args.adapter or args.suite
    mcap_dir = None if args.no_mcap else (args.mcap_dir or f"runs/sim/{args.suite}-{adapter}-{stamp}")
    config = RunConfig(suite=args.suite, adapter=adapter, namespace=args.namespace,
                       connect=args.connect or [local_endpoint(args.port)], zenoh_config=args.zenoh_config,
                       max_steps=args.episode_steps or suite.max_steps, seed=args.seed,
                       mcap_dir=mcap_dir, image_format=args.image_format,
                       request_timeout_s=args.request_timeout, retries=max(1, args.retries),
                       server_wait_s=args.server_wait, local_base=args.local_base,
                       local_adapter=args.local_adapter, workers=args.workers, fallback=args.fallback,
                       fast_render=args.fast_render, log_json=args.log_json)
    try:
        if args.local_base or args.local_adapter:
            _check_local(config, args.adapter)
        else:
            _check_server(config)
    except _NoServer as e:
        return _fail(str(e), EXIT_NO_SERVER)
    except RuntimeError as e:  # reachable, but it cannot serve this run
        return _fail(str(e))
    if args.episodes > len(EVAL_INIT) and args.placements == "held-out":
        print(f"tail-sim run: only {len(EVAL_INIT)} held-out init states per task; episodes beyond "
              f"{len(EVAL_INIT)} repeat them (the policy is deterministic; --placements sampled draws "
              f"fresh layouts)", file=sys.stderr)
    jobs = make_jobs(suite, tasks, args.episodes, args.seed, mcap_dir, args.placements, args.placement_scale)
    reports, interrupted = run_pool(config, jobs, args.workers)
    if not config.local_base:
        _served_fingerprint(config)
    summary = summarize(config, suite, tasks, jobs, reports, interrupted)
    summary["placements"] = args.placements
    if args.placements == "wide":
        summary["placement_scale"] = args.placement_scale
    print(format_table(summary))
    summary_path = Path(args.summary or (Path(mcap_dir) / "summary.json" if mcap_dir
                                         else f"runs/sim/summary-{stamp}.json"))
    summary_path.parent.mkdir(parents=True, exist_ok=True)
    summary["summary_path"] = str(summary_path)
    summary_path.write_text(json.dumps(summary, indent=2) + "\n")
    print(f"summary: {summary_path}", file=sys.stderr)
    if args.json:
        print(json.dumps(summary))
    if interrupted:
        return EXIT_INTERRUPTED
    return EXIT_OK if summary["overall"]["not_evaluated"] == 0 else EXIT_INCOMPLETE


class _NoServer(RuntimeError):
    pass


def _check_local(config: RunConfig, adapter_arg: str | None) -> None:
    """Load the files once here so a bad file fails the run in one line, before any worker."""
    from sim_client.episode import LocalPolicy

    if config.local_adapter and not config.local_base:
        raise RuntimeError("--local-adapter needs --local-base")
    for path in (config.local_base, config.local_adapter):
        if path and not Path(path).is_file():
            raise RuntimeError(f"no such file: {path}")
    try:
        policy = LocalPolicy.from_files(config.local_base, config.local_adapter)
    except ValueError as e:  # CheckpointError / AdapterFileError: one line
        raise RuntimeError(str(e)) from None
    if adapter_arg is None:
        config.adapter = policy.adapter_id
    config.expected_version = policy.adapter_version
    config.base_fingerprint = policy.base_fingerprint
    if config.local_adapter:
        import hashlib  # the same digest tail-serve lists as an adapter's fingerprint

        config.adapter_fingerprint = hashlib.sha256(Path(config.local_adapter).read_bytes()).hexdigest()[:16]


def _check_server(config: RunConfig) -> None:
    """Bounded wait for a live tail-serve that has the adapter; fills in version and base."""
    from sim_client.episode import RemotePolicy
    from tail_client.client import PolicyError, ServerAbsent

    try:
        policy = RemotePolicy(config.adapter, config.namespace, config.connect, config.zenoh_config,
                              timeout_s=config.request_timeout_s)
    except ValueError as e:  # ZenohConfigError / ProtocolError (bad namespace)
        raise RuntimeError(str(e)) from None
    try:
        policy.wait_for_server(config.server_wait_s)
        listing = served_listing(policy.client)
        entry, problem = _served_entry(listing, config.adapter)
        if problem and config.fallback:
            fallback, fallback_problem = _served_entry(listing, config.fallback)
            if fallback_problem:
                raise RuntimeError(f"{problem}; fallback: {fallback_problem}")
            print(f"tail-sim run: {problem}; starting with {config.fallback!r}", file=sys.stderr)
            entry = {"base_fingerprint": fallback.get("base_fingerprint")}
        elif problem:
            raise RuntimeError(problem)
        # a file present at server start loads on first use: its version is learnt from the first reply
        version = entry.get("version")
        config.expected_version = None if version is None else str(version)
        config.base_fingerprint = str(entry.get("base_fingerprint") or _server_base(policy) or "")
        config.adapter_fingerprint = str(entry.get("fingerprint") or "")
    except PolicyError as e:
        raise _NoServer(f"tail-serve did not list its adapters: {e}") from None
    except ServerAbsent as e:
        where = config.zenoh_config or ", ".join(config.connect or [local_endpoint()])
        raise _NoServer(f"no tail-serve reachable (namespace {config.namespace!r}, {where}, waited "
                        f"{config.server_wait_s:g} s): {e}") from None
    finally:
        policy.close()


def _served_fingerprint(config: RunConfig) -> None:
    """The served file's fingerprint, from the listing after the run: a file present when
    tail-serve started is read (and fingerprinted) at its first request, so before the run
    the listing may not have it yet. Left as it was if the server cannot say."""
    from sim_client.episode import RemotePolicy
    from tail_client.client import PolicyError, ServerAbsent

    try:
        policy = RemotePolicy(config.adapter, config.namespace, config.connect, config.zenoh_config,
                              timeout_s=config.request_timeout_s)
    except ValueError:
        return
    try:
        policy.wait_for_server(min(config.server_wait_s, 5.0))
        entry, problem = _served_entry(served_listing(policy.client), config.adapter)
        if not problem and entry.get("fingerprint"):
            config.adapter_fingerprint = str(entry["fingerprint"])
    except (PolicyError, ServerAbsent):
        pass
    finally:
        policy.close()


def served_listing(client, page_rows: int | None = None) -> dict:
    """The whole adapter listing, every page of it: a fleet's folder lists thousands."""
    return {"adapters": client.all_adapters(page_rows=page_rows)}


def _served_entry(listing: dict, adapter_id: str) -> tuple[dict, str]:
    """(the listing's entry for adapter_id, "" or why it cannot be served)."""
    from tail_client.client import find_adapter, listed_ids

    entry = find_adapter(listing, adapter_id)
    if entry is None:
        ids = listed_ids(listing)
        served = ", ".join(ids[:10]) + (f" and {len(ids) - 10} more" if len(ids) > 10 else "") or "none"
        return {}, f"tail-serve has no adapter {adapter_id!r} (it serves: {served})"
    if entry.get("rejected"):
        return entry, f"tail-serve rejected adapter {adapter_id!r}: {entry['rejected']}"
    return entry, ""


def _server_base(policy) -> str:
    try:
        health = policy.client.health()
    except Exception:  # health is only a nicety here; the adapter check already passed
        return ""
    return str(health.get("base_fingerprint") or "")


if __name__ == "__main__":
    sys.exit(main())
