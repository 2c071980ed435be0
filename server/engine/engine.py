"""Model calls for one batch of act requests: task embeddings, step tokens, decode, action.

A batch may mix adapters (and kinds): the per-row adapter weights are views of one
`AdapterPool` of the recently used versions (adapters.pool), so each of the three stages
is one forward pass whatever the mix. A batch with a single adapter uses that adapter's
weights directly, with its LoRA merged into the base's q/k/v while it fits `merge_mb`.
Those forms, and the pool's upkeep, are server.engine.adapter_forms (`Engine.forms`, one object the
engine holds and asks through its public methods).

Windows of different lengths (a session's first steps have fewer than 8 tokens) are
right-padded: the decoder is causal, so a step's output never sees the padding, and each
row's action is read at its own last real step.

Between the stages of a batch (the patch embedding, the vision blocks, the decoder) the
engine calls `between_stages()` when set: tail-serve's loop takes in the requests that
arrived meanwhile there, so a request for an adapter that is not resident has its load
started within a stage (at most ~6 ms of a small-preset batch of 4 here), not a batch, of
its arrival (server.scheduling.batcher).

A batch of one session past its first steps (a robot alone on its adapter) runs, once
adapters of its layout have served a few such steps, as a traced graph of the same calls
(server.engine.step_graph): most of a small-preset step is Python between operator calls.

The benchmark's baseline, one request at a time with its adapter's tensors copied into one
slot first, is server.engine.naive.
"""
from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

from adapters.base import kinds_of_style
from server.engine.adapter_forms import AdapterForms
from server.wire.sessions import Frame, TaskCache, TokenKey
from server.store.entries import AdapterEntry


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


class Engine:
    def __init__(self, model, dtype: torch.dtype = torch.float32, task_cache: TaskCache | None = None,
                 stack_cache_size: int = 16, pool_capacity: int = 64, pool_mb: float = 2048.0,
                 merge_mb: float = 256.0, background_builds: bool = True, step_graphs: int = 4,
                 residency=None):
        """pool_capacity, pool_mb: at most that many adapter versions, and about that many MiB
        of their tensors (padding to the widest rank aside), stacked in the mixed-batch pool;
        the least recently used leave it first (an engine without a residency: given one,
        its --max-adapters and --max-adapter-mb are the pool's caps).
        merge_mb: memory for adapters whose LoRA is merged into the base's q/k/v weights
        (single-adapter batches, e.g. one client: one matmul per projection instead of
        three); the most recently used versions that fit (at most MAX_MERGED) are kept merged, the rest run the
        LoRA factors beside the base weights (same results within float rounding).
        background_builds: a pool rebuild (a version whose tensors the pool's layout lacks)
        runs on a thread of its own while such versions' rows run apart (server.engine.pool_build);
        False: in line, the batch waiting for it.
        step_graphs: traced graphs of the steady single-session step kept, one per adapter
        layout (server.engine.step_graph), 0: none.
        residency: the store's (server.store.residency): the pool's caps are then its caps
        (pool_capacity and pool_mb unused), pooled versions are held by the store as views of
        their slots, and what its LRU unloads leaves every cached form before the next batch.
        None: the store, if any, keeps its own copies."""
        from policy.blocks import Block
        from server.engine.step_graph import StepGraphs

        self.model = model.eval()
        self.forms = AdapterForms(model, stack_cache_size, pool_capacity, pool_mb, merge_mb, background_builds,
                                  residency)
        self.rows_apart = 0               # rows run apart while a pool build was due or in flight
        for module in model.modules():   # frozen base: blocks keep their weights in inference form
            if isinstance(module, Block):
                module.prepare_inference()
        self.dtype = dtype
        self.cfg = model.cfg
        self._fold_patch_embedding()
        self.task_cache = task_cache or TaskCache()
        self.reencoded_frames = 0
        self.graphs = StepGraphs(self.steady_step, capacity=step_graphs) if step_graphs > 0 else None
        self._layouts: OrderedDict[tuple, tuple] = OrderedDict()   # (id, version) -> its step graph layout
        self.between_stages: Callable[[], None] | None = None      # called on this thread between stages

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
        self.forms.forget(adapter_id, version)
        self.task_cache.drop_version(adapter_id, version)
        self._layouts.pop((adapter_id, version), None)

    def release(self, adapter_id: str, version: int) -> None:
        """The store unloaded this version: its cached forms go (server.engine.adapter_forms.release)."""
        self.forms.release(adapter_id, version)
        self._layouts.pop((adapter_id, version), None)

    def between_batches(self) -> None:
        """Versions the store's LRU unloaded (on the loader thread) leave every cached form
        here, on the serving loop's thread, which alone changes them; then a finished pool
        build lands."""
        unloaded = self.forms.unloaded
        while unloaded:
            self.release(*unloaded.popleft())
        self.forms.land_build()

    def graph_stats(self) -> dict:
        """What tail/health reports of the step graphs."""
        g = self.graphs
        if g is None:
            return {"step_graphs": 0, "graph_steps": 0, "graph_builds": 0, "graph_failures": 0, "graph_traces": 0}
        return {"step_graphs": len(g), "graph_steps": g.graph_steps, "graph_builds": g.builds,
                "graph_failures": g.failed, "graph_traces": g.traces, **({"graphs_off": g.off} if g.off else {})}

    # ---------------------------------------------------------------- stages
    def _fold_patch_embedding(self) -> None:
        """The vision tower's first step for raw frames (server.engine.patch_embedding): uint8 patches
        times one matrix into which the /255 and CLIP's per-channel normalisation are folded,
        so no elementwise pass over the pixels is left (those passes cost more than the rest
        of a small-preset step encoding); the same affine map as `VisionTower.forward` up to
        float rounding (~1e-6 relative). A convolutional stem has no single matrix to fold: its
        first convolution takes the fold instead (`ConvStem.for_raw_pixels`), on the frames as
        they arrive, channels last."""
        from policy.model import fold_pixel_normalisation
        from server.engine.patch_embedding import PatchEmbedding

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

    def _step_tokens(self, images: torch.Tensor, state: torch.Tensor, task: torch.Tensor, adapter,
                     pause: Callable[[], None] = lambda: None) -> torch.Tensor:
        """images (R, V, H, W, 3) uint8, state (R, 9), task (R, E) -> one step token per row
        (R, n_embd): `TAILPolicy.encode_step` from raw frames. pause(): between its stages."""
        m = self.model
        R, V = images.shape[:2]
        patches, points = self._patch_embed(images.view(R * V, *images.shape[2:]))  # (R*V, P, width), keypoints
        pause()
        vision_adapter = adapter.with_group(V) if adapter is not None else None
        img = m.vision.forward_embedded(patches, points, vision_adapter)            # (R*V, E)
        pause()
        feats = torch.cat([img.view(R, 1, V * img.shape[-1]), m.state_encoder(state.to(img.dtype))[:, None]], dim=-1)
        return m.decoder.wte(m.fusion(feats, task.to(img.dtype), adapter))[:, 0]

    def _actions(self, tokens: torch.Tensor, last: torch.Tensor, adapter) -> torch.Tensor:
        """tokens (B, T, D), last (B,) each row's last real step -> actions (B, 7) float32."""
        hidden = self.model.decoder(tokens, adapter)                                 # (B, T, D)
        # the head only where an action is read: each row's last real step (T = 1 per row)
        dist = self.model.head(hidden[torch.arange(tokens.shape[0]), last][:, None], adapter)
        return self.model.act_from(dist).float()

    def steady_step(self, images: torch.Tensor, state: torch.Tensor, task: torch.Tensor, kept: torch.Tensor,
                    adapter) -> tuple[torch.Tensor, torch.Tensor]:
        """Rows past their first `context` steps: images, state, task as `_step_tokens`, kept
        (B, context-1, D) -> (actions (B, 7), new tokens (B, D)). What a step graph traces."""
        new = self._step_tokens(images, state, task, adapter)
        tokens = torch.cat([kept, new[:, None]], dim=1)
        return self._actions(tokens, torch.full((tokens.shape[0],), tokens.shape[1] - 1), adapter), new

    def _by_graph(self, w: Work) -> Result | None:
        """A batch of one steady step, by the graph of its adapter's layout once built; None: run it eagerly."""
        from server.engine.step_graph import adapter_inputs, layout_of

        if w.kept_tokens is None or len(w.kept_tokens) != self.cfg.context - 1:
            return None
        key = (w.entry.adapter_id, w.entry.version)
        weights = None
        if w.entry.weights is not None:
            weights = self.forms.merged_form(key)   # the form every step after its first batch runs with
            if weights is None:
                return None
        layout = self._layouts.get(key)
        if layout is None:   # fixed from the first steady step on: its merged weights are all made by then
            layout = self._layouts[key] = layout_of(weights)
            while len(self._layouts) > 4 * self.forms.pool_capacity:
                self._layouts.popitem(last=False)
        try:
            tensors = adapter_inputs(weights, layout)
        except KeyError:
            return None

        def inputs() -> tuple:
            return (*_frame_tensors([w.frame]), self.task_embeddings([w]), torch.stack(w.kept_tokens)[None], tensors)

        graph = self.graphs.get(layout)
        if graph is None:
            self.graphs.note(layout, weights, inputs, self.forms.build_worker)
            return None
        actions, new = graph(*inputs())
        return Result(actions[0].numpy(), w.kept_tokens + [new[0]], w.kept_frames + [w.frame])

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
            embs = self.model.encode_task(ids, adapter=self.forms.adapter_for([w.entry for w in todo]))
            for w, emb in zip(todo, embs):
                self.task_cache.put(w.key, emb)
        return torch.stack([self.task_cache.get(w.key) if emb is None else emb for w, emb in zip(works, found)])

    def run(self, works: list[Work]) -> list[Result]:
        with torch.inference_mode():
            self.between_batches()
            if len(works) == 1 and self.graphs is not None:
                result = self._by_graph(works[0])
                if result is not None:
                    return [result]
            apart = self.forms.apart([w.entry for w in works])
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
        images, state = _frame_tensors(row_frames)
        pause = self.between_stages or (lambda: None)
        new_tokens = self._step_tokens(images, state, task[torch.tensor(owner)],
                                       self.forms.adapter_for([works[i].entry for i in owner]), pause)  # (R, D)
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
        actions = self._actions(tokens, torch.tensor(lengths) - 1, self.forms.adapter_for([w.entry for w in works])).numpy()
        return [Result(actions[i].copy(), windows[i], w.kept_frames + [w.frame]) for i, w in enumerate(works)]


def _frame_tensors(frames: list[Frame]) -> tuple[torch.Tensor, torch.Tensor]:
    """-> images (R, V, H, W, 3) uint8 and states (R, 9), one row per frame (copies, not views of the requests)."""
    return torch.from_numpy(np.stack([f.images for f in frames])), torch.from_numpy(np.stack([f.state for f in frames]))


def fused_qkv_sites(weights) -> set[str]:
    """Block sites whose q or v projection has a parallel-style adapter (LoRA, or any kind
    of that style): the sites whose fused q/k/v factors `qkv_lora` builds."""
    return {site.rsplit(".", 1)[0] for site, kinds in weights.sites.items()
            if site.endswith((".q", ".v")) and kinds_of_style(kinds, "parallel")}
