"""The paper's image augmentations (appendix B.3, table 6) on batched torch tensors.

Colour jitter (brightness, contrast, saturation, hue 0.3; p 0.9), random affine
(15 degrees, translate 0.1; p 0.6) and random erase (p 0.1), written directly in torch
(no torchvision). One set of parameters per (sample, view), shared across the time
steps of a window so the motion in a window stays consistent.

Parameters are drawn for the whole global batch from a generator every rank seeds the
same way, and each rank keeps its slice: DDP then sees exactly the augmentations a
single process would.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F


@dataclass
class AugmentConfig:
    brightness: float = 0.3
    contrast: float = 0.3
    saturation: float = 0.3
    hue: float = 0.3
    color_p: float = 0.9
    degrees: float = 15.0
    translate: float = 0.1
    affine_p: float = 0.6
    erase_p: float = 0.1
    erase_scale: tuple[float, float] = (0.02, 0.33)
    erase_ratio: tuple[float, float] = (0.3, 3.3)
    # "affine": the paper's rotation + translation; "shift": random shifts only; "crop": shifts of a
    # few pixels (robomimic's random crop, about 2 cm at the plate); "none": no warp, so a 1 cm offset
    # of the plate (about a pixel in agentview) is not drowned in shifts of up to 6 cm
    geometry: str = "affine"
    shift_pixels: int = 8     # "shift": up to this many pixels each way (edges replicated)
    crop_pixels: int = 3      # "crop": up to this many


def _uniform(n: int, lo: float, hi: float, g: torch.Generator) -> torch.Tensor:
    return lo + (hi - lo) * torch.rand(n, generator=g)


# Hue: rotation of the chroma plane in YIQ space. It is the linear counterpart of the
# HSV hue shift torchvision uses, and ~30x cheaper on CPU (one 3x3 matrix per image).
_RGB_TO_YIQ = torch.tensor([[0.299, 0.587, 0.114],
                            [0.596, -0.274, -0.322],
                            [0.211, -0.523, 0.312]])
_YIQ_TO_RGB = torch.linalg.inv(_RGB_TO_YIQ)


def hue_matrices(shift: torch.Tensor) -> torch.Tensor:
    """(N,) hue shifts in turns (1.0 = full circle) -> (N, 3, 3) RGB->RGB matrices."""
    ang = shift * 2 * math.pi
    cos, sin = torch.cos(ang), torch.sin(ang)
    rot = torch.zeros(shift.shape[0], 3, 3)
    rot[:, 0, 0] = 1
    rot[:, 1, 1], rot[:, 1, 2], rot[:, 2, 1], rot[:, 2, 2] = cos, -sin, sin, cos
    return _YIQ_TO_RGB @ rot @ _RGB_TO_YIQ


def color_jitter(x: torch.Tensor, cfg: AugmentConfig, g: torch.Generator, n: int, offset: int,
                 repeat: int = 1) -> torch.Tensor:
    """x: float (N * repeat, 3, H, W) in [0, 1]; N rows of parameters (this rank's slice of
    n), each used for `repeat` consecutive images."""
    sl = slice(offset, offset + x.shape[0] // repeat)
    apply = (torch.rand(n, generator=g) < cfg.color_p)[sl]
    bright = _uniform(n, 1 - cfg.brightness, 1 + cfg.brightness, g)[sl]
    contrast = _uniform(n, 1 - cfg.contrast, 1 + cfg.contrast, g)[sl]
    sat = _uniform(n, 1 - cfg.saturation, 1 + cfg.saturation, g)[sl]
    hue = _uniform(n, -cfg.hue, cfg.hue, g)[sl]
    # brightness, contrast, saturation and hue are each linear in RGB, so they compose
    # into one affine map per image (clamped once at the end): y = A x + offset
    gray_w = torch.tensor([0.299, 0.587, 0.114])
    eye = torch.eye(3).expand(len(sat), 3, 3)
    sat_m = sat.view(-1, 1, 1) * eye + (1 - sat).view(-1, 1, 1) * gray_w.view(1, 1, 3).expand(len(sat), 3, 3)
    a_m = (bright * contrast).view(-1, 1, 1) * (hue_matrices(hue) @ sat_m)
    a_m = torch.where(apply.view(-1, 1, 1), a_m, eye)
    mean_gray = (x.view(x.shape[0], 3, -1).mean(2) @ gray_w.to(x)).view(-1)  # per image
    per_img = lambda t: t.repeat_interleave(repeat).to(x)  # noqa: E731
    offset_v = per_img(torch.where(apply, (1 - contrast) * bright, torch.zeros_like(bright))) * mean_gray
    y = torch.bmm(a_m.repeat_interleave(repeat, 0).to(x), x.flatten(2)) + offset_v.view(-1, 1, 1)
    return y.view_as(x).clamp(0, 1)


def random_affine(x: torch.Tensor, cfg: AugmentConfig, g: torch.Generator, n: int, offset: int) -> torch.Tensor:
    sl = slice(offset, offset + x.shape[0])
    apply = (torch.rand(n, generator=g) < cfg.affine_p)[sl]
    angle = _uniform(n, -cfg.degrees, cfg.degrees, g)[sl] * math.pi / 180
    tx = _uniform(n, -cfg.translate, cfg.translate, g)[sl] * 2  # grid units span [-1, 1]
    ty = _uniform(n, -cfg.translate, cfg.translate, g)[sl] * 2
    angle, tx, ty = angle * apply, tx * apply, ty * apply  # identity where not applied
    cos, sin = torch.cos(angle), torch.sin(angle)
    theta = torch.stack([torch.stack([cos, -sin, tx], 1), torch.stack([sin, cos, ty], 1)], 1).to(x)
    grid = F.affine_grid(theta, list(x.shape), align_corners=False)
    return F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


def random_shift(x: torch.Tensor, cfg: AugmentConfig, g: torch.Generator, n: int, offset: int) -> torch.Tensor:
    """Integer translations of up to shift_pixels (DrQ's pad-and-crop): a copy per image
    instead of a bilinear resampling, ~10x cheaper than random_affine on CPU."""
    sl = slice(offset, offset + x.shape[0])
    p = cfg.crop_pixels if cfg.geometry == "crop" else cfg.shift_pixels
    dy = torch.randint(0, 2 * p + 1, (n,), generator=g)[sl]
    dx = torch.randint(0, 2 * p + 1, (n,), generator=g)[sl]
    h, w = x.shape[-2:]
    padded = F.pad(x, (p, p, p, p), mode="replicate")
    return torch.stack([padded[i, :, dy[i]: dy[i] + h, dx[i]: dx[i] + w] for i in range(x.shape[0])])


def random_erase(x: torch.Tensor, cfg: AugmentConfig, g: torch.Generator, n: int, offset: int) -> torch.Tensor:
    sl = slice(offset, offset + x.shape[0])
    _, _, h, w = x.shape
    apply = (torch.rand(n, generator=g) < cfg.erase_p)[sl]
    area = _uniform(n, *cfg.erase_scale, g)[sl] * h * w
    log_r = _uniform(n, math.log(cfg.erase_ratio[0]), math.log(cfg.erase_ratio[1]), g)[sl]
    ratio = torch.exp(log_r)
    eh = torch.sqrt(area * ratio).clamp(1, h)
    ew = torch.sqrt(area / ratio).clamp(1, w)
    top = torch.rand(n, generator=g)[sl] * (h - eh)
    left = torch.rand(n, generator=g)[sl] * (w - ew)
    rows = torch.arange(h).view(1, h, 1)
    cols = torch.arange(w).view(1, 1, w)
    box = ((rows >= top.view(-1, 1, 1)) & (rows < (top + eh).view(-1, 1, 1))
           & (cols >= left.view(-1, 1, 1)) & (cols < (left + ew).view(-1, 1, 1)))
    rows_hit = apply.nonzero().flatten()
    if len(rows_hit) == 0:
        return x
    x = x.clone()  # only the erased images are touched (p 0.1): the rest are copied once
    x[rows_hit] = x[rows_hit].masked_fill(box[rows_hit].unsqueeze(1), 0.0)
    return x


def augment(images: torch.Tensor, cfg: AugmentConfig, g: torch.Generator,
            global_batch: int | None = None, offset: int = 0) -> torch.Tensor:
    """images: float (B, T, V, 3, H, W) in [0, 1] -> same shape, augmented.

    `global_batch` / `offset`: this rank holds samples [offset, offset + B) of a global
    batch of `global_batch` samples (default: the whole batch is here).
    """
    b, t, v, c, h, w = images.shape
    n = (global_batch or b) * v
    x = images.permute(0, 2, 1, 3, 4, 5).reshape(b * v * t, c, h, w)  # rows (B, V, T)
    rows_offset = offset * v
    # colour: one parameter row per (sample, view), repeated over its T images
    x = color_jitter(x, cfg, g, n, rows_offset, repeat=t)
    # geometry: fold time into channels so every step gets the same warp and erase box
    flat = x.reshape(b * v, t * c, h, w)
    if cfg.geometry != "none":
        flat = (random_shift if cfg.geometry in ("shift", "crop") else random_affine)(flat, cfg, g, n, rows_offset)
    flat = random_erase(flat, cfg, g, n, rows_offset)
    return flat.reshape(b, v, t, c, h, w).permute(0, 2, 1, 3, 4, 5).contiguous()
