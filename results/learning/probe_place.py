"""Where a spatial pick-and-place policy grasps and releases, against where the objects are.

  .venv/bin/python results/learning/probe_place.py BASE ADAPTER TASK {held,sampled,train} I,J,...
  .venv/bin/python results/learning/probe_place.py --demos TASK     # the expert's demonstrations

Per episode (in-process, fast renderer, the suite's 220-step limit): success, and at each
gripper close/open the hand's position and the bowl's offset from the plate (metres). With
--demos: the same two points over the 40 training demonstrations of TASK, and how far the
target bowl of held-out and sampled layouts lies from the training layouts (in std).
"""
from __future__ import annotations

import glob
import os
import sys

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

from sim_client.env import TaskEnv  # noqa: E402
from sim_client.suites import get_task  # noqa: E402

BOWL, PLATE = "akita_black_bowl_1", "plate_1"


def points(env) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    le = env.libero_env
    hand = le.sim.data.site_xpos[le.robots[0].eef_site_id].copy()
    return hand, le.sim.data.body_xpos[le.obj_body_id[BOWL]].copy(), le.sim.data.body_xpos[le.obj_body_id[PLATE]].copy()


def rollouts(base: str, adapter: str, task_index: int, which: str, indices: list[int]) -> None:
    import torch

    from sim_client.episode import LocalPolicy

    torch.set_num_threads(1)
    policy = LocalPolicy.from_files(base, adapter)
    task = get_task("spatial", task_index)
    env = TaskEnv(task, cameras=True, fast_render=True)
    for i in indices:
        obs = env.reset_sampled(i) if which == "sampled" else env.reset(i)
        policy.start_episode(f"probe{i}", task.language)
        closed, events, ok, t = False, [], False, 0
        for t in range(220):
            action = policy.act(t, obs.images, obs.state).action
            obs, ok = env.step(action)
            if (action[-1] > 0) != closed:
                closed = action[-1] > 0
                hand, bowl, plate = points(env)
                events.append(f"step {t} {'close' if closed else 'open '} hand {np.round(hand, 3)} "
                              f"bowl-plate {np.round((bowl - plate)[:2], 3)}")
            if ok:
                break
        _, bowl, plate = points(env)
        print(f"{which} {i}: success {ok} after {t + 1} steps; plate {np.round(plate[:2], 3)}, "
              f"bowl ends {np.round(bowl[:2], 3)}")
        for e in events[:4]:
            print("   ", e)
    env.close()


def demos(task_index: int) -> None:
    from sim_client.hdf5_io import open_demos

    task = get_task("spatial", task_index)
    path = [p for p in glob.glob("data/learning/spatial/*.hdf5") if os.path.basename(p).startswith(task.name)][0]
    _, data, keys = open_demos(path)
    env = TaskEnv(task, cameras=False)
    grasp, release = [], []
    for k in keys[:40]:
        acts, states = data[k]["actions"][:], data[k]["states"][:]
        close = int(np.argmax(acts[:, -1] > 0))
        opened = close + int(np.argmax(acts[close:, -1] < 0))
        env.set_sim_state(states[close])
        hand, bowl, _ = points(env)
        grasp.append((hand - bowl)[:2])
        env.set_sim_state(states[opened])
        hand, bowl, plate = points(env)
        release.append(np.r_[(bowl - plate)[:2], (hand - plate)[:2]])
    grasp, release = np.array(grasp), np.array(release)
    print(f"{task.language}: 40 training demonstrations")
    print(f"  grasp: hand - bowl {grasp.mean(0).round(3)} (std {grasp.std(0).round(3)})")
    print(f"  release: bowl - plate {release[:, :2].mean(0).round(3)} (std {release[:, :2].std(0).round(3)}), "
          f"hand - plate {release[:, 2:].mean(0).round(3)} (std {release[:, 2:].std(0).round(3)})")
    layouts = {"train": [], "held": [], "sampled": []}
    for i in range(50):
        env.reset(i)
        layouts["train" if i < 40 else "held"].append(points(env)[1][:2])
    for s in range(10):
        env.reset_sampled(s)
        layouts["sampled"].append(points(env)[1][:2])
    train = np.array(layouts["train"])
    for name in ("held", "sampled"):
        z = np.hypot(*((np.array(layouts[name]) - train.mean(0)) / train.std(0)).T)
        print(f"  target bowl, {name} layouts: {' '.join(f'{v:.1f}' for v in z)} std from the training layouts' mean")
    env.close()


if __name__ == "__main__":
    if sys.argv[1] == "--demos":
        demos(int(sys.argv[2]))
    else:
        rollouts(sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4], [int(x) for x in sys.argv[5].split(",")])
