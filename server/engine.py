"""Model calls for one batch of act requests: task embeddings, step tokens, decode, action.

A batch may mix adapters (and kinds): the per-row adapter weights are views of one
`AdapterPool` of the recently used versions (adapters.pool), so each of the three stages
is one forward pass whatever the mix. A batch with a single adapter uses that adapter's
weights directly, with its LoRA merged into the base's q/k/v while it fits `merge_mb`.
Those forms, and the pool's upkeep, are server.adapter_forms (the Engine's base class).

Windows of different lengths (a session's first steps have fewer than 8 tokens) are
right-padded: the decoder is causal, so a step's output never sees the padding, and each
row's action is read at its own last real step.

The benchmark's baseline, one request at a time with its adapter's tensors copied into one
slot first, is server.naive.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from adapters.base import kinds_of_style
from server.adapter_forms import AdapterForms
from server.sessions import Frame, TaskCache, TokenKey
from server.entries import AdapterEntry


@dataclass
class Work:
    """One validated request, ready to compute."""
    entry: AdapterEntry          # the adapter version this request is served by, fixed now
    session_id: str
    step: int
    instruction: str
    frame: Frame                 # this step's observation
    kept_frames: list[Frame]     # the session's window before this step (at most context-1)
    kept_tokens: list | None     # their tokens, or None when they must be re-encoded

    @property
    def key(self) -> TokenKey:
        return (self.entry.adapter_id, self.entry.version, self.instruction)


@dataclass
class Result:
    action: np.ndarray           # float32 (7,)
    tokens: list                 # the decoded window's tokens (new one last)
    frames: list[Frame]          # the matching frames


class Engine(AdapterForms):
    def __init__(self, model, dtype: torch.dtype = torch.float32, task_cache: TaskCache | None = None,
                 stack_cache_size: int = 16, pool_capacity: int = 64, pool_mb: float = 2048.0,
                 merge_mb: float = 256.0, background_builds: bool = True):
        """pool_capacity, pool_mb: at most that many adapter versions, and about that many MiB
        of their tensors (padding to the widest rank aside), stacked in the mixed-batch pool;
        the least recently used leave it first (the store's own --max-adapters and
        --max-adapter-mb, so the pool never holds more than the store keeps resident).
        merge_mb: memory for adapters whose LoRA is merged into the base's q/k/v weights
        (single-adapter batches, e.g. one client: one matmul per projection instead of
        three); the most recently used versions that fit (at most MAX_MERGED) are kept merged, the rest run the
        LoRA factors beside the base weights (same results within float rounding).
        background_builds: a pool rebuild (a version whose tensors the pool's layout lacks)
        runs on a thread of its own while such versions' rows run apart (server.pool_build);
        False: in line, the batch waiting for it."""
        from policy.blocks import Block

        super().__init__(model.eval(), stack_cache_size, pool_capacity, pool_mb, merge_mb, background_builds)
        for module in model.modules():   # frozen base: blocks keep their weights in inference form
            if isinstance(module, Block):
                module.prepare_inference()
        self.dtype = dtype
        self.cfg = model.cfg
        self._fold_patch_embedding()
        self.task_cache = task_cache or TaskCache()
        self.reencoded_frames = 0

    # ---------------------------------------------------------------- adapters
    def prepare(self, entry: AdapterEntry) -> None:
        """Work for a version's first batches done ahead, on the adapter loader's thread
        before the version is published: its fused q/v LoRA factors, and the task embeddings
        of the instructions its metadata lists (its own tasks, what robots will send)."""
        weights = entry.weights
        if weights is None:
            return
        with torch.inference_mode():
            for site in fused_qkv_sites(weights):
                weights.qkv_lora(site)
            tasks = entry.meta.get("tasks") if isinstance(entry.meta.get("tasks"), list) else []
            instructions = sorted({t["instruction"] for t in tasks[:16]
                                   if isinstance(t, dict) and isinstance(t.get("instruction"), str)})
            if instructions:
                embs = self.model.encode_task(self.model.tokenize(instructions), adapter=weights)
                for instruction, emb in zip(instructions, embs):
                    self.task_cache.put((entry.adapter_id, entry.version, instruction), emb)

    def forget(self, adapter_id: str, version: int) -> None:
        """Drop every cached form of one adapter version (it was taken out of service)."""
        super().forget(adapter_id, version)
        self.task_cache.drop_version(adapter_id, version)

    # ---------------------------------------------------------------- stages
    def _fold_patch_embedding(self) -> None:
        """The vision tower's first step for raw frames (server.patch_embedding): uint8 patches
        times one matrix into which the /255 and CLIP's per-channel normalisation are folded,
        so no elementwise pass over the pixels is left (those passes cost more than the rest
        of a small-preset step encoding); the same affine map as `VisionTower.forward` up to
        float rounding (~1e-6 relative). A convolutional stem has no single matrix to fold: its
        first convolution takes the fold instead (`ConvStem.for_raw_pixels`), on the frames as
        they arrive, channels last."""
        from policy.model import fold_pixel_normalisation
        from server.patch_embedding import PatchEmbedding

        if self.cfg.vision_stem != "patch":
            vision, stem = self.model.vision, self.model.vision.stem.for_raw_pixels()
            self._patch_embed = lambda frames: vision.embed(  # noqa: E731  (N, H, W, 3) uint8 -> (N, P, w)
                frames.permute(0, 3, 1, 2).to(self.dtype), normalise=False, stem=stem)
            return

        conv = self.model.vision.patch_embedding                                  # weight (width, 3, p, p)
        w, b = fold_pixel_normalisation(conv.weight, conv.bias)
        patch_embedding = PatchEmbedding(w.permute(0, 2, 3, 1).reshape(w.shape[0], -1), b, w.shape[-1],
                                          self.cfg.image_size, self.dtype)
        self._patch_embed = lambda frames: (patch_embedding(frames), None)  # noqa: E731  no stem keypoints

    def _encode(self, frames: list[Frame], task: torch.Tensor, adapter) -> torch.Tensor:
        """One step token per frame (R, n_embd): `TAILPolicy.encode_step` from raw uint8 frames."""
        m = self.model
        images = torch.from_numpy(np.stack([f.images for f in frames]))       # (R, V, H, W, 3) uint8
        R, V = images.shape[:2]
        patches, points = self._patch_embed(images.view(R * V, *images.shape[2:]))  # (R*V, P, width), keypoints
        vision_adapter = adapter.with_group(V) if adapter is not None else None
        img = m.vision.forward_embedded(patches, points, vision_adapter)            # (R*V, E)
        state = torch.from_numpy(np.stack([f.state for f in frames])).to(img.dtype)     # (R, 9)
        feats = torch.cat([img.view(R, 1, V * img.shape[-1]), m.state_encoder(state)[:, None]], dim=-1)
        return m.decoder.wte(m.fusion(feats, task.to(img.dtype), adapter))[:, 0]

    def task_embeddings(self, works: list[Work]) -> torch.Tensor:
        """(B, E): cached per (adapter id, version, instruction); misses run in one forward."""
        found = [self.task_cache.get(w.key) for w in works]
        missing: dict[TokenKey, Work] = {}
        for w, emb in zip(works, found):
            if emb is None:
                missing.setdefault(w.key, w)
        if missing:
            todo = list(missing.values())
            ids = self.model.tokenize([w.instruction for w in todo])
            embs = self.model.encode_task(ids, adapter=self.adapter_for([w.entry for w in todo]))
            for w, emb in zip(todo, embs):
                self.task_cache.put(w.key, emb)
        return torch.stack([self.task_cache.get(w.key) if emb is None else emb for w, emb in zip(works, found)])

    def run(self, works: list[Work]) -> list[Result]:
        with torch.inference_mode():
            self._land_build()
            apart = self._apart(works)
            if not apart:
                return self._run(works)
            # rows the pool cannot take yet: one pass for the rest, one per such version
            key = lambda w: (w.entry.adapter_id, w.entry.version)  # noqa: E731
            groups = [[w for w in works if key(w) not in apart]] + [[w for w in works if key(w) == k] for k in sorted(apart)]
            self.rows_apart += sum(len(g) for g in groups[1:])
            results = {}
            for group in groups:
                if group:
                    results.update(zip(map(id, group), self._run(group)))
            return [results[id(w)] for w in works]

    def _run(self, works: list[Work]) -> list[Result]:
        task = self.task_embeddings(works)                                   # (B, E)
        # rows to encode: every re-encoded kept frame, then each request's new frame
        owner, row_frames = [], []
        for i, w in enumerate(works):
            frames = (w.kept_frames if w.kept_tokens is None else []) + [w.frame]
            owner += [i] * len(frames)
            row_frames += frames
        self.reencoded_frames += len(row_frames) - len(works)
        owner_t = torch.tensor(owner)
        new_tokens = self._encode(row_frames, task[owner_t], self.adapter_for([works[i].entry for i in owner]))  # (R, D)
        windows, row = [], 0
        for w in works:
            if w.kept_tokens is None:
                n = len(w.kept_frames) + 1
                windows.append(list(new_tokens[row:row + n]))
            else:
                n = 1
                windows.append(w.kept_tokens + [new_tokens[row]])
            row += n
        lengths = [len(win) for win in windows]
        tokens = new_tokens.new_zeros(len(works), max(lengths), new_tokens.shape[-1])     # (B, T, D)
        for i, win in enumerate(windows):
            tokens[i, : len(win)] = torch.stack(win)
        adapter = self.adapter_for([w.entry for w in works])
        hidden = self.model.decoder(tokens, adapter)                                 # (B, T, D)
        last = torch.tensor(lengths) - 1
        # the head only where an action is read: each row's last real step (T = 1 per row)
        dist = self.model.head(hidden[torch.arange(len(works)), last][:, None], adapter)
        actions = self.model.act_from(dist).float().numpy()                          # (B, 7)
        return [Result(actions[i].copy(), windows[i], w.kept_frames + [w.frame]) for i, w in enumerate(works)]


def fused_qkv_sites(weights) -> set[str]:
    """Block sites whose q or v projection has a parallel-style adapter (LoRA, or any kind
    of that style): the sites whose fused q/k/v factors `qkv_lora` builds."""
    return {site.rsplit(".", 1)[0] for site, kinds in weights.sites.items()
            if site.endswith((".q", ".v")) and kinds_of_style(kinds, "parallel")}
