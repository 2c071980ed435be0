"""`tail-train probe-layout`: can the base's image features tell where the target object is?

A policy can only follow the objects if its frozen image features carry their positions.
This fits, per task, ridge regressions from the features of each demonstration's first
frame (before anything moved) to the target object's start (x, y, from the simulator state
stored in the demo), and reports the cross-validated R² per axis for each feature set:
each view's spatial-softmax keypoints, each view's projected embedding, and both views'
embeddings together, and as the control the agentview picture itself (32 x 32, grey).
R² ~0: the features do not say where the target is (an adapter on this base cannot learn
to look at it); ~1: they do. With layouts that barely vary (the
benchmark's 0.8 cm), R² is noisy: probe on demonstrations from wide placements.

The ridge penalty is chosen per feature set from a small grid by the same K-fold split,
so the figure is slightly optimistic; the shuffled-target control (the same fit against a
permutation of the targets) says how far above chance it is.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

ALPHAS = (1e-3, 1e-2, 1e-1, 1.0, 10.0, 100.0)
VIEWS = ("agentview", "eye_in_hand")


def target_starts(task, spec) -> np.ndarray:
    """(n_demos, 2) world x, y of the goal's target object in each demo's first state."""
    from sim_client.env import TaskEnv
    from sim_client.events import goal_target, position
    from sim_client.expert.geometry import Scene
    from sim_client.hdf5_io import read_demo

    env = TaskEnv(spec, cameras=False)
    try:
        env.reset(0)
        scene = Scene(env.libero_env)
        name = goal_target(scene).target
        out = []
        for i in range(len(task.demo_keys)):
            env.set_sim_state(read_demo(Path(task.path), int(task.demo_keys[i].split("_")[1]), images=False).states[0])
            out.append(position(Scene(env.libero_env), name)[:2])
        return np.asarray(out)
    finally:
        env.close()


@torch.no_grad()
def first_frame_features(model, task, reader, ti: int) -> dict[str, np.ndarray]:
    """Feature sets of every demo's first frame: {name: (n_demos, d)}."""
    frames = np.stack([reader.window(ti, task, d, 0, 1)[0] for d in range(len(task.demo_keys))])  # (N, 2, H, W, 3)
    pixels = torch.from_numpy(frames).permute(0, 1, 4, 2, 3).float().div_(255.0)  # (N, 2, 3, H, W)
    size = model.cfg.image_size
    if pixels.shape[-1] != size:
        pixels = torch.nn.functional.interpolate(pixels.flatten(0, 1), size=(size, size), mode="bilinear",
                                                 align_corners=False).view(*pixels.shape[:3], size, size)
    feats = {}
    for v, view in enumerate(VIEWS):
        x = pixels[:, v]
        _, points = model.vision.embed(x)
        if points is not None:
            feats[f"{view}_keypoints"] = points.flatten(1).numpy()
        feats[f"{view}_embedding"] = model.vision(x).numpy()
    feats["both_embeddings"] = np.concatenate([feats["agentview_embedding"], feats["eye_in_hand_embedding"]], 1)
    # the control: what the picture itself holds (agentview at 32 x 32, grey), whatever the model
    grey = pixels[:, 0].mean(1, keepdim=True)
    feats["agentview_pixels_32"] = torch.nn.functional.adaptive_avg_pool2d(grey, 32).flatten(1).numpy()
    return feats


def cv_r2(x: np.ndarray, y: np.ndarray, folds: int = 5, seed: int = 0) -> tuple[list[float], float]:
    """Best-alpha K-fold R² per column of y, and that alpha."""
    n = len(x)
    order = np.random.default_rng(seed).permutation(n)
    parts = np.array_split(order, min(folds, n))
    best = None
    for alpha in ALPHAS:
        pred = np.zeros_like(y)
        for test in parts:
            train = np.setdiff1d(order, test)
            mu, sd = x[train].mean(0), x[train].std(0) + 1e-8
            xt = (x[train] - mu) / sd
            ym = y[train].mean(0)
            w = np.linalg.solve(xt.T @ xt + alpha * len(train) * np.eye(x.shape[1]), xt.T @ (y[train] - ym))
            pred[test] = ((x[test] - mu) / sd) @ w + ym
        r2 = 1 - ((y - pred) ** 2).sum(0) / ((y - y.mean(0)) ** 2).sum(0).clip(1e-12)
        if best is None or r2.mean() > np.mean(best[0]):
            best = ([round(float(v), 3) for v in r2], alpha)
    return best


def probe(base: str, data: str, suite: str, tasks: list[int] | None = None, say=lambda _: None) -> dict:
    from policy.checkpoint import load_base
    from sim_client.suites import get_suite
    from trainer.data import DataConfig, _ImageReader, load_suite

    model, fingerprint = load_base(base)
    specs = {t.name: t for t in get_suite(suite).tasks}
    demos = load_suite(data, suite, DataConfig())
    reader = _ImageReader(0)
    rows = []
    for ti, task in enumerate(demos):
        spec = specs.get(task.name)
        if spec is None or (tasks is not None and spec.index not in tasks):
            continue
        y = target_starts(task, spec)
        feats = first_frame_features(model, task, reader, ti)
        shuffled = y[np.random.default_rng(1).permutation(len(y))]
        fits = {}
        for name, x in feats.items():
            r2, alpha = cv_r2(x, y)
            fits[name] = {"r2_xy": r2, "alpha": alpha, "shuffled_r2_xy": cv_r2(x, shuffled)[0]}
        rows.append({"task_index": spec.index, "name": task.name, "demos": len(y),
                     "target_std_m": [round(float(v), 4) for v in y.std(0)], "fits": fits})
        say(f"task {spec.index}: " + ", ".join(f"{k} {v['r2_xy']}" for k, v in fits.items()))
    reader.close()
    return {"base": str(base), "base_fingerprint": fingerprint, "data": str(data), "suite": suite, "tasks": rows}


def format_table(report: dict) -> str:
    lines = [f"R² of the target's start (x, y) from the first frame's features, {report['base']}",
             "task  demos  target std (x, y) m   feature set              R² (x, y)       shuffled"]
    for r in report["tasks"]:
        for name, f in r["fits"].items():
            lines.append(f"{r['task_index']:>4}  {r['demos']:>5}  {str(r['target_std_m']):20}  {name:24} "
                         f"{str(f['r2_xy']):15} {f['shuffled_r2_xy']}")
    return "\n".join(lines)
