"""Model calls for one batch of act requests: task embeddings, step tokens, decode, action.

A batch may mix adapters (and kinds): the per-row adapter weights are views of one
`AdapterPool` of the recently used versions (adapters.pool), so each of the three stages
is one forward pass whatever the mix. A batch with a single adapter uses that adapter's
weights directly, with its LoRA merged into the base's q/k/v while it fits `merge_mb`.

Windows of different lengths (a session's first steps have fewer than 8 tokens) are
right-padded: the decoder is causal, so a step's output never sees the padding, and each
row's action is read at its own last real step.

The benchmark's baseline, one request at a time with its adapter's tensors copied into one
slot first, is server.naive.
"""
from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
import torch

from adapters.base import kinds_of_style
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


class Engine:
    MAX_MERGED = 8      # merged forms kept (each a copy of every q/k/v weight it reaches)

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

        self.model = model.eval()
        for module in model.modules():   # frozen base: blocks keep their weights in inference form
            if isinstance(module, Block):
                module.prepare_inference()
        self.dtype = dtype
        self.cfg = model.cfg
        self._fold_patch_embedding()
        self.task_cache = task_cache or TaskCache()
        self._stacks: OrderedDict[tuple, object] = OrderedDict()   # row layout -> per-row pool view
        self._stack_cache_size = stack_cache_size
        self._pool = None
        self._pool_members: OrderedDict[tuple, object] = OrderedDict()  # (id, version) -> weights, LRU
        self._pool_capacity = pool_capacity
        self._pool_bytes = int(pool_mb * 2**20)
        self.pool_builds = 0
        self.pool_assigns = 0
        self.background_builds = background_builds
        self._build = None                # server.pool_build.PoolBuild in flight, or None
        self._build_worker = None         # the thread builds run on, started with the first
        self.rows_apart = 0               # rows run apart while a build was due or in flight
        qkv_bytes = sum(3 * m.self_attn.q_proj.weight.numel() * m.self_attn.q_proj.weight.element_size()
                        for m in model.modules() if isinstance(m, Block))
        # at most as many merged forms as resident adapters: they hold copies of q/k/v weights
        self._merge_capacity = min(self.MAX_MERGED, pool_capacity, int(merge_mb * 2**20 // max(1, qkv_bytes)))
        self._merged: OrderedDict[tuple, object] = OrderedDict()   # (id, version) -> merged view, LRU
        self._seen_single: OrderedDict[tuple, None] = OrderedDict()  # versions run alone once
        self.reencoded_frames = 0
        # the store's side of the pool (AdapterStore.adopt / .unload): a version placed in the
        # pool is held as views of its slot from then on, and one whose slot is reused stops
        # being resident, so resident tensors live once, in the pool
        self.adopt = lambda adapter_id, version, weights, weight_bytes: None
        self.unpool = lambda adapter_id, version: None

    # ---------------------------------------------------------------- adapters per row
    def adapter_for(self, entries: list[AdapterEntry]):
        """None (all base), one shared AdapterWeights, or a per-row view of the adapter pool.

        Mixed batches gather their rows from one pool of every recently used adapter version,
        stacked once (rebuilt only when a version it lacks arrives); the per-row views are
        cached by row layout, so a repeated mix costs nothing at all."""
        keys = [(e.adapter_id, e.version) for e in entries]
        if len(set(keys)) == 1:
            return self._single(keys[0], entries[0].weights)
        key = tuple(keys)
        rows = self._stacks.get(key)
        if rows is not None:
            self._stacks.move_to_end(key)
            return rows
        row_keys = [None if e.weights is None else k for e, k in zip(entries, keys)]
        pool = self._pool_for({k: e.weights for e, k in zip(entries, row_keys) if k is not None})
        rows = pool.rows(row_keys)
        self._stacks[key] = rows
        while len(self._stacks) > self._stack_cache_size:
            self._stacks.popitem(last=False)
        return rows

    def forget(self, adapter_id: str, version: int) -> None:
        """Drop every cached form of one adapter version (it was taken out of service)."""
        key = (adapter_id, version)
        self._merged.pop(key, None)
        if self._build is not None:
            self._build.released.add(key)
        if self._pool_members.pop(key, None) is not None or (self._pool is not None and key in self._pool):
            self._pool = None
            self._stacks.clear()
        self.task_cache.drop_version(adapter_id, version)

    def _single(self, key: tuple, weights):
        """Merged from a version's second single-adapter batch on: merging costs more than
        one step, so an adapter seen once (a cold first request, say) is not merged for it."""
        if weights is None or self._merge_capacity < 1:
            return weights
        view = self._merged.get(key)
        if view is None:
            if key not in self._seen_single:
                self._seen_single[key] = None
                while len(self._seen_single) > 4 * self._merge_capacity:
                    self._seen_single.popitem(last=False)
                return weights
            view = self._merged[key] = weights.merged_view()
            while len(self._merged) > self._merge_capacity:
                self._merged.popitem(last=False)
        else:
            self._merged.move_to_end(key)
        return view

    def cache_bytes(self) -> dict:
        """What the engine holds besides the base: the stacked pool (the resident adapters'
        tensors themselves, once pooled), the merged q/k/v forms."""
        pool = self._pool.nbytes() if self._pool is not None else 0
        merged = sum(hit[1].weight.numel() * hit[1].weight.element_size()
                     for view in list(self._merged.values()) for hit in (view._merged or {}).values()
                     if hit[1] is not None and hasattr(hit[1], "weight"))
        return {"pool_mb": round(pool / 2**20, 1), "merged_mb": round(merged / 2**20, 1)}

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

    def release(self, adapter_id: str, version: int) -> None:
        """The store unloaded this version: its pool slot and merged form are let go (the
        stacked pool's memory is fixed; nothing here keeps the version's own tensors alive)."""
        key = (adapter_id, version)
        self._merged.pop(key, None)
        if self._build is not None:
            self._build.released.add(key)
        if self._pool_members.pop(key, None) is not None and self._pool is not None:
            self._pool.release(key)

    def _pool_for(self, needed: dict):
        """The pool, holding `needed` ((id, version) -> weights): a member it lacks takes a
        free slot or the least recently used member's (adapters.pool: about a millisecond);
        the pool is built anew (all members stacked) only when its layout cannot hold it.
        Every needed version ends up held by the store as views of its slot (`adopt`)."""
        from adapters.pool import AdapterPool

        for k in needed:
            if k not in self._pool_members:   # a member already has its weights (views of its slot)
                self._pool_members[k] = needed[k]
            self._pool_members.move_to_end(k)
        pool = self._pool
        if pool is not None and all(k in pool for k in needed):
            self._adopt(pool, needed)
            return pool
        if pool is not None and self._assign(pool, needed):
            self._stacks.clear()          # cached views may have gathered a reassigned slot
            self._adopt(pool, needed)
            return pool
        members, free_slots, layout = self._plan(self._pool_members, needed)
        for k in [k for k in self._pool_members if k not in members]:
            self._merged.pop(k, None)     # (its views would keep the old pool alive)
            self.unpool(*k)               # not in the new pool: no longer resident
        self._pool = AdapterPool(self.model, dict(members), free_slots=free_slots, layout=layout)
        self._pool_members = OrderedDict((k, None) for k in members)
        self._stacks.clear()              # views of the old pool would keep it alive
        self.pool_builds += 1
        self._adopt(self._pool, dict(members))   # every member now lives in the new pool only
        return self._pool

    def _plan(self, candidates: OrderedDict, needed) -> tuple[OrderedDict, int, object]:
        """A new pool that holds `needed`: (members, free slots, layout). Members are the most
        recently used of `candidates` ((id, version) -> weights, least recent first) within
        the pool's count and MiB, older versions of an adapter left out."""
        from adapters.pool import slot_bytes

        newest = {}
        for adapter_id, version in candidates:
            newest[adapter_id] = max(version, newest.get(adapter_id, version))
        members = OrderedDict((k, w) for k, w in candidates.items()
                              if k in needed or k[1] == newest[k[0]])   # older versions leave the pool
        total = sum(w.nbytes for w in members.values())
        while ((len(members) > self._pool_capacity or total > self._pool_bytes)
               and any(k not in needed for k in members)):
            oldest = next(k for k in members if k not in needed)
            total -= members.pop(oldest).nbytes
        pool = self._pool
        layout = pool.layout_of() if pool is not None else None
        # the stacked pool's size is fixed at build: as many slots as its MiB allow (the old
        # layout already spans the shapes of the members it holds: only newcomers are read)
        newcomers = [w for k, w in members.items() if pool is None or k not in pool]
        per_slot = max(1, slot_bytes(newcomers + ([layout] if layout is not None else [])))
        slots = min(self._pool_capacity, self._pool_bytes // per_slot - 2)   # - the base's slot and the layout's
        return members, max(0, slots - len(members)), layout

    # ---------------------------------------------------------------- rebuilds off the loop
    def _apart(self, works: list[Work]) -> set:
        """Versions of this mixed batch that the pool cannot take before a rebuild (its layout
        lacks their tensors): a build starts in the background if none is in flight, and
        their rows run apart meanwhile. Empty when the pool takes every row (or rebuilds in
        line: no pool yet, or background builds off)."""
        pool = self._pool
        if not self.background_builds or pool is None:
            return set()
        needed = {(w.entry.adapter_id, w.entry.version): w.entry.weights for w in works}
        if len(needed) < 2:
            return set()            # one adapter: no pool involved
        unfit = {k for k, wt in needed.items() if wt is not None and k not in pool and not pool.fits(wt)}
        if unfit and self._build is None:
            from server.pool_build import PoolBuild, build_worker

            candidates = OrderedDict(self._pool_members)
            for k, wt in needed.items():
                if wt is not None:
                    candidates.setdefault(k, wt)
                    candidates.move_to_end(k)
            members, free_slots, layout = self._plan(candidates, {k for k, wt in needed.items() if wt is not None})
            if self._build_worker is None:
                self._build_worker = build_worker()
            self._build = PoolBuild(self.model, members, free_slots, layout, {k for k in members if k not in pool},
                                    self._build_worker)
        return unfit

    def _land_build(self) -> None:
        """A finished background build becomes the pool. Kept from it: the members whose weights
        are still the objects it stacked (old members untouched since, newcomers not let go);
        the rest is released, and what joined the old pool while it ran is written into free
        slots (most recent first) or stops being resident. Every member then lives in the new
        pool only (`_adopt`)."""
        build = self._build
        if build is None or not build.done.is_set():
            return
        self._build = None
        new = build.pool
        if new is None:
            return                        # it failed (logged): a later batch starts another
        old = self._pool_members
        kept = OrderedDict()
        for k in list(new.keys):
            w = old.get(k)
            trusted = k not in build.released and (w is build.members[k] if w is not None else k in build.newcomers)
            if trusted:
                kept[k] = build.members[k]
            else:
                new.release(k)
        total = sum(w.nbytes for w in kept.values())
        for k in reversed([k for k in old if k not in kept]):
            w = old[k]
            if new.has_free_slot() and new.fits(w) and total + w.nbytes <= self._pool_bytes and new.assign(k, w):
                kept[k] = w
                total += w.nbytes
                self.pool_assigns += 1
            else:
                self._merged.pop(k, None)
                self.unpool(*k)           # (before the old pool, its only home, is let go)
        order = [k for k in old if k in kept] + [k for k in kept if k not in old]   # newcomers most recent
        self._pool = new
        self._pool_members = OrderedDict((k, kept[k]) for k in order)
        self._stacks.clear()
        self.pool_builds += 1
        self._adopt(new, dict(self._pool_members))

    def wait_for_build(self, timeout_s: float | None = None) -> bool:
        """Wait until a background build in flight has finished (tests, benchmarks); True if none is left."""
        return self._build is None or self._build.wait(timeout_s)

    def _adopt(self, pool, versions: dict) -> None:
        """Hand the store each version's slot views in place of what it holds (the loaded
        tensors, or views of an older pool), and rebase its merged form on them, so that
        nothing keeps a second copy alive."""
        nbytes = None
        for k, w in versions.items():
            if getattr(w, "pool_slot", (None, None)) == (pool, pool.slot[k]) and self._pool_members.get(k) is w:
                continue                  # held as this slot's views already
            view = self._pool_members[k] = pool.view(k)
            merged = self._merged.get(k)
            if merged is not None:
                self._merged[k] = view.merged_view()
                self._merged[k]._merged = merged._merged      # the merged q/k/v weights themselves are kept
            nbytes = pool.slot_nbytes() if nbytes is None else nbytes
            self.adopt(k[0], k[1], view, nbytes)

    def _member_bytes(self, pool) -> int:
        return sum(w.nbytes for k, w in self._pool_members.items() if k in pool)

    def _assign(self, pool, needed: dict) -> bool:
        """Write the needed versions the pool lacks into slots; False if one does not fit.
        Versions whose weights are views of one of its free slots (released in this step)
        take their slot back first, before any copy could overwrite it."""
        order = sorted(needed, key=lambda k: getattr(needed[k], "pool_slot", (None,))[0] is not pool)
        for k in order:
            w = needed[k]
            if k in pool:
                continue
            if not pool.fits(w):
                return False
            while not pool.has_free_slot() or self._member_bytes(pool) + w.nbytes > self._pool_bytes:
                victim = next((m for m in self._pool_members if m in pool and m not in needed), None)
                if victim is None:
                    return False
                self._pool_members.pop(victim)
                self._merged.pop(victim, None)
                self.unpool(*victim)      # before its slot is written over
                pool.release(victim)
            if not pool.assign(k, w):
                return False
            self.pool_assigns += 1
        return True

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
