"""tail-bench render: stock vs fast rendering of LIBERO's two camera views.

  tail-bench render --json
  tail-bench render --suite goal --task 3 --frames 96 --png render.png   # and a side-by-side picture

Builds one real LIBERO task env, drives the arm through a few seeded motions from
several fixed init states, and renders every recorded simulator state with both paths
in the same process: stock (robosuite's `sim.render`, what LIBERO observations use) and
fast (`sim_client.render.fast_render.FastRenderer`, simplified render meshes). A frame is one
camera image; frames/s counts rendering plus read-back, not physics. The mean absolute
pixel difference (0-255) is over every pixel of every frame. With --json the last
stdout line is {"stock_fps": F, "fast_fps": F, "mean_abs_diff": F}.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from toolbox import command_line

STEPS_PER_START = 8   # recorded states per init state: the arm moves between them


@dataclass
class Measurement:
    frames: int
    stock_s: float
    fast_s: float
    stock_cpu_s: float       # process CPU time (all threads, llvmpipe's included): less load-sensitive
    fast_cpu_s: float
    mean_abs_diff: float
    per_view_diff: list[float]
    profile: dict            # fast path per camera: scene_ms, draw_read_ms, scene_geoms
    stats_line: str
    sample: tuple[np.ndarray, np.ndarray]  # (stock, fast) images of one state


def build_parser() -> argparse.ArgumentParser:
    p = command_line.parser("tail-bench render", __doc__)
    p.add_argument("--suite", default="spatial", help="TAIL suite (default spatial)")
    p.add_argument("--task", type=int, default=0, help="task index inside the suite (default 0)")
    p.add_argument("--frames", type=int, default=48, help="camera images per path, rounded up to whole states (default 48)")
    p.add_argument("--edge-mm", default=None, metavar="AGENT,WRIST",
                   help="fast path: target triangle side in mm per camera, e.g. 20,8 (default: FastRenderConfig's)")
    p.add_argument("--cull", action="store_true", help="fast path: skip geoms outside the view frustum")
    p.add_argument("--msaa", type=int, default=None, metavar="N",
                   help="fast path: multisample count (default: FastRenderConfig's, 0 = off; stock uses 4)")
    p.add_argument("--png", default=None, help="write a side-by-side PNG (stock | fast | difference)")
    p.add_argument("--seed", type=int, default=0, help="which init states are rendered")
    p.add_argument("--json", action="store_true", help="last stdout line is the result JSON")
    return p


def parse_args(argv):
    p = build_parser()
    args = p.parse_args(argv)
    if args.frames < 2:
        p.error("--frames must be >= 2")
    if args.msaa is not None and not 0 <= args.msaa <= 16:
        p.error("--msaa must be in 0..16")
    if args.edge_mm is not None:
        try:
            edges = tuple(float(x) for x in args.edge_mm.split(","))
        except ValueError:
            edges = ()
        if len(edges) != 2 or min(edges) <= 0:
            p.error(f"--edge-mm wants two positive numbers AGENT,WRIST (mm), got {args.edge_mm!r}")
        args.edge_mm = edges
    return args


def record_states(env, n_states: int, seed: int) -> list[np.ndarray]:
    """Flat sim states: from init states 0, 1, ..., STEPS_PER_START smooth random moves each."""
    rng = np.random.default_rng(seed)
    states: list[np.ndarray] = []
    start = 0
    while len(states) < n_states:
        env.reset(start % env.n_init_states)
        direction = rng.uniform(-1, 1, 3)
        for _ in range(STEPS_PER_START):
            if len(states) == n_states:
                break
            action = np.zeros(7)
            action[:3] = 0.8 * direction + 0.2 * rng.uniform(-1, 1, 3)
            action[3:6] = 0.1 * rng.uniform(-1, 1, 3)
            action[6] = 1.0 if rng.random() < 0.3 else -1.0
            env.step(action)
            states.append(env.get_sim_state())
        start += 1
    return states


def measure(env, renderer, states: list[np.ndarray]) -> Measurement:
    n_views = len(renderer.camera_names)
    env.set_sim_state(states[0])
    env.render_views(), renderer.render()  # warm-up: first draws upload buffers
    stock_s = fast_s = stock_cpu = fast_cpu = 0.0
    abs_sum = np.zeros(n_views)
    done = 0
    sample = None
    for i, state in enumerate(states):
        env.set_sim_state(state)
        # Alternate the order so neither path always runs on a warm cache.
        order = ("stock", "fast") if i % 2 == 0 else ("fast", "stock")
        for path in order:
            t, c = time.perf_counter(), time.process_time()
            if path == "stock":
                stock = env.render_views()
                stock_s += time.perf_counter() - t
                stock_cpu += time.process_time() - c
            else:
                fast = renderer.render()
                fast_s += time.perf_counter() - t
                fast_cpu += time.process_time() - c
        abs_sum += np.abs(stock.astype(np.int16) - fast.astype(np.int16)).mean(axis=(1, 2, 3))
        done += n_views
        if sample is None or i == len(states) // 2:
            sample = (stock.copy(), fast.copy())
    profile = renderer.profile()
    per_view = (abs_sum / len(states)).tolist()
    return Measurement(done, stock_s, fast_s, stock_cpu, fast_cpu, float(np.mean(per_view)), per_view,
                       profile, renderer.stats_line, sample)


def png_title(m: Measurement, suite: str, task: int) -> str:
    """The figures of this run (what --json prints) and the conditions they were measured in."""
    when = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    load = os.getloadavg()[0]
    return (f"tail-bench render, {suite} task {task}, {m.frames} frames (128x128 views) per path, {when}, "
            f"load {load:.1f} on {os.cpu_count()} cores\n"
            f"stock {m.frames / m.stock_s:.2f} frames/s ({1000 * m.stock_cpu_s / m.frames:.0f} ms CPU/frame), "
            f"fast {m.frames / m.fast_s:.2f} frames/s ({1000 * m.fast_cpu_s / m.frames:.0f} ms CPU/frame): "
            f"{m.stock_s / m.fast_s:.2f}x; mean |diff| {m.mean_abs_diff:.3f} / 255")


def write_png(path: str, m: Measurement, camera_names, title: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    stock, fast = m.sample
    fig, axes = plt.subplots(len(camera_names), 3, figsize=(7.5, 2.6 * len(camera_names)), squeeze=False)
    for row, cam in enumerate(camera_names):
        diff = np.abs(stock[row].astype(np.int16) - fast[row].astype(np.int16)).mean(axis=2)
        panels = [(stock[row], f"stock {cam}"), (fast[row], f"fast {cam}"),
                  (diff, f"|diff| mean {diff.mean():.2f}")]
        for ax, (img, label) in zip(axes[row], panels):
            ax.imshow(img, cmap="magma", vmin=0, vmax=64) if img.ndim == 2 else ax.imshow(img)
            ax.set_title(label, fontsize=8)
            ax.axis("off")
    fig.suptitle(title or f"stock {m.frames / m.stock_s:.2f} frames/s, fast {m.frames / m.fast_s:.2f} frames/s "
                 f"({m.stock_s / m.fast_s:.2f}x), mean |diff| {m.mean_abs_diff:.3f} / 255", fontsize=8)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(args) -> Measurement:
    from sim_client.env import CAMERA_NAMES, TaskEnv
    from sim_client.render.fast_render import FastRenderConfig, FastRenderer
    from sim_client.suites import get_task

    task = get_task(args.suite, args.task)
    config = FastRenderConfig(cull=args.cull)
    if args.msaa is not None:
        config = replace(config, msaa_samples=args.msaa)
    if args.edge_mm is not None:
        config = replace(config, camera_edge_m=tuple((c, e / 1000) for c, e in zip(CAMERA_NAMES, args.edge_mm)))
    n_states = -(-args.frames // len(CAMERA_NAMES))
    with TaskEnv(task, cameras=True, camera_size=128) as env:
        states = record_states(env, n_states, args.seed)
        renderer = FastRenderer(env.libero_env, CAMERA_NAMES, env.camera_size, config)
        try:
            return measure(env, renderer, states)
        finally:
            renderer.close()


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    from sim_client.suites import SuiteError

    try:
        # LIBERO and robosuite print banners on stdout; keep it for our table / JSON.
        with contextlib.redirect_stdout(sys.stderr):
            m = run(args)
    except SuiteError as exc:
        print(f"tail-bench render: {exc}", file=sys.stderr)
        return 2
    except ImportError as exc:  # e.g. fast-simplification not installed
        print(f"tail-bench render: {exc}", file=sys.stderr)
        return 3
    stock_fps, fast_fps = m.frames / m.stock_s, m.frames / m.fast_s
    from sim_client.env import CAMERA_NAMES

    if args.png:
        write_png(args.png, m, CAMERA_NAMES, png_title(m, args.suite, args.task))
    lines = [
        f"task {args.suite}/{args.task}, {m.frames} frames (128x128 views) per path",
        f"{'path':<6} {'frames/s':>9} {'ms/frame':>9} {'cpu ms/frame':>13}",
        f"{'stock':<6} {stock_fps:9.1f} {1000 * m.stock_s / m.frames:9.1f} {1000 * m.stock_cpu_s / m.frames:13.1f}",
        f"{'fast':<6} {fast_fps:9.1f} {1000 * m.fast_s / m.frames:9.1f} {1000 * m.fast_cpu_s / m.frames:13.1f}",
        f"speed-up {stock_fps and fast_fps / stock_fps:.2f}x, mean |diff| {m.mean_abs_diff:.2f} / 255 "
        f"(per view {', '.join(f'{c} {d:.2f}' for c, d in zip(CAMERA_NAMES, m.per_view_diff))})",
        *(f"fast {cam}: scene {p['scene_ms']:.2f} ms, draw + read-back {p['draw_read_ms']:.2f} ms, "
          f"{p['scene_geoms']} geoms drawn" for cam, p in m.profile.items()),
        f"fast path build: {m.stats_line}",
    ]
    if args.png:
        lines.append(f"wrote {args.png}")
    print("\n".join(lines), file=sys.stderr if args.json else sys.stdout)
    if args.json:
        print(json.dumps({"stock_fps": round(stock_fps, 2), "fast_fps": round(fast_fps, 2),
                          "mean_abs_diff": round(m.mean_abs_diff, 3)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
