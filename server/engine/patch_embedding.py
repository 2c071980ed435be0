"""The vision tower's first step for raw uint8 frames, as tail-serve computes it.

A frame's patches of uint8 pixels times one (width, p*p*3) matrix, into which the /255 and
CLIP's per-channel normalisation are folded (with a bias): the same affine map as
`VisionTower.forward`, with no elementwise pass over the pixels left. Two forms of the product:

- float: the folded matrix in the compute dtype (policy.blocks.FrozenLinear);
- int8 limbs, for float32 serving. A pixel is an integer, so p - 128 is exactly an int8. The
  matrix, scaled per output column into [-127, 127], is split into three int8 limbs,
  W ~ s (w1 + w2/254 + w3/254**2): 24 bits, float32's own precision. One int8 matmul against
  the three limbs side by side accumulates exactly in int32 (|sum| <= K * 128 * 128 < 2**31),
  and the result is float32's to within float32 rounding (checked at build: the limbs must
  reproduce the matrix to 2**-22 of each column's largest entry). It runs at the int8 rate
  (VNNI / AMX), several times the float32 GEMM's (docs/SERVING.md).

`PatchEmbedding` times both forms once at start and keeps the faster (the int8 one needs
`torch._int_mm` and gains only where the CPU has int8 dot-product instructions).
"""
from __future__ import annotations

import logging
import time

import torch

from policy.blocks import FrozenLinear

log = logging.getLogger("tail-serve")
LIMB = 254.0  # limb ratio: a rounding residual in [-0.5, 0.5] times 254 stays in [-127, 127]


def int8_limbs(w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """w (N, K) float -> (limbs (3N, K) int8, column scales s (N,) float64): w ~ s (l1 + l2/254 + l3/254**2)."""
    w = w.double()
    s = w.abs().amax(dim=1).clamp_min(1e-30) / 127.0
    r = w / s[:, None]                                # |r| <= 127
    limbs = []
    for _ in range(3):
        q = r.round()                                  # in [-127, 127], no clamping needed
        limbs.append(q)
        r = (r - q) * LIMB
    return torch.cat(limbs).to(torch.int8), s


class PatchEmbedding:
    def __init__(self, weight: torch.Tensor, bias: torch.Tensor, patch: int, image_size: int, dtype: torch.dtype):
        """weight (width, p*p*3) float, applied to patches of raw pixels in (row, column, RGB)
        order; bias (width,); image_size: the side of the frames it will see (for the timing)."""
        self.patch, self.image_size, self.dtype = patch, image_size, dtype
        self.width, self.k = weight.shape
        self._float = FrozenLinear(weight.to(dtype), bias.to(dtype))
        self._int8 = self._build_int8(weight, bias) if dtype == torch.float32 else None
        if self._int8 is not None and not self._int8_is_faster():
            self._int8 = None
        self.form = "int8 limbs" if self._int8 is not None else "float"

    # ---------------------------------------------------------------- int8 limbs
    def _build_int8(self, weight: torch.Tensor, bias: torch.Tensor):
        if not hasattr(torch, "_int_mm"):
            return None
        limbs, s = int8_limbs(weight)
        n = self.width
        rebuilt = sum(limbs[i * n:(i + 1) * n].double() / LIMB ** i for i in range(3)) * s[:, None]
        err = ((rebuilt - weight.double()).abs().amax(dim=1) / (s * 127.0)).max().item()
        if err > 2.0 ** -22:
            log.info("patch embedding: int8 limbs off by %.1e of a column's range; using float", err)
            return None
        scales = torch.stack([s / LIMB ** i for i in range(3)]).float()        # (3, N)
        # x = p - 128: the 128 * rowsum(W) it drops is a constant of each column
        offset = (bias.double() + 128.0 * rebuilt.sum(dim=1)).float()             # (N,)
        try:
            probe = torch._int_mm(torch.zeros(17, self.k, dtype=torch.int8), limbs.t())
        except RuntimeError as exc:   # no int8 matmul on this build
            log.info("patch embedding: no int8 matmul here (%s); using float", str(exc).splitlines()[0])
            return None
        assert probe.dtype == torch.int32
        return limbs, scales, offset

    def _embed_int8(self, patches: torch.Tensor) -> torch.Tensor:
        """patches (M, K) int8, the pixels' bytes as copied into int8 (p - 256 from 128 up) -> (M, width) float32."""
        limbs, scales, offset = self._int8
        x = patches.bitwise_xor_(-128)                                           # p - 128, exactly
        acc = torch._int_mm(x, limbs.t()).view(-1, 3, self.width).float()        # (M, 3, N)
        return torch.addcmul(offset, acc[:, 0], scales[0]).addcmul_(acc[:, 1], scales[1]).addcmul_(acc[:, 2], scales[2])

    def _int8_is_faster(self, frames: int = 16, repeats: int = 5) -> bool:
        images = torch.randint(0, 256, (frames, self.image_size, self.image_size, 3), dtype=torch.uint8)

        def best(form: str) -> float:
            times = []
            for _ in range(repeats):
                start = time.perf_counter()
                self.embed(images, form)
                times.append(time.perf_counter() - start)
            return min(times)

        with torch.inference_mode():
            best("int8"), best("float")   # warm-up
            t_int8, t_float = best("int8"), best("float")
        log.info("patch embedding: int8 limbs %.3f ms, float %.3f ms for %d frames", t_int8 * 1e3, t_float * 1e3, frames)
        return t_int8 < t_float

    # ---------------------------------------------------------------- the step
    def __call__(self, images: torch.Tensor) -> torch.Tensor:
        """images (N, H, W, 3) uint8 -> patch embeddings (N, P, width) in the compute dtype."""
        return self.embed(images, "int8" if self._int8 is not None else "float")

    def embed(self, images: torch.Tensor, form: str) -> torch.Tensor:
        N, H, W, C = images.shape
        p = self.patch
        g_h, g_w = H // p, W // p
        # gather the patches in one pass: (N, H, W, 3) -> (N, P, p*p*3), in (row, column, RGB) order
        src = images.view(N, g_h, p, g_w, p, C).permute(0, 1, 3, 2, 4, 5)
        if form == "int8":
            # copied into int8 the bytes wrap (200 -> -56); flipping the top bit then gives p - 128.
            # (A uint8 -> int8 view would do the same, but a traced step graph cannot hold one.)
            patches = torch.empty(N * g_h * g_w, p * p * C, dtype=torch.int8)
            patches.view(N, g_h, g_w, p, p, C).copy_(src)
            return self._embed_int8(patches).view(N, g_h * g_w, self.width)
        patches = torch.empty(N, g_h * g_w, p * p * C, dtype=self.dtype)
        patches.view(N, g_h, g_w, p, p, C).copy_(src)                           # and convert
        return self._float(patches)

