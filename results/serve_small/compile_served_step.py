"""The engine's served step of the `small` preset from raw frames, eager against torch.compile.

Unlike results/serve_paper/compile_probe.py this runs the blocks in tail-serve's inference
form (server.engine.Engine prepares them) and starts from the uint8 frames (the engine's
folded stem), so it is the step tail-serve runs for one session past its window, base
weights, without the engine's batch bookkeeping. Prints one JSON line.

    PYTHONPATH=. python results/serve_small/compile_served_step.py [REPEATS]
"""
import json
import statistics
import sys
import time

import numpy as np
import torch

from policy.config import preset
from policy.hardware import cpu_model
from policy.model import TAILPolicy
from server.engine import Engine

repeats = int(sys.argv[1]) if len(sys.argv) > 1 else 300
torch.set_num_threads(1)
torch.manual_seed(0)
m = TAILPolicy(preset("small")).eval().requires_grad_(False)
engine = Engine(m)
rng = np.random.default_rng(0)
frames = torch.from_numpy(rng.integers(0, 256, (1, 2, m.cfg.image_size, m.cfg.image_size, 3), dtype=np.uint8))
state = torch.randn(1, m.cfg.state_dim)


def step(images, state, task, kept):
    R, V = images.shape[:2]
    patches, points = engine._patch_embed(images.view(R * V, *images.shape[2:]))
    img = m.vision.forward_embedded(patches, points, None)                          # (R*V, E)
    feats = torch.cat([img.view(R, 1, V * img.shape[-1]), m.state_encoder(state)[:, None]], dim=-1)
    tokens = torch.cat([kept, m.decoder.wte(m.fusion(feats, task, None))], dim=1)  # (R, T, D)
    return m.head(m.decoder(tokens, None)[:, -1:], None).means


with torch.inference_mode():
    task = m.encode_task(m.tokenize(["pick up the bowl"]))
    inputs = (frames, state, task, torch.randn(1, m.cfg.context - 1, m.cfg.n_embd))

    def median_ms(fn) -> float:
        for _ in range(max(3, repeats // 10)):
            fn(*inputs)
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            fn(*inputs)
            times.append((time.perf_counter() - start) * 1000)
        return round(statistics.median(times), 2)

    out = {"cpu": cpu_model(), "threads": 1, "repeats": repeats, "eager_ms": median_ms(step)}
    start = time.perf_counter()
    compiled = torch.compile(step)
    compiled(*inputs)
    out["compile_s"] = round(time.perf_counter() - start, 1)
    out["compiled_ms"] = median_ms(compiled)
    out["eager_again_ms"] = median_ms(step)
    out["max_abs_diff_means"] = float((step(*inputs) - compiled(*inputs)).abs().max())
print(json.dumps(out))
