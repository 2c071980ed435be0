"""Train/serve skew: what the trainer builds from a recorded demonstration is what the served
path computes from the live simulation.

A real demonstration (tail-demos: scripted expert, LIBERO, fast renderer) is replayed in a
real TaskEnv, and each step's observation goes through tail-sim's RemotePolicy, the wire
protocol, a real tail-serve process (sessions, batching, engine) and back. For every step
the served action must equal the action the trainer's own batches (hdf5 reader, image
orientation, resize, state layout, instruction tokens, window alignment; both training
paths) give the same model and adapter for that step. A random, non-degenerate base and
adapter make any difference in the inputs show in the outputs. The action the env
executes is then checked to be the served action, unchanged.
"""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from bench.testkit import ServerProcess, make_adapter, make_base

os.environ.setdefault("MUJOCO_GL", "egl")
REPO = Path(__file__).resolve().parents[1]
STEPS = 40  # replayed steps: covers the first windows shorter than 8 and full ones after


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    root = tmp_path_factory.mktemp("skew")
    proc = subprocess.run([sys.executable, "-m", "sim_client.demos.cli", "generate", "--suite", "spatial",
                           "--tasks", "0", "--demos", "1", "--valid", "0", "--fast-render", "--out-dir", str(root / "demos")],
                          cwd=REPO, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    model, fingerprint = make_base(root / "base.safetensors", seed=3)
    (root / "adapters").mkdir()
    make_adapter(root / "adapters" / "spatial.safetensors", model, fingerprint, scale=0.2)
    return root


def trainer_actions(root: Path, path: str) -> tuple[np.ndarray, object]:
    """Per step of demo 0: the acted mode's mean from the trainer's batches of that path."""
    from adapters.file import load_adapter
    from adapters.weights import AdapterWeights
    from policy.checkpoint import load_base
    from policy.gmm import gmm_mode_mean
    from trainer.data import DataConfig, collate, load_suite, training_data
    from trainer.loop import TokenTable, to_model_batch

    model, fp = load_base(root / "base.safetensors")
    tensors, _ = load_adapter(root / "adapters" / "spatial.safetensors", base_fingerprint=fp)
    adapter = AdapterWeights.from_tensors(tensors)
    tasks = load_suite(root / "demos", "spatial", DataConfig(train_demos=1, val_demos=0))
    data = training_data(tasks, "train", DataConfig(train_demos=1, val_demos=0), path)
    tokens = TokenTable(model, [tasks[0].instruction], torch.device("cpu"))
    out = np.full((STEPS, 7), np.nan)
    with torch.no_grad():
        for i in range(len(data)):
            _, _, start = (int(v) for v in data.index[i])
            batch = to_model_batch(collate([data[i]]), model, tokens, torch.device("cpu"), None, None)
            acts = gmm_mode_mean(model(batch, adapter=adapter))[0].numpy()     # (targets or window, 7)
            if path == "segments":
                for j in range(int(batch["mask"][0].sum())):
                    if start + j < STEPS:
                        out[start + j] = acts[j]
            else:  # a window [s, s+8) holds what tail-serve holds at step s+7 (and at s+j for s = 0)
                for j in ([7] if start else range(8)):
                    if start + j < STEPS:
                        out[start + j] = acts[j]
    return out, tasks[0]


def test_served_actions_equal_the_trainers_for_every_step(recorded):
    from sim_client.env import TaskEnv
    from sim_client.episode import RemotePolicy
    from sim_client.hdf5_io import read_demo
    from sim_client.suites import get_task
    from tail_client.zenoh_config import free_port, local_endpoint

    want_seg, task_demos = trainer_actions(recorded, "segments")
    want_win, _ = trainer_actions(recorded, "windows")
    assert not np.isnan(want_seg).any() and not np.isnan(want_win).any()
    np.testing.assert_allclose(want_win, want_seg, atol=1e-5)  # both training paths: one window per step

    demo = read_demo(task_demos.path, 0, images=False)
    from trainer.data import DataConfig, SegmentDataset
    frames = SegmentDataset([task_demos], "train", DataConfig()).reader.window(0, task_demos, 0, 0, STEPS)
    spec = get_task("spatial", 0)
    assert task_demos.instruction == spec.language  # the same instruction text, so the same tokens
    port = free_port()
    server = ServerProcess(recorded / "base.safetensors", recorded / "adapters", port, recorded / "serve.log",
                           namespace=f"skew{os.getpid()}").start()
    env = TaskEnv(spec, fast_render=True)
    try:
        # two sessions: one sent the live simulation's observations, one the recorded frames
        live, stored = (RemotePolicy("spatial", namespace=f"skew{os.getpid()}", connect=[local_endpoint(port)])
                        for _ in range(2))
        live.wait_for_server(60)
        stored.wait_for_server(60)
        obs = env.reset(demo.init_index)
        live.start_episode("skew-live", spec.language)
        stored.start_episode("skew-stored", spec.language)
        served, served_stored, frame_diff = [], [], []
        for k in range(STEPS):
            # the simulator side: the live observation is the recorded one (state exactly; frames
            # up to the renderer's rounding, where upside-down frames would differ by ~55 / 255)
            np.testing.assert_array_equal(obs.state, task_demos.states[0][k])
            frame_diff.append(np.abs(obs.images.astype(float) - frames[k].astype(float)).mean())
            served.append(live.act(k, obs.images, obs.state).action)
            served_stored.append(stored.act(k, frames[k], obs.state).action)
            obs, _ = env.step(demo.actions[k])                                  # follow the demonstration
        live.close()
        stored.close()
    finally:
        env.close()
        server.stop()
    assert max(frame_diff) < 1.5, f"replayed frames differ from the stored ones by {max(frame_diff):.2f} / 255"
    # the same frames through the wire, sessions and engine: the trainer's actions to float rounding
    err = np.abs(np.stack(served_stored) - want_seg)
    assert err.max() < 1e-4, f"served vs trainer max |diff| {err.max():.2e} at step {err.max(1).argmax()}"
    # the live frames (renderer rounding, < 1.5 / 255 above) move a random policy's actions by
    # little: up to ~0.1 with the small preset's sharp stem keypoints (a spatial softmax on the
    # stride-8 map, its logits x10, can hop a grid cell on a rounding), 0.03 without them
    live_err = np.abs(np.stack(served) - want_seg)
    assert live_err.max() < 0.2, f"live served vs trainer max |diff| {live_err.max():.2e}"
    assert np.abs(want_seg).max() > 0.05 and np.std(want_seg, axis=0).max() > 1e-3  # outputs are not degenerate


def test_the_env_executes_the_served_action_unchanged(recorded):
    from sim_client.env import TaskEnv
    from sim_client.episode import RemotePolicy, run_episode
    from sim_client.suites import get_task
    from tail_client.zenoh_config import free_port, local_endpoint

    class RecordingEnv(TaskEnv):
        executed: list = []

        def step(self, action):
            self.executed.append(np.array(action, dtype=np.float64))
            return super().step(action)

    class RecordingPolicy(RemotePolicy):
        replies: list = []

        def act(self, step, images, state):
            reply = super().act(step, images, state)
            self.replies.append(reply.action.copy())
            return reply

    port = free_port()
    server = ServerProcess(recorded / "base.safetensors", recorded / "adapters", port, recorded / "serve2.log",
                           namespace=f"skewx{os.getpid()}").start()
    env = RecordingEnv(get_task("spatial", 0), fast_render=True)
    try:
        policy = RecordingPolicy("spatial", namespace=f"skewx{os.getpid()}", connect=[local_endpoint(port)])
        policy.wait_for_server(60)
        report = run_episode(env, policy, 40, max_steps=12)
        policy.close()
    finally:
        env.close()
        server.stop()
    assert report.steps == 12 and len(env.executed) == 12
    np.testing.assert_array_equal(np.stack(env.executed), np.stack(policy.replies))
