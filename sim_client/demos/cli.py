"""tail-demos: generate LIBERO-layout demonstrations with the scripted expert, inspect and replay them.

  tail-demos generate --suite spatial --demos 50 --workers 2 --fast-render --out-dir data/demos
  tail-demos generate --suite all --no-images --demos 5 --json        # expert success only, fast
  tail-demos inspect data/demos/spatial/<task>_demo.hdf5              # any LIBERO hdf5
  tail-demos replay data/demos/spatial/<task>_demo.hdf5 --demo 0      # actions reproduce success
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import shlex
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np

from toolbox.command_line import parser, run, subparser


def _parser() -> argparse.ArgumentParser:
    p = parser("tail-demos", __doc__)
    sub = p.add_subparsers(dest="command", required=True)

    def command(name: str, help: str) -> argparse.ArgumentParser:  # its --help shows its examples above
        lines = [x for x in __doc__.splitlines() if x.startswith(f"  tail-demos {name} ")]
        return subparser(sub, name, help, "\n".join([help, "", *lines]))

    g = command("generate", "run the scripted expert and write one hdf5 per task")
    g.add_argument("--suite", required=True, help="suite name, comma list, or 'all'")
    g.add_argument("--tasks", default=None, help="task indices within each suite, e.g. 0,3,5-7 (default all)")
    g.add_argument("--demos", type=int, default=50,
                   help="demonstrations kept per task; with --no-images, expert attempts per task (default 50)")
    g.add_argument("--out-dir", required=True, type=Path, help="output folder (OUT_DIR/<suite>/<task>_demo.hdf5)")
    g.add_argument("--workers", type=int, default=1, help="parallel worker processes (default 1)")
    g.add_argument("--no-images", action="store_true", help="run the expert only, report success, write no hdf5")
    g.add_argument("--fast-render", action="store_true", help="render with sim_client.render.fast_render if available")
    g.add_argument("--seed", type=int, default=0, help="base seed of the expert's noise (default 0)")
    g.add_argument("--valid", type=int, default=None, help="validation demos per task (default demos // 5)")
    g.add_argument("--max-attempts", type=int, default=None, help="expert attempts per task before giving up (default 3 x demos)")
    g.add_argument("--force", action="store_true", help="regenerate tasks that are already finished")
    g.add_argument("--placements", choices=("init", "wide"), default="init",
                   help="init: start from the training init states 0-39 (default); wide: from fresh layouts "
                        "of the benchmark's sampler with its regions widened --placement-scale times")
    g.add_argument("--placement-scale", type=float, default=2.0,
                   help="how much --placements wide widens each object's region about its centre (default 2)")
    g.add_argument("--json", action="store_true", help='print {"tasks": [...]} as the last stdout line')
    i = command("inspect", "summarise and check a LIBERO hdf5 (ours or the official datasets)")
    i.add_argument("file", type=Path, help="a LIBERO-layout .hdf5 file")
    i.add_argument("--json", action="store_true", help="print the summary as one JSON line")
    r = command("replay", "replay a demo's actions from its init state and check success")
    r.add_argument("file", type=Path, help="a LIBERO-layout .hdf5 file")
    r.add_argument("--demo", type=int, default=0, help="demo index i of data/demo_i (default 0)")
    r.add_argument("--json", action="store_true", help="print the result as one JSON line")
    return p


def _fail(message: str, code: int = 2) -> int:
    print(f"tail-demos: {message}", file=sys.stderr)
    return code


def _suites(text: str) -> list[str]:
    from sim_client.suites import SUITES, get_suite

    names = list(SUITES) if text.strip() == "all" else [s.strip() for s in text.split(",") if s.strip()]
    for name in names:
        get_suite(name)  # raises SuiteError with the list of valid names
    return names


def cmd_generate(args, argv: list[str]) -> int:
    from sim_client.demos.generate import GenerateConfig, generate
    from sim_client.placements import scale_problem
    from sim_client.demos.report import totals, write_reports
    from sim_client.suites import SuiteError, parse_task_list

    try:
        suites = _suites(args.suite)
        tasks = None
        if args.tasks is not None:
            tasks = sorted(set().union(*(parse_task_list(s, args.tasks) for s in suites)))
            for s in suites:  # the same indices must exist in every named suite
                parse_task_list(s, ",".join(map(str, tasks)))
        if args.placements == "wide" and (problem := scale_problem(args.placement_scale, "--placement-scale")):
            raise ValueError(problem)
        fast = args.fast_render
        if fast and importlib.util.find_spec("sim_client.render.fast_render") is None:
            print("tail-demos: --fast-render: sim_client.render.fast_render not found, using the stock renderer",
                  file=sys.stderr)
            fast = False
        cfg = GenerateConfig(suites=suites, tasks=tasks, demos=args.demos, out=args.out_dir,
                             workers=args.workers, images=not args.no_images, seed=args.seed,
                             fast_render=fast, valid=args.valid, max_attempts=args.max_attempts,
                             force=args.force,
                             placement_scale=args.placement_scale if args.placements == "wide" else 0.0)
    except (SuiteError, ValueError) as err:
        return _fail(str(err))
    if args.valid is None and cfg.valid == 0 and cfg.images and cfg.demos > 1:  # tail-train would validate on none
        print(f"tail-demos: --demos {cfg.demos} keeps no validation demos (--valid defaults to demos // 5 = 0); "
              "pass --valid 1 or more for tail-train's validation figures", file=sys.stderr)
    command = "tail-demos " + shlex.join(argv)
    try:
        results = generate(cfg, on_update=lambda so_far: write_reports(cfg.out, so_far, command))
    except KeyboardInterrupt:
        return _fail("interrupted; finished tasks are kept, a re-run resumes the rest", 130)
    _, md_path = write_reports(cfg.out, results, command)
    t = totals(results)
    print(f"tail-demos: {t['successes']}/{t['attempts']} expert attempts succeeded over {t['tasks']} tasks; "
          f"{t['demos_written']} demos; report: {md_path}", file=sys.stderr)
    failed = [r for r in results if r.status == "failed"]
    for r in failed:
        print(f"tail-demos: {r.suite} {r.index} failed: {r.error}", file=sys.stderr)
    if args.json:
        print(json.dumps({"tasks": [asdict(r) for r in results]}))
    return 1 if failed else 0


def _print_summary(s) -> None:
    print(s.path)
    print(f"  language:   {s.language or '(none)'}")
    print(f"  problem:    {s.problem_name or '(none)'}   bddl: {Path(s.bddl_file_name).name or '(none)'}")
    masks = ", ".join(f"{k} {v}" for k, v in s.masks.items()) or "no masks"
    print(f"  demos:      {s.num_demos} ({masks}); {s.total_steps} steps, length "
          f"min/mean/max {s.length_min}/{s.length_mean:.1f}/{s.length_max}")
    print(f"  images:     {s.image_convention} convention"
          + (" (stored upside down)" if s.image_convention == "opengl" else ""))
    for group, specs in (("obs", s.obs), ("datasets", s.datasets)):
        print(f"  {group + ':':11} " + ", ".join(f"{k} {tuple(v['shape'])} {v['dtype']}" for k, v in specs.items()))
    print(f"  actions in  [{s.action_min:.3f}, {s.action_max:.3f}]")
    if s.tail:
        rep = s.tail.get("report", {})
        print(f"  tail-demos: suite {s.tail.get('suite')} task {s.tail.get('task_index')}; "
              f"expert {rep.get('successes', '?')}/{rep.get('attempts', '?')} succeeded; "
              f"init states used {sorted(set(s.tail.get('init_indices', [])))}")
    if s.problems:
        print(f"  structure:  {len(s.problems)} problem(s)")
        for p in s.problems[:20]:
            print(f"    - {p}")
    else:
        print("  structure:  OK")


def cmd_inspect(args) -> int:
    from sim_client.demos.summary import DemoFileError, summarise

    try:
        s = summarise(args.file)
    except DemoFileError as err:
        return _fail(str(err))
    if args.json:
        print(json.dumps(s.to_json()))
    else:
        _print_summary(s)
    return 1 if s.problems else 0


def _task_for_file(path: Path):
    """The TaskSpec a demo file belongs to: from tail-demos attributes, else its BDDL file name."""
    import h5py

    from sim_client.suites import SUITES, get_suite, get_task

    with h5py.File(path, "r") as f:
        attrs = f["data"].attrs
        if "tail_suite" in attrs:
            return get_task(str(attrs["tail_suite"]), int(attrs["tail_task_index"]))
        bddl = Path(str(attrs.get("bddl_file_name", ""))).name
    for suite in SUITES:
        for spec in get_suite(suite).tasks:
            if Path(spec.bddl_file).name == bddl:
                return spec
    raise ValueError(f"{path}: its BDDL file {bddl!r} is not a task of any suite")


def replay_demo(path: Path, index: int) -> dict:
    """Step a demo's recorded actions from its init state; compare states, check success."""
    from sim_client.env import TaskEnv
    from sim_client.hdf5_io import read_demo

    spec = _task_for_file(path)
    demo = read_demo(path, index, images=False)
    env = TaskEnv(spec, cameras=False)
    try:
        if demo.init_index >= 0:
            env.reset(demo.init_index)
        else:  # official LIBERO files: start from the recorded first state
            env.reset(0)
            env.set_sim_state(demo.states[0])
        init_diff = float(np.abs(env.get_sim_state() - demo.states[0]).max())
        state_diff, first_success = init_diff, None
        for t, action in enumerate(demo.actions):
            if t > 0:
                state_diff = max(state_diff, float(np.abs(env.get_sim_state() - demo.states[t]).max()))
            _, success = env.step(action)
            if success and first_success is None:
                first_success = t + 1
        final_success = env.check_success()
    finally:
        env.close()
    return {"file": str(path), "demo": index, "suite": spec.suite, "task": spec.name,
            "init_index": demo.init_index, "steps": demo.length,
            "success": first_success is not None, "first_success_step": first_success,
            "final_success": bool(final_success),
            "init_state_max_abs_diff": init_diff, "state_max_abs_diff": state_diff}


def cmd_replay(args) -> int:
    from sim_client.demos.summary import DemoFileError, summarise

    try:
        s = summarise(args.file)
        if not 0 <= args.demo < s.num_demos:
            return _fail(f"{args.file}: demo {args.demo} out of range (0..{s.num_demos - 1})")
        result = replay_demo(args.file, args.demo)
    except (DemoFileError, ValueError) as err:
        return _fail(str(err))
    if args.json:
        print(json.dumps(result))
    else:
        verdict = "reproduces its success" if result["success"] else "does NOT reach success"
        print(f"demo_{args.demo} of {result['task']} (init state {result['init_index']}): "
              f"{result['steps']} actions replayed, {verdict}"
              + (f" at step {result['first_success_step']}" if result["success"] else "")
              + f"; max |state - recorded| {result['state_max_abs_diff']:.2e}")
    return 0 if result["success"] else 1


def main(argv=None) -> int:
    return run(_main, argv)


def _main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = _parser().parse_args(argv)
    if args.command == "generate":
        return cmd_generate(args, argv)
    if args.command == "inspect":
        return cmd_inspect(args)
    return cmd_replay(args)


if __name__ == "__main__":
    sys.exit(main())
