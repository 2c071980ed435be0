"""One served step of the `paper` preset, eager against torch.compile (inductor), in one process.

The step is the engine's per-request work once a session is past its window: the vision
tower on the new frame's two views (patch embeddings in), state encoder, FiLM, the decoder
over the 8-step window, the GMM head on the last step. Random weights: speed does not
depend on them. Prints one JSON line.

    PYTHONPATH=. python results/serve_paper/compile_probe.py THREADS DTYPE [REPEATS]
    e.g. PYTHONPATH=. python results/serve_paper/compile_probe.py 1 float32 15
"""
import json
import statistics
import sys
import time

import torch

from policy.config import preset
from policy.hardware import cpu_model, native_bf16
from policy.model import TAILPolicy

threads = int(sys.argv[1]) if len(sys.argv) > 1 else 1
dtype = getattr(torch, sys.argv[2]) if len(sys.argv) > 2 else torch.float32
repeats = int(sys.argv[3]) if len(sys.argv) > 3 else 15
torch.set_num_threads(threads)
torch.manual_seed(0)
cfg = preset("paper")
m = TAILPolicy(cfg).to(dtype).eval().requires_grad_(False)
V, T, P = cfg.n_views, cfg.context, (cfg.image_size // cfg.patch_size) ** 2


def step(patches, state, task, kept):
    img = m.vision.forward_embedded(patches, None, None)                       # (V, E)
    feats = torch.cat([img.view(1, 1, -1), m.state_encoder(state)[:, None]], dim=-1)
    tokens = torch.cat([kept, m.decoder.wte(m.fusion(feats, task, None))], dim=1)  # (1, T, D)
    return m.head(m.decoder(tokens, None)[:, -1:], None)


inputs = (torch.randn(V, P, cfg.vision_width, dtype=dtype), torch.randn(1, cfg.state_dim, dtype=dtype),
          torch.randn(1, cfg.embed_dim, dtype=dtype), torch.randn(1, T - 1, cfg.n_embd, dtype=dtype))


def median_ms(fn, warm: int = 3) -> float:
    with torch.inference_mode():
        for _ in range(warm):
            fn(*inputs)
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            fn(*inputs)
            times.append((time.perf_counter() - start) * 1000)
    return round(statistics.median(times), 1)


out = {"cpu": cpu_model(), "native_bf16": native_bf16(), "threads": threads, "dtype": str(dtype),
       "repeats": repeats, "eager_ms": median_ms(step)}
start = time.perf_counter()
compiled = torch.compile(step)
with torch.inference_mode():
    compiled(*inputs)
out["compile_s"] = round(time.perf_counter() - start, 1)
out["compiled_ms"] = median_ms(compiled)
out["eager_again_ms"] = median_ms(step)
with torch.inference_mode():
    out["max_abs_diff_means"] = float((step(*inputs).means.float() - compiled(*inputs).means.float()).abs().max())
print(json.dumps(out))
