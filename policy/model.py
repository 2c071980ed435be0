"""The TAIL base policy (paper, appendix A), plain and linear.

  instruction ─► CLIP text tower ─► task embedding (B, E) ─┐ (cacheable per instruction)
  2 views ─► CLIP ViT (shared) ─► (B, 2, E) ─┐             ▼
  9-D state ─► state MLP ─► (B, S) ──────────┴─► FiLM fusion ─► input proj ─► one token per step
  last 8 step tokens ─► GPT-2 decoder ─► GMM head ─► 7-D action (mean of the most likely mode)

Every entry point takes `adapter` (adapters.AdapterWeights or None); the fusion module and
the policy head read their parameters from it when the adapter carries its own copies.
"""
from __future__ import annotations

import copy
import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from policy.blocks import Block, bmm_linear
from policy.config import PolicyConfig
from policy.gmm import GMMParams, gmm_mode_l1, gmm_mode_mean, gmm_nll
from policy.kinematics import FK_FEATURES, FK_POSITION_FEATURES, panda_fk_features
from policy.tokenizer import CLIPTokenizer
from policy.training_heads import FutureHead, WaypointHead, masked_l1

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)


def fold_pixel_normalisation(weight: torch.Tensor, bias: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """A linear map over pixel patches (out, 3, kh, kw) that reads raw 0-255 pixels: /255 and
    CLIP's per-channel normalisation folded into its weight and bias (in float32), the same
    map up to float rounding wherever no padding is involved."""
    w = weight.detach().float()
    mean, std = torch.tensor(CLIP_MEAN).view(1, 3, 1, 1), torch.tensor(CLIP_STD).view(1, 3, 1, 1)
    b = bias.detach().float() if bias is not None else torch.zeros(w.shape[0])
    return w / (255.0 * std), b - (w * (mean / std)).sum(dim=(1, 2, 3))


class ConvStem(nn.Module):
    """A small convolutional stem (the `small` preset's tokeniser in place of CLIP's single
    patch convolution): a stride-4 patchify convolution, then stride-2 3x3 convolutions
    until the grid's stride is `patch_size`; GELU between. (N, 3, H, W) -> (N, P, width)."""

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        w, n_down = cfg.vision_width, int(math.log2(cfg.patch_size // 4))
        widths = [max(8, w // 2 ** (n_down + 1 - i)) for i in range(n_down + 1)] + [w]  # e.g. 32, 64, 128
        self.convs = nn.ModuleList([nn.Conv2d(3, widths[0], 4, 4)] + [
            nn.Conv2d(a, b, 3, 2, padding=1) for a, b in zip(widths[:-1], widths[1:])][:n_down])
        if widths[n_down] != w:
            self.convs.append(nn.Conv2d(widths[n_down], w, 1))

        self.fine_width = widths[1]  # channels of the stride-8 map (after the second convolution)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """-> tokens (N, P, width) and the stride-8 feature map (N, fine_width, H/8, W/8)."""
        fine = None
        for i, conv in enumerate(self.convs):
            x = conv(F.gelu(x) if i else x)
            if i == 1:
                fine = x
        return x.flatten(2).transpose(1, 2), fine

    def for_raw_pixels(self) -> "ConvStem":
        """A copy that takes raw 0-255 pixels: /255 and CLIP's per-channel normalisation folded
        into the first convolution's weight and bias (exact up to float rounding: that
        convolution has no padding). tail-serve's engine uses it to skip three elementwise
        passes over every frame (~0.5 ms of a small-preset step)."""
        stem = copy.deepcopy(self)
        first = stem.convs[0]
        w, b = fold_pixel_normalisation(first.weight, first.bias)
        first.weight.data, first.bias.data = w.to(first.weight.dtype), b.to(first.bias.dtype)
        return stem


class VisionTower(nn.Module):
    """CLIP ViT: patches + class token, pre-LN, blocks, post-LN on the class token, projection.

    With `vision_stem="conv"` a ConvStem makes the patch tokens; with `vision_pool=
    "cls+keypoints"` the projection also reads spatial-softmax keypoints over the tokens
    (per keypoint channel, the softmax-weighted mean grid position, as robomimic's
    SpatialSoftmax), which keep where things are in the view."""

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        w = cfg.vision_width
        self.cfg = cfg
        if cfg.vision_stem == "conv":
            self.stem = ConvStem(cfg)
        else:
            self.patch_embedding = nn.Conv2d(3, w, cfg.patch_size, cfg.patch_size, bias=False)
        self.class_embedding = nn.Parameter(torch.randn(w) * w ** -0.5)
        self.position_embedding = nn.Parameter(torch.randn(cfg.n_patches + 1, w) * 0.02)
        self.pre_layrnorm = nn.LayerNorm(w, eps=1e-5)
        self.layers = nn.ModuleList(Block(w, cfg.vision_heads, 4 * w, "quick_gelu", 0.0, f"vision.{i}")
                                    for i in range(cfg.vision_layers))
        self.post_layernorm = nn.LayerNorm(w, eps=1e-5)
        pooled = w
        if cfg.vision_pool == "tokens":  # every token, in grid order: where things are stays in the layout
            pooled = w * (cfg.n_patches + 1)
        if cfg.vision_pool == "cls+keypoints":
            side = cfg.image_size // cfg.patch_size
            if cfg.keypoint_source == "stem":
                self.keypoint_logits = nn.Conv2d(self.stem.fine_width, cfg.keypoints, 3, padding=1)
                with torch.no_grad():  # sharp from the start: a random conv's logits are nearly flat, which put
                    # every keypoint at the view's centre (std 0.0006 across a demo's frames); x10, 0.006-0.08
                    self.keypoint_logits.weight.mul_(10.0)
                    self.keypoint_logits.bias.mul_(10.0)
                side = cfg.image_size // 8
            else:
                self.keypoint_logits = nn.Linear(w, cfg.keypoints)
            ys, xs = torch.meshgrid(torch.linspace(-1, 1, side), torch.linspace(-1, 1, side), indexing="ij")
            self.register_buffer("grid", torch.stack([xs.flatten(), ys.flatten()], -1), persistent=False)  # (P, 2)
            pooled += 2 * cfg.keypoints
        self.visual_projection = nn.Linear(pooled, cfg.embed_dim, bias=False)
        if cfg.vision_stem == "conv":
            # a tower trained from scratch starts silent: at initialisation its output barely varies
            # from frame to frame (std 0.0004 against a mean of 0.57) and that constant swamped
            # the step token, so nothing was learned; zero, it grows along what predicts actions
            nn.init.zeros_(self.visual_projection.weight)
            if cfg.keypoint_source == "stem":  # keypoints are centred coordinates, not a constant: read them
                # from the start, or their conv gets no gradient and the policy learns without looking
                nn.init.normal_(self.visual_projection.weight[:, w:], std=(2 * cfg.keypoints) ** -0.5)
        per_patch = lambda v: torch.tensor(v).repeat_interleave(cfg.patch_size ** 2)  # noqa: E731
        self.register_buffer("patch_mean", per_patch(CLIP_MEAN), persistent=False)  # (3 p p,), _patches order
        self.register_buffer("patch_std", per_patch(CLIP_STD), persistent=False)
        self.register_buffer("pixel_mean", torch.tensor(CLIP_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("pixel_std", torch.tensor(CLIP_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, pixels: torch.Tensor, adapter=None, normalise: bool = True) -> torch.Tensor:
        """pixels (N, 3, H, W) in [0, 1], any memory layout -> (N, embed_dim)."""
        return self.forward_embedded(*self.embed(pixels, normalise), adapter=adapter)

    def embed(self, pixels: torch.Tensor, normalise: bool = True,
              stem: ConvStem | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """pixels (N, 3, H, W) in [0, 1], any memory layout -> patch tokens (N, P, width), before
        the class token, and with `keypoint_source="stem"` the keypoints (N, K, 2) found on the
        stem's finer map. `stem`: one to run in place of self.stem (ConvStem.for_raw_pixels,
        with raw 0-255 pixels and normalise=False)."""
        if self.cfg.vision_stem == "conv":
            x = (pixels - self.pixel_mean) / self.pixel_std if normalise else pixels
            # channels-last frames (a permuted (N, H, W, 3) batch) go in as they are: the
            # convolution reads that layout directly, faster than after a copy to (N, 3, H, W)
            tokens, fine = (stem or self.stem)(x.to(self.class_embedding.dtype))
            if self.cfg.vision_pool == "cls+keypoints" and self.cfg.keypoint_source == "stem":
                return tokens, self._keypoints(self.keypoint_logits(F.gelu(fine)).flatten(2).transpose(1, 2))
            return tokens, None
        x = self._patches(pixels)  # (N, P, 3 p p)
        if normalise:  # CLIP's per-channel normalisation, applied to each patch element: the same numbers
            x = (x - self.patch_mean) / self.patch_std
        w = self.patch_embedding.weight  # (width, 3, p, p), kept in Conv2d layout for CLIP weights
        return x.to(w.dtype) @ w.view(w.shape[0], -1).t(), None

    def _keypoints(self, logits: torch.Tensor) -> torch.Tensor:
        """(N, P, K) logits over the grid -> (N, K, 2): each keypoint's softmax-weighted mean position."""
        attn = torch.softmax(logits.float(), dim=1)
        return (attn.transpose(1, 2) @ self.grid.float()).to(logits.dtype)  # in [-1, 1]; float32 in bf16 models too

    def forward_embedded(self, x: torch.Tensor, points: torch.Tensor | None = None, adapter=None) -> torch.Tensor:
        """Patch embeddings (N, P, w), before the class token and positions, and the stem's
        keypoints where it makes them (`embed`) -> (N, embed_dim)."""
        cls = self.class_embedding.expand(x.shape[0], 1, -1)
        x = self.pre_layrnorm(torch.cat([cls, x], dim=1) + self.position_embedding)
        last = len(self.layers) - 1
        cls_only = self.cfg.vision_pool == "cls"
        for i, block in enumerate(self.layers):
            # when only the class token is read, the last block computes its output alone
            x = block(x, causal=False, adapter=adapter, queries=1 if cls_only and i == last else None)
        x = self.post_layernorm(x)
        if cls_only:
            return self.visual_projection(x[:, 0])
        if self.cfg.vision_pool == "tokens":
            return self.visual_projection(x.flatten(1))
        if points is None:  # keypoints over the transformer's output tokens
            points = self._keypoints(self.keypoint_logits(x[:, 1:]))
        return self.visual_projection(torch.cat([x[:, 0], points.flatten(1)], dim=-1))

    def _patches(self, x: torch.Tensor) -> torch.Tensor:
        """(N, 3, H, W) -> (N, P, 3 p p) non-overlapping patches in (channel, row, column) order,
        so the stride-p, kernel-p patch convolution is one matmul (mkldnn's conv and its
        backward are ~10x slower than a matmul for kernels this large on CPU). One copy,
        whatever the input's strides; normalising after it runs on contiguous memory (a
        channels-last batch normalised as (N, 3, H, W) costs more than the encoder here)."""
        N, C, H, W = x.shape
        p = self.patch_embedding.weight.shape[-1]
        return x.reshape(N, C, H // p, p, W // p, p).permute(0, 2, 4, 1, 3, 5).reshape(N, (H // p) * (W // p), C * p * p)


class TextTower(nn.Module):
    """CLIP text transformer: causal blocks, final LN, pooled at the end token, projection."""

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        w = cfg.text_width
        self.token_embedding = nn.Embedding(cfg.vocab_size, w)
        self.position_embedding = nn.Parameter(torch.randn(cfg.text_context, w) * 0.01)
        self.layers = nn.ModuleList(Block(w, cfg.text_heads, 4 * w, "quick_gelu", 0.0, f"text.{i}")
                                    for i in range(cfg.text_layers))
        self.final_layer_norm = nn.LayerNorm(w, eps=1e-5)
        self.text_projection = nn.Linear(w, cfg.embed_dim, bias=False)
        nn.init.normal_(self.token_embedding.weight, std=0.02)

    def forward(self, ids: torch.Tensor, adapter=None) -> torch.Tensor:
        """ids (B, L) -> (B, embed_dim)."""
        end = ids.argmax(dim=-1)          # (B,) the end token: the largest id
        # Causal attention: the padding after the last end token reaches nothing that is pooled,
        # so it is cut (an instruction is ~10 of the 77 positions: a cold adapter's first request
        # and every training batch encode its instruction through this tower).
        if ids.shape[0]:
            ids = ids[:, : int(end.max()) + 1]
        L = ids.shape[1]
        x = self.token_embedding(ids) + self.position_embedding[:L]
        for block in self.layers:
            x = block(x, causal=True, adapter=adapter)
        x = self.final_layer_norm(x)
        pooled = x[torch.arange(ids.shape[0], device=ids.device), end]
        return self.text_projection(pooled)


class StateEncoder(nn.Module):
    """MLP on the 9-D state (joints 7 + gripper 2); with `state_fk`, on the state and the
    flange pose (or, without `fk_rotation`, position) the joints imply (policy/kinematics.py);
    with `state_inputs="gripper"`, on the two finger positions alone. Standardised (with
    `state_fk` or the gripper alone) by per-feature statistics of the pretraining data (buffers
    of the base: `set_statistics`): within an episode the joints move by a few hundredths of a
    radian, and unscaled those differences were too small next to the features' means."""

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        self.fk, self.fk_rotation, self.noise = cfg.state_fk, cfg.fk_rotation, cfg.state_noise
        self.dropout = cfg.state_dropout
        self.gripper_only = cfg.state_inputs == "gripper"
        if self.gripper_only:
            width = 2
        else:
            width = cfg.state_dim + ((FK_FEATURES if cfg.fk_rotation else FK_POSITION_FEATURES) if cfg.state_fk else 0)
        self.standardised = cfg.state_fk or self.gripper_only
        if self.standardised:
            self.register_buffer("input_mean", torch.zeros(width))
            self.register_buffer("input_std", torch.ones(width))
        self.fc1 = nn.Linear(width, cfg.state_width)
        self.fc2 = nn.Linear(cfg.state_width, cfg.state_width)

    def features(self, state: torch.Tensor) -> torch.Tensor:
        """(..., 9) -> (..., width) before standardisation."""
        if self.gripper_only:
            return state[..., 7:9]
        if not self.fk:
            return state
        return torch.cat([state, panda_fk_features(state[..., :7], self.fk_rotation)], dim=-1)

    @torch.no_grad()
    def set_statistics(self, states: torch.Tensor) -> None:
        """Standardise with the mean and std of these states (N, 9), e.g. every training step."""
        f = self.features(states.float())
        self.input_mean.copy_(f.mean(0))
        self.input_std.copy_(f.std(0).clamp_min(1e-3))

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        x = self.features(state)
        if self.standardised:
            x = (x - self.input_mean.to(x.dtype)) / self.input_std.to(x.dtype)
        if self.training and self.noise > 0:  # the images, not the state's history, must say where things are
            x = x + self.noise * torch.randn_like(x)
        if self.training and self.dropout > 0 and x.dim() == 3:  # (B, T, width): one draw per item's window
            # standardised, 0 is the training data's mean state
            x = x * (torch.rand(x.shape[0], 1, 1, device=x.device) >= self.dropout).to(x.dtype)
        return self.fc2(F.relu(self.fc1(x)))


def _params(module: nn.Module, adapter, name: str) -> tuple[dict, bool]:
    own = adapter.module(name) if adapter is not None else None
    if own is None:
        return dict(module.named_parameters()), False
    return own, adapter.batched


class FiLMFusion(nn.Module):
    """FiLM: an MLP on the task embedding gives (gamma, beta) for the image and state features."""

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        dims = [cfg.embed_dim] + [cfg.film_hidden] * (cfg.film_layers - 1) + [2 * cfg.step_feature_dim]
        self.film = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims, dims[1:]))
        self.norm = nn.LayerNorm(cfg.step_feature_dim)
        nn.init.zeros_(self.film[-1].weight)  # start as plain normalisation: gamma = 1, beta = 0
        nn.init.zeros_(self.film[-1].bias)

    def forward(self, feats: torch.Tensor, task: torch.Tensor, adapter=None) -> torch.Tensor:
        """feats (B, N, F), task (B, E) -> (B, N, F)."""
        p, per_sample = _params(self, adapter, "fusion")
        h = task[:, None, :]
        n = len(self.film)
        for i in range(n):
            h = bmm_linear(h, p[f"film.{i}.weight"], p[f"film.{i}.bias"])
            h = F.relu(h) if i < n - 1 else h
        gamma, beta = h.chunk(2, dim=-1)  # (B, 1, F) each
        w, b = p["norm.weight"], p["norm.bias"]
        if per_sample:
            w, b = w[:, None, :], b[:, None, :]
        x = F.layer_norm(feats, feats.shape[-1:]) * w + b
        return x * (1 + gamma) + beta


class GMMHead(nn.Module):
    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        self.cfg = cfg
        dims = [cfg.n_embd] + [cfg.head_hidden] * cfg.head_layers
        self.mlp = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims, dims[1:]))
        K, A = cfg.gmm_modes, cfg.action_dim
        self.out = nn.Linear(cfg.head_hidden, K * A * 2 + K)

    def forward(self, h: torch.Tensor, adapter=None) -> GMMParams:
        """h (B, T, n_embd) -> GMM parameters per step."""
        p, _ = _params(self, adapter, "head")
        for i in range(len(self.mlp)):
            h = F.relu(bmm_linear(h, p[f"mlp.{i}.weight"], p[f"mlp.{i}.bias"]))
        o = bmm_linear(h, p["out.weight"], p["out.bias"]).float()
        K, A = self.cfg.gmm_modes, self.cfg.action_dim
        B, T = o.shape[:2]
        means = torch.tanh(o[..., : K * A]).view(B, T, K, A)
        scales = F.softplus(o[..., K * A: 2 * K * A]).view(B, T, K, A) + self.cfg.min_std
        return GMMParams(means, scales, o[..., 2 * K * A:])


class Decoder(nn.Module):
    """GPT-2: input projection of the fused step features (in place of token embeddings), wpe, blocks, ln_f."""

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        self.wte = nn.Linear(cfg.step_feature_dim, cfg.n_embd)
        self.wpe = nn.Parameter(torch.randn(cfg.context, cfg.n_embd) * 0.01)
        self.drop = nn.Dropout(cfg.dropout)
        self.h = nn.ModuleList(Block(cfg.n_embd, cfg.n_head, 4 * cfg.n_embd, "gelu_new", cfg.dropout, f"decoder.{i}")
                               for i in range(cfg.n_layer))
        self.ln_f = nn.LayerNorm(cfg.n_embd, eps=1e-5)

    def forward(self, tokens: torch.Tensor, adapter=None, embedded: bool = False) -> torch.Tensor:
        """tokens (B, T, n_embd) already projected by `wte` -> hidden (B, T, n_embd)."""
        T = tokens.shape[1]
        x = self.drop(tokens + self.wpe[:T])
        for block in self.h:
            x = block(x, causal=True, adapter=adapter)
        return self.ln_f(x)


class TAILPolicy(nn.Module):
    def __init__(self, cfg: PolicyConfig, tokenizer: CLIPTokenizer | None = None):
        super().__init__()
        self.cfg = cfg
        self.tokenizer = tokenizer or CLIPTokenizer.byte_level(cfg.text_context)
        self.vision = VisionTower(cfg)
        self.text = TextTower(cfg)
        self.state_encoder = StateEncoder(cfg)
        self.fusion = FiLMFusion(cfg)
        self.decoder = Decoder(cfg)
        self.head = GMMHead(cfg)
        self.future = FutureHead(cfg) if cfg.future_steps else None
        self.waypoints = WaypointHead(cfg) if cfg.waypoint_weight else None
        if cfg.task_standardise:
            self.register_buffer("task_mean", torch.zeros(cfg.embed_dim))
            self.register_buffer("task_scale", torch.ones(1))

    @torch.no_grad()
    def set_task_statistics(self, instructions: list[str]) -> None:
        """Centre and scale task embeddings by these (pretraining) instructions: their mean
        embedding, and one scale for all dimensions (the RMS distance to it), since a
        per-dimension std over a handful of instructions would blow up the directions in
        which they happen not to differ."""
        emb = self.text(self.tokenize(sorted(set(instructions))).to(self.task_mean.device)).float()
        self.task_mean.copy_(emb.mean(0))
        self.task_scale.copy_((emb - emb.mean(0)).pow(2).sum(-1).mean().sqrt().clamp_min(1e-6))

    def tokenize(self, instructions: list[str]) -> torch.Tensor:
        return self.tokenizer(instructions)

    def encode_task(self, token_ids: torch.Tensor, adapter=None) -> torch.Tensor:
        """(B, L) ids -> (B, embed_dim); a function of the instruction (and adapter) only."""
        emb = self.text(token_ids, adapter)
        if self.cfg.task_standardise:
            emb = (emb - self.task_mean.to(emb.dtype)) / self.task_scale.to(emb.dtype)
        return emb

    def encode_step(self, images: torch.Tensor, state: torch.Tensor, task: torch.Tensor, adapter=None) -> torch.Tensor:
        """images (B, V, 3, H, W) in [0, 1], state (B, 9), task (B, E) -> one step token (B, n_embd)."""
        return self.encode_steps(images[:, None], state[:, None], task, adapter)[:, 0]

    def encode_steps(self, images: torch.Tensor, state: torch.Tensor, task: torch.Tensor, adapter=None,
                     with_images: bool = False):
        """images (B, T, V, 3, H, W), state (B, T, 9), task (B, E) -> step tokens (B, T, n_embd)
        (and with `with_images`, the views' image features (B, T, V * E) they were fused from)."""
        B, T, V = images.shape[:3]
        vision_adapter = adapter.with_group(T * V) if adapter is not None else None
        img = self.vision(images.reshape(B * T * V, *images.shape[3:]), vision_adapter)  # (B*T*V, E)
        img = img.view(B, T, V * img.shape[-1])
        feats = torch.cat([img, self.state_encoder(state.to(img.dtype))], dim=-1)  # (B, T, F)
        tokens = self.decoder.wte(self.fusion(feats, task.to(img.dtype), adapter))
        return (tokens, img) if with_images else tokens

    def decode(self, tokens: torch.Tensor, adapter=None, future: bool = False):
        """tokens (B, T, n_embd), T <= context -> GMM parameters for every step (and with
        `future`, the FutureHead's (B, T, future_steps, A) beside them)."""
        hidden = self.decoder(tokens, adapter)
        dist = self.head(hidden, adapter)
        return (dist, self.future(hidden)) if future else dist

    def forward(self, batch: dict, adapter=None, future: bool = False, waypoints: bool = False):
        """The GMM for every target of the batch; with `future` / `waypoints` also the training-only
        heads' outputs: (dist, future (B, L, k, A) or None, waypoints (B, F, 2, 3) or None)."""
        dist, fut, img, task = self._forward(batch, adapter, future)
        if not (future or waypoints):
            return dist
        return dist, fut, (self.waypoints(img, task[:, None]) if waypoints else None)

    def _forward(self, batch: dict, adapter, future: bool):
        ids = batch["token_ids"]
        if adapter is None or not adapter.batched:
            # a training batch holds a few instructions many times: encode each once
            # (the text tower is ~1/3 of a small-preset step otherwise)
            unique, inverse = torch.unique(ids, dim=0, return_inverse=True)
            task = self.encode_task(unique, adapter)[inverse]
        else:
            task = self.encode_task(ids, adapter)
        tokens, img = self.encode_steps(batch["images"], batch["state"], task, adapter, with_images=True)  # (B, F, .)
        if "window_index" not in batch:
            out = self.decode(tokens, adapter, future)
        else:
            out = self.decode_windows(tokens, batch["window_index"], batch["window_last"], adapter, future)
        dist, fut = out if future else (out, None)
        return dist, fut, img, task

    def decode_windows(self, tokens: torch.Tensor, index: torch.Tensor, last: torch.Tensor, adapter=None,
                       future: bool = False):
        """Segments: each frame encoded once, then every target step decoded over exactly the
        context window tail-serve would hold at that step.

        tokens (B, F, D); index (B, L, context) frame positions of each target's window
        (oldest first, padded past its end); last (B, L) the target's place in its window
        -> GMM parameters (B, L, K, A), one per target step."""
        B, L, C = index.shape
        windows = tokens[torch.arange(B, device=tokens.device)[:, None, None], index]  # (B, L, C, D)
        hidden = self.decoder(windows.flatten(0, 1), adapter)                         # (B*L, C, D)
        read = hidden[torch.arange(B * L, device=tokens.device), last.flatten()]      # (B*L, D)
        dist = GMMParams(*(t.view(B, L, *t.shape[2:]) for t in self.head(read[:, None], adapter)))
        return (dist, self.future(read).unflatten(0, (B, L))) if future else dist  # (B, L, future_steps, A)

    @staticmethod
    def act_from(dist: GMMParams) -> torch.Tensor:
        """(B, 7): the mean of the most probable mode at the last step (deterministic)."""
        return gmm_mode_mean(dist)[:, -1]

    def objective(self, batch: dict, adapter=None) -> tuple[torch.Tensor, GMMParams]:
        """The training loss of a batch (`loss`, plus each training-only head's weighted L1 error
        where the batch carries its targets) and the action distribution."""
        future = self.future is not None and "future" in batch
        waypoints = self.waypoints is not None and "waypoints" in batch
        if not (future or waypoints):
            dist = self(batch, adapter)
            return self.loss(dist, batch["actions"], batch["mask"]), dist
        dist, fut, way = self(batch, adapter, future=future, waypoints=waypoints)
        loss = self.loss(dist, batch["actions"], batch["mask"])
        if future:
            loss = loss + self.cfg.future_weight * masked_l1(fut, batch["future"], batch["future_mask"])
        if waypoints:
            loss = loss + self.cfg.waypoint_weight * masked_l1(way, batch["waypoints"], batch["waypoint_mask"])
        return loss, dist

    def loss(self, dist: GMMParams, actions: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """The GMM's NLL (the paper's loss), plus `aux_l1` times the acted mode's L1 error."""
        nll = gmm_nll(dist, actions, mask)
        return nll + self.cfg.aux_l1 * gmm_mode_l1(dist, actions, mask) if self.cfg.aux_l1 else nll

