"""One served step of a preset, eager against torch.compile (inductor) and a frozen TorchScript trace, in one process.

The step is the engine's per-request work once a session is past its window: the vision
tower on the new frame's two views (patch embeddings in), state encoder, FiLM, the decoder
over the 8-step window, the GMM head on the last step. Random weights: speed does not
depend on them. `eager_prepared_ms` is the step with the blocks in tail-serve's inference form
(fused q/k/v, folded activation); the compiled and traced steps take the plain blocks (the
inference form's weights check reads storage pointers, which torch.compile cannot trace
through). With `served`, the step is the one tail-serve runs: from the uint8 frames (the
engine's folded stem or patch matrix) with the blocks in the inference form, eager against
compiled only. Prints one JSON line.

    PYTHONPATH=. python results/serve_paper/compile_probe.py THREADS DTYPE [REPEATS] [PRESET] [served]
    e.g. PYTHONPATH=. python results/serve_paper/compile_probe.py 1 float32 15
         PYTHONPATH=. python results/serve_paper/compile_probe.py 1 float32 300 small
         PYTHONPATH=. python results/serve_paper/compile_probe.py 1 float32 300 small served
"""
import json
import statistics
import sys
import time

import torch

from policy.blocks import Block
from policy.config import preset
from toolbox.hardware import cpu_model, native_bf16
from policy.model import TAILPolicy

threads = int(sys.argv[1]) if len(sys.argv) > 1 else 1
dtype = getattr(torch, sys.argv[2]) if len(sys.argv) > 2 else torch.float32
repeats = int(sys.argv[3]) if len(sys.argv) > 3 else 15
preset_name = sys.argv[4] if len(sys.argv) > 4 else "paper"
torch.set_num_threads(threads)
torch.manual_seed(0)
cfg = preset(preset_name)
m = TAILPolicy(cfg).to(dtype).eval().requires_grad_(False)
V, T, P = cfg.n_views, cfg.context, (cfg.image_size // cfg.patch_size) ** 2
served = len(sys.argv) > 5 and sys.argv[5] == "served"


def plain_step(patches, state, task, kept):   # the plain blocks, patch embeddings in
    img = m.vision.forward_embedded(patches, None, None)                       # (V, E) (keypoints from tokens)
    feats = torch.cat([img.view(1, 1, -1), m.state_encoder(state)[:, None]], dim=-1)
    tokens = torch.cat([kept, m.decoder.wte(m.fusion(feats, task, None))], dim=1)  # (1, T, D)
    return m.head(m.decoder(tokens, None)[:, -1:], None)


step = plain_step
inputs = (torch.randn(V, P, cfg.vision_width, dtype=dtype), torch.randn(1, cfg.state_dim, dtype=dtype),
          torch.randn(1, cfg.embed_dim, dtype=dtype), torch.randn(1, T - 1, cfg.n_embd, dtype=dtype))
if served:
    from server.engine import Engine

    engine = Engine(m, dtype)   # prepares the blocks and folds the pixel normalisation

    def served_step(frames, state, task, kept):
        patches, points = engine._patch_embed(frames)                          # (V, H, W, 3) uint8 in
        img = m.vision.forward_embedded(patches, points, None)
        feats = torch.cat([img.view(1, 1, -1), m.state_encoder(state)[:, None]], dim=-1)
        tokens = torch.cat([kept, m.decoder.wte(m.fusion(feats, task, None))], dim=1)
        return m.head(m.decoder(tokens, None)[:, -1:], None)

    step = served_step
    inputs = (torch.randint(0, 256, (V, cfg.image_size, cfg.image_size, 3), dtype=torch.uint8),) + inputs[1:]


def median_ms(fn, warm: int = max(3, repeats // 10)) -> float:
    with torch.inference_mode():
        for _ in range(warm):
            fn(*inputs)
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            fn(*inputs)
            times.append((time.perf_counter() - start) * 1000)
    return round(statistics.median(times), 2)


out = {"cpu": cpu_model(), "native_bf16": native_bf16(), "preset": preset_name, "served": served,
       "threads": threads, "dtype": str(dtype), "repeats": repeats, "eager_ms": median_ms(step)}
start = time.perf_counter()
compiled = torch.compile(step)
with torch.inference_mode():
    compiled(*inputs)
out["compile_s"] = round(time.perf_counter() - start, 1)
out["compiled_ms"] = median_ms(compiled)
out["eager_again_ms"] = median_ms(step)
with torch.inference_mode():
    out["max_abs_diff_means"] = float((step(*inputs).means.float() - compiled(*inputs).means.float()).abs().max())
if served:
    print(json.dumps(out))
    sys.exit(0)


class Step(torch.nn.Module):
    def forward(self, patches, state, task, kept):
        return step(patches, state, task, kept).means


with torch.no_grad():   # a trace holds the weights as constants once frozen
    start = time.perf_counter()
    traced = torch.jit.freeze(torch.jit.trace(Step().eval(), inputs, check_trace=False))
    traced(*inputs)
    out["trace_s"] = round(time.perf_counter() - start, 1)
    out["traced_frozen_ms"] = median_ms(traced)
    out["max_abs_diff_means_traced"] = float((step(*inputs).means.float() - traced(*inputs).float()).abs().max())
for module in m.modules():
    if isinstance(module, Block):
        module.prepare_inference()
out["eager_prepared_ms"] = median_ms(step)
print(json.dumps(out))
