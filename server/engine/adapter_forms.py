"""What the engine holds of its adapters: merged forms, the mixed-batch pool, per-row views.

A batch of one adapter version reads that version's weights directly, with its LoRA merged
into the base's q/k/v weights (`merged_view`) from its second such batch on, while the
merged forms fit `merge_mb`. A batch that mixes versions reads per-row views of one
`AdapterPool` of the recently used versions (adapters.pool), cached by row layout. A version
the pool lacks takes a free slot, or the least recently used member's; one whose tensors the
pool's layout lacks needs a new pool, built on a thread of its own (server.engine.pool_build) while
that version's rows run apart.

Resident tensors live once: a version placed in the pool is handed to the store's residency
as views of its slot (server.store.residency `adopt`), and one whose slot is reused stops being
resident (`unload`). Given that residency, the pool's caps are its caps, and the versions
its LRU unloaded are in `unloaded`, for the engine to let go between batches.

The engine (server.engine.engine) holds one of these and asks it for each batch's forms; it reads
nothing of it but what is public here.
"""
from __future__ import annotations

from collections import OrderedDict, deque

from server.store.entries import AdapterEntry
from server.store.residency import Residency


class AdapterForms:
    MAX_MERGED = 8      # merged forms kept (each a copy of every q/k/v weight it reaches)

    def __init__(self, model, stack_cache_size: int = 16, pool_capacity: int = 64, pool_mb: float = 2048.0,
                 merge_mb: float = 256.0, background_builds: bool = True, residency: Residency | None = None):
        """See Engine: the same arguments. What tests and tail/health read is public: the pool
        (`pool`, None until the first mixed batch), its members and caps (`members`,
        `pool_capacity`, `pool_bytes`), the merged forms (`merged`), the build in flight
        (`building`)."""
        from policy.blocks import Block

        self.model = model
        self._stacks: OrderedDict[tuple, object] = OrderedDict()   # row layout -> per-row pool view
        self._stack_cache_size = stack_cache_size
        self.pool = None
        self.members: OrderedDict[tuple, object] = OrderedDict()  # (id, version) -> weights, LRU
        # the pool holds at most what the store keeps resident (count and bytes): one set of caps
        self.pool_capacity = residency.max_adapters if residency is not None else pool_capacity
        self.pool_bytes = residency.max_bytes if residency is not None else int(pool_mb * 2**20)
        self.pool_builds = 0
        self.pool_assigns = 0
        self.background_builds = background_builds
        self.building = None              # server.engine.pool_build.PoolBuild in flight, or None
        self._build_worker = None         # the thread builds run on, started with the first
        qkv_bytes = sum(3 * m.self_attn.q_proj.weight.numel() * m.self_attn.q_proj.weight.element_size()
                        for m in model.modules() if isinstance(m, Block))
        # at most as many merged forms as resident adapters: they hold copies of q/k/v weights
        self._merge_capacity = min(self.MAX_MERGED, self.pool_capacity, int(merge_mb * 2**20 // max(1, qkv_bytes)))
        self.merged: OrderedDict[tuple, object] = OrderedDict()   # (id, version) -> merged view, LRU
        self._seen_single: OrderedDict[tuple, None] = OrderedDict()  # versions run alone once
        # the store's side of the pool (server.store.residency): a version placed in the pool is held
        # as views of its slot from then on, and one whose slot is reused stops being resident,
        # so resident tensors live once, in the pool. Without one the store keeps its own copies.
        self._residency = residency
        self.unloaded: deque = residency.unloaded if residency is not None else deque()

    # ---------------------------------------------------------------- forms per batch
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
        self.merged.pop(key, None)
        if self.building is not None:
            self.building.released.add(key)
        if self.members.pop(key, None) is not None or (self.pool is not None and key in self.pool):
            self.pool = None
            self._stacks.clear()

    def merged_form(self, key: tuple):
        """The merged form of one version ((id, version)), marked used; None if it has none yet."""
        view = self.merged.get(key)
        if view is not None:
            self.merged.move_to_end(key)
        return view

    def _single(self, key: tuple, weights):
        """Merged from a version's second single-adapter batch on: merging costs more than
        one step, so an adapter seen once (a cold first request, say) is not merged for it."""
        if weights is None or self._merge_capacity < 1:
            return weights
        view = self.merged.get(key)
        if view is None:
            if key not in self._seen_single:
                self._seen_single[key] = None
                while len(self._seen_single) > 4 * self._merge_capacity:
                    self._seen_single.popitem(last=False)
                return weights
            view = self.merged[key] = weights.merged_view()
            while len(self.merged) > self._merge_capacity:
                self.merged.popitem(last=False)
        else:
            self.merged.move_to_end(key)
        return view

    def cache_bytes(self) -> dict:
        """What the engine holds besides the base: the stacked pool (the resident adapters'
        tensors themselves, once pooled), the merged q/k/v forms."""
        pool = self.pool.nbytes() if self.pool is not None else 0
        merged = sum(hit[1].weight.numel() * hit[1].weight.element_size()
                     for view in list(self.merged.values()) for hit in (view._merged or {}).values()
                     if hit[1] is not None and hasattr(hit[1], "weight"))
        return {"pool_mb": round(pool / 2**20, 1), "merged_mb": round(merged / 2**20, 1)}

    def release(self, adapter_id: str, version: int) -> None:
        """The store unloaded this version: its pool slot and merged form are let go (the
        stacked pool's memory is fixed; nothing here keeps the version's own tensors alive)."""
        key = (adapter_id, version)
        self.merged.pop(key, None)
        if self.building is not None:
            self.building.released.add(key)
        if self.members.pop(key, None) is not None and self.pool is not None:
            self.pool.release(key)

    def _pool_for(self, needed: dict):
        """The pool, holding `needed` ((id, version) -> weights): a member it lacks takes a
        free slot or the least recently used member's (adapters.pool: about a millisecond);
        the pool is built anew (all members stacked) only when its layout cannot hold it.
        Every needed version ends up held by the store as views of its slot (`adopt`)."""
        from adapters.pool import AdapterPool

        for k in needed:
            if k not in self.members:   # a member already has its weights (views of its slot)
                self.members[k] = needed[k]
            self.members.move_to_end(k)
        pool = self.pool
        if pool is not None and all(k in pool for k in needed):
            self._adopt(pool, needed)
            return pool
        written: set = set()
        if pool is not None and self._assign(pool, needed, written):
            # cached views that gathered a slot written just now are stale; the rest stay
            # (a warm mix's next batch does not rebuild its view after each cold arrival)
            for key in [key for key, rows in self._stacks.items() if written.intersection(rows.slots)]:
                del self._stacks[key]
            self._adopt(pool, needed)
            return pool
        members, free_slots, layout = self._plan(self.members, needed)
        for k in [k for k in self.members if k not in members]:
            self.merged.pop(k, None)     # (its views would keep the old pool alive)
            self._unpool(k)               # not in the new pool: no longer resident
        self.pool = AdapterPool(self.model, dict(members), free_slots=free_slots, layout=layout)
        self.members = OrderedDict((k, None) for k in members)
        self._stacks.clear()              # views of the old pool would keep it alive
        self.pool_builds += 1
        self._adopt(self.pool, dict(members))   # every member now lives in the new pool only
        return self.pool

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
        while ((len(members) > self.pool_capacity or total > self.pool_bytes)
               and any(k not in needed for k in members)):
            oldest = next(k for k in members if k not in needed)
            total -= members.pop(oldest).nbytes
        pool = self.pool
        layout = pool.layout_of() if pool is not None else None
        # the stacked pool's size is fixed at build: as many slots as its MiB allow (the old
        # layout already spans the shapes of the members it holds: only newcomers are read)
        newcomers = [w for k, w in members.items() if pool is None or k not in pool]
        per_slot = max(1, slot_bytes(newcomers + ([layout] if layout is not None else [])))
        slots = min(self.pool_capacity, self.pool_bytes // per_slot - 2)   # - the base's slot and the layout's
        return members, max(0, slots - len(members)), layout

    # ---------------------------------------------------------------- rebuilds off the loop
    def apart(self, entries: list[AdapterEntry]) -> set:
        """Versions of this mixed batch that the pool cannot take before a rebuild (its layout
        lacks their tensors): a build starts in the background if none is in flight, and
        their rows run apart meanwhile. Empty when the pool takes every row (or rebuilds in
        line: no pool yet, or background builds off)."""
        pool = self.pool
        if not self.background_builds or pool is None:
            return set()
        needed = {(e.adapter_id, e.version): e.weights for e in entries}
        if len(needed) < 2:
            return set()            # one adapter: no pool involved
        unfit = {k for k, wt in needed.items() if wt is not None and k not in pool and not pool.fits(wt)}
        if unfit and self.building is None:
            from server.engine.pool_build import PoolBuild

            candidates = OrderedDict(self.members)
            for k, wt in needed.items():
                if wt is not None:
                    candidates.setdefault(k, wt)
                    candidates.move_to_end(k)
            members, free_slots, layout = self._plan(candidates, {k for k, wt in needed.items() if wt is not None})
            self.building = PoolBuild(self.model, members, free_slots, layout, {k for k in members if k not in pool},
                                    self.build_worker())
        return unfit

    def land_build(self) -> None:
        """A finished background build becomes the pool. Kept from it: the members whose weights
        are still the objects it stacked (old members untouched since, newcomers not let go);
        the rest is released, and what joined the old pool while it ran is written into free
        slots (most recent first) or stops being resident. Every member then lives in the new
        pool only (`_adopt`)."""
        build = self.building
        if build is None or not build.done.is_set():
            return
        self.building = None
        new = build.pool
        if new is None:
            return                        # it failed (logged): a later batch starts another
        old = self.members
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
            if new.has_free_slot() and new.fits(w) and total + w.nbytes <= self.pool_bytes and new.assign(k, w):
                kept[k] = w
                total += w.nbytes
                self.pool_assigns += 1
            else:
                self.merged.pop(k, None)
                self._unpool(k)           # (before the old pool, its only home, is let go)
        order = [k for k in old if k in kept] + [k for k in kept if k not in old]   # newcomers most recent
        self.pool = new
        self.members = OrderedDict((k, kept[k]) for k in order)
        self._stacks.clear()
        self.pool_builds += 1
        self._adopt(new, dict(self.members))

    def build_worker(self):
        """The one thread this engine's builds run on (server.engine.pool_build.build_worker), started with the first."""
        if self._build_worker is None:
            from server.engine.pool_build import build_worker

            self._build_worker = build_worker()
        return self._build_worker

    def wait_for_build(self, timeout_s: float | None = None) -> bool:
        """Wait until a background build in flight has finished (tests, benchmarks); True if none is left."""
        return self.building is None or self.building.wait(timeout_s)

    def _adopt(self, pool, versions: dict) -> None:
        """Hand the store each version's slot views in place of what it holds (the loaded
        tensors, or views of an older pool), and rebase its merged form on them, so that
        nothing keeps a second copy alive."""
        nbytes = None
        for k, w in versions.items():
            if getattr(w, "pool_slot", (None, None)) == (pool, pool.slot[k]) and self.members.get(k) is w:
                continue                  # held as this slot's views already
            view = self.members[k] = pool.view(k)
            merged = self.merged.get(k)
            if merged is not None:
                self.merged[k] = view.merged_view()
                self.merged[k]._merged = merged._merged      # the merged q/k/v weights themselves are kept
            nbytes = pool.slot_nbytes() if nbytes is None else nbytes
            if self._residency is not None:
                self._residency.adopt(k[0], k[1], view, nbytes)

    def _unpool(self, key: tuple) -> None:
        if self._residency is not None:
            self._residency.unload(*key)

    def _member_bytes(self, pool) -> int:
        return sum(w.nbytes for k, w in self.members.items() if k in pool)

    def _assign(self, pool, needed: dict, written: set) -> bool:
        """Write the needed versions the pool lacks into slots (each slot written or let go is
        added to `written`); False if one does not fit. Versions whose weights are views of one of its free slots
        (released in this step) take their slot back first, before any copy could overwrite it."""
        order = sorted(needed, key=lambda k: getattr(needed[k], "pool_slot", (None,))[0] is not pool)
        for k in order:
            w = needed[k]
            if k in pool:
                continue
            if not pool.fits(w):
                return False
            while not pool.has_free_slot() or self._member_bytes(pool) + w.nbytes > self.pool_bytes:
                victim = next((m for m in self.members if m in pool and m not in needed), None)
                if victim is None:
                    return False
                self.members.pop(victim)
                self.merged.pop(victim, None)
                self._unpool(victim)      # before its slot is written over
                written.add(pool.slot[victim])
                pool.release(victim)
            if not pool.assign(k, w):
                return False
            written.add(pool.slot[k])
            self.pool_assigns += 1
        return True
