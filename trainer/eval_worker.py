"""One simulation-evaluation worker process (started by trainer.evaluate.Evaluator).

Protocol: JSON lines, never pickle. stdin: {"job": {...}} per episode, EOF = stop.
stdout (lines starting with PREFIX): {"ready": true} once, then {"result": {...}} per
job, or {"error": "..."} for a job that could not run. The worker keeps its last policy
and a few environments between jobs, since building a LIBERO env costs ~12 s.

Evaluation is deterministic: one torch thread, fp32, the GMM's most probable mode's
mean, a fixed init state per episode; re-running a job with the same files gives the
same episode.
"""
from __future__ import annotations

import hashlib
import json
import os
import sys
from collections import OrderedDict

PREFIX = "@@tail-eval "
# One live env per worker: a LIBERO env with its cameras holds ~1.8 GB here (a worker kept four:
# 7.7 GB), and an evaluation runs a task's episodes back to back, so a second env would save
# only its construction (seconds) when the next task or suite starts.
MAX_ENVS = 1


def _emit(msg: dict) -> None:
    sys.stdout.write(PREFIX + json.dumps(msg) + "\n")
    sys.stdout.flush()


def load_policy(spec: dict):
    """spec: base, artefact (adapter file / whole-model checkpoint / None), kind, packnet."""
    import torch
    from adapters import AdapterWeights
    from adapters.file import load_adapter
    from policy.checkpoint import load_base
    from sim_client.episode import LocalPolicy

    model, fp = load_base(spec["base"], verify=False)
    adapter = None
    if spec["kind"] == "adapter":
        tensors, meta = load_adapter(spec["artefact"], base_fingerprint=fp, policy_cfg=model.cfg)
        adapter = AdapterWeights.from_tensors(tensors)
    elif spec["kind"] == "model":
        model, _ = load_base(spec["artefact"], verify=False)
        if spec.get("packnet_state"):
            from toolbox.safetensors_io import read_file
            from trainer.baselines.packnet import PackNet
            owners, _ = read_file(spec["packnet_state"])
            pn = PackNet(model)
            pn.load_state_tensors(owners)
            model.load_state_dict(pn.weights_for(model.state_dict(), int(spec["packnet_stage"])))
    model.eval()
    return LocalPolicy(model, adapter=adapter, adapter_id=spec.get("label", "eval")), torch


def _policy_key(spec: dict) -> str:
    """The spec plus each file's size and mtime: a rewritten file (the weights under
    evaluation are rewritten at every evaluation) is loaded again, never served stale."""
    stamps = []
    for k in ("base", "artefact", "packnet_state"):
        path = spec.get(k)
        if path:
            st = os.stat(path)
            stamps.append((k, st.st_size, st.st_mtime_ns))
    return json.dumps([spec, stamps], sort_keys=True)


def _recording(act, digest):
    """Wrap policy.act so every action's bytes go into `digest`: two evaluations that
    acted identically have the same digest (how TAIL's BWT = 0 is checked, not assumed)."""
    def wrapped(step, images, state):
        reply = act(step, images, state)
        digest.update(reply.action.astype("<f8").tobytes())
        return reply
    return wrapped


def main() -> int:
    import torch

    torch.set_num_threads(1)
    from sim_client.env import TaskEnv
    from sim_client.episode import run_episode
    from sim_client.suites import get_task

    envs: OrderedDict = OrderedDict()
    policy_key, policy = None, None
    _emit({"ready": True})
    for line in sys.stdin:
        line = line.strip()
        if not line:
            continue
        job = json.loads(line)["job"]
        try:
            key = _policy_key(job["policy"])
            if key != policy_key:
                policy, _ = load_policy(job["policy"])
                policy_key = key
            ekey = (job["suite"], job["task_index"])
            if ekey not in envs:
                while len(envs) >= MAX_ENVS:
                    envs.popitem(last=False)[1].close()
                spec = get_task(job["suite"], job["task_index"])
                envs[ekey] = TaskEnv(spec, cameras=True, camera_size=job.get("camera_size", 128),
                                     fast_render=job.get("fast_render", False))
            envs.move_to_end(ekey)  # (each TaskEnv binds its own GL context when it renders)
            digest = hashlib.sha256()
            policy.act = _recording(type(policy).act.__get__(policy), digest)
            report = run_episode(envs[ekey], policy, job["init_index"], job["max_steps"],
                                 placement_seed=job.get("placement_seed"))
            _emit({"result": {"id": job["id"], "success": bool(report.success), "steps": report.steps,
                              "status": report.status, "reason": report.failure_reason,
                              "seconds": report.seconds, "actions_sha256": digest.hexdigest()[:16]}})
        except Exception as exc:  # reported to the parent, which decides
            _emit({"error": f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}",
                   "id": job.get("id")})
    for env in envs.values():
        env.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
