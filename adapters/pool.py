"""AdapterPool: many adapter versions stacked once, and a batch's per-row view of them.

What tail-serve's mixed batches read their adapter weights from (server/engine/engine.py): the
pool is built when a version it lacks arrives, and each batch takes its rows by slot index,
the way multi-LoRA servers (S-LoRA, Punica) gather from a resident pool instead of stacking
each batch's adapters anew. The per-row view is an `AdapterWeights`, so the model code is
the same as for one adapter or for training.

Building a pool stacks every member (32 small-preset adapters: 150-400 ms here); an
adapter that arrives later is written into one slot instead (`assign`, about a
millisecond), a free one or a leaving member's, as long as the pool's layout holds it
(its tensors exist in the pool and are no larger). `layout_of` keeps a pool's layout for
the next build, so a layout once seen keeps taking new adapters by slot.
"""
from __future__ import annotations

from collections.abc import Mapping

import torch

from adapters.base import KINDS, kinds_of_style
from adapters.weights import MODULE_PREFIXES, AdapterWeights, stack_adapters


class _RowsOf(Mapping):
    """name -> pool[name] gathered at the batch's slot indices, on first use."""

    def __init__(self, src: Mapping[str, torch.Tensor], idx: torch.Tensor):
        self._src, self._idx, self._done = src, idx, {}

    def __getitem__(self, name: str) -> torch.Tensor:
        t = self._done.get(name)
        if t is None:
            t = self._done[name] = self._src[name].index_select(0, self._idx)
        return t

    def __iter__(self):
        return iter(self._src)

    def __len__(self) -> int:
        return len(self._src)


class _RowSegments:
    """Per-row matrices of a pool tensor as runs of rows sharing one slot: (start, end, slot).

    `bmm_linear` applies it segment by segment with the pool's own slice of each adapter
    (a view), so no per-row copy of the weights is made (Punica's segmented matmul)."""

    def __init__(self, t: torch.Tensor, segments: list[tuple[int, int, int]]):
        self.t, self.segments = t, segments

    def dim(self) -> int:
        return self.t.dim()

    def segment_linear(self, x: torch.Tensor, b: torch.Tensor | None) -> torch.Tensor:
        """x (G, N, in), b (G, out) per row or None -> (G, N, out)."""
        out = x.new_empty(x.shape[0], x.shape[1], self.t.shape[1])
        for start, end, slot in self.segments:
            xs, w, o = x[start:end].reshape(-1, x.shape[-1]), self.t[slot], out[start:end].view(-1, out.shape[-1])
            if b is None:
                torch.mm(xs, w.t(), out=o)
            else:
                torch.addmm(b[start], xs, w.t(), out=o)
        return out


class _ModuleRows(Mapping):
    """A fusion/head copy per row: matrices as row segments, vectors gathered."""

    def __init__(self, src: Mapping[str, torch.Tensor], idx: torch.Tensor, segments: list):
        self._src, self._rows, self._segments = src, _RowsOf(src, idx), segments

    def __getitem__(self, name: str):
        t = self._src[name]
        return _RowSegments(t, self._segments) if t.dim() == 3 else self._rows[name]

    def __iter__(self):
        return iter(self._src)

    def __len__(self) -> int:
        return len(self._src)


class _PoolRows(AdapterWeights):
    """A batch's per-row view of an AdapterPool. Without autograd (serving), parallel (LoRA),
    sequential (bottleneck) and fusion/head matrices are applied per run of consecutive rows
    that share an adapter, straight from the pool's slices; prefixes and vectors are gathered
    by slot index on first use. LoRA over more than MAX_SEGMENTS runs is gathered per row
    instead (16 rows of 8 adapters, one vision block: 120 us against 170 us in runs). With
    autograd, every tensor is gathered (the plain batched path)."""

    MAX_SEGMENTS = 2

    def __init__(self, pool: "AdapterPool", keys: list, idx: torch.Tensor, site_kinds: set, modules: set,
                 lora_sites: set):
        self.batched, self.group, self._qkv, self._merged = True, 1, {}, None
        self._pool, self._idx, self._lora_sites, self._site_kinds = pool, idx, lora_sites, site_kinds
        self._n = len(keys)
        runs = []  # (start, end, key) over samples
        for i, k in enumerate(keys):
            if runs and runs[-1][2] == k:
                runs[-1][1] = i + 1
            else:
                runs.append([i, i + 1, k])
        self._runs = [(a, b, pool.slot.get(k, 0) if k is not None else 0, pool.uses(k)) for a, b, k in runs]
        self.slots = {slot for _, _, slot, _ in self._runs}   # the pool slots this view reads
        segments = [(a, b, slot) for a, b, slot, _ in self._runs]
        src = pool.stacked
        self.sites = {site: {kind: _RowsOf(params, idx) for kind, params in kinds.items() if (site, kind) in site_kinds}
                      for site, kinds in src.sites.items()}
        self.modules = {mod: (_ModuleRows(params, idx, segments) if mod in modules else {})
                        for mod, params in src.modules.items()}
        self.tensors = _RowsOf(src.tensors, idx)

    def qkv_lora(self, site: str):
        if site not in self._qkv:
            fused = self._pool.stacked.qkv_lora(site) if site in self._lora_sites else None
            self._qkv[site] = None if fused is None else tuple(t.index_select(0, self._idx) for t in fused)
        return self._qkv[site]

    def parallel_qkv(self, site: str, x: torch.Tensor, qkv: torch.Tensor) -> torch.Tensor:
        if torch.is_grad_enabled():
            return super().parallel_qkv(site, x, qkv)
        fused = self._pool.stacked.qkv_lora(site) if site in self._lora_sites else None
        if fused is None:
            return qkv
        a, b = fused
        runs = [(start, end, slot) for start, end, slot, (_, _, lora) in self._runs if site in lora]
        if len(runs) > self.MAX_SEGMENTS:
            # many adapters: each row's factors gathered (rows without LoRA here get zeros,
            # adding exactly nothing), then two batched matmuls instead of two per run. Not
            # through the cached qkv_lora(): mixes rarely repeat, and per cached layout the
            # gathered factors would hold ~0.5 MB a site
            a, b = a.index_select(0, self._idx), b.index_select(0, self._idx)
            self._grouped(qkv).baddbmm_(torch.bmm(self._grouped(x), a), b)
            return qkv
        g, d, width = x.shape[0] // self._n, x.shape[-1], qkv.shape[-1]
        for start, end, slot in runs:  # rows without LoRA here get exactly nothing added
            rows = slice(start * g, end * g)
            qkv[rows].view(-1, width).addmm_(x[rows].reshape(-1, d) @ a[slot], b[slot])
        return qkv

    def sequential(self, site: str, h: torch.Tensor) -> torch.Tensor:
        if torch.is_grad_enabled():
            return super().sequential(site, h)
        kinds = self._pool.stacked.sites.get(site, {})
        present = [(name, kind) for name, kind in kinds_of_style(kinds, "sequential")
                   if (site, name) in self._site_kinds]
        if not present:
            return h
        g, out = h.shape[0] // self._n, h.clone()
        for start, end, slot, (site_kinds, _, _) in self._runs:
            rows = slice(start * g, end * g)
            r, changed = out[rows], False
            for name, kind in present:
                if (site, name) in site_kinds:  # zero weights are the identity: skipping is exact
                    r = kind.apply(r, {param: t[slot] for param, t in kinds[name].items()})
                    changed = True
            if changed:
                out[rows] = r
        return out


class AdapterPool:
    """Many adapters stacked once, slot 0 being "no adapter" (the base); a batch takes its
    per-row weights by slot index, the way multi-LoRA servers (S-LoRA, Punica) gather from
    a resident pool instead of stacking each batch's adapters anew.

    `rows(keys)` equals `stack_adapters(model, [adapters[k] for k in keys])` row for row
    (same zero padding, same base fusion/head for rows without their own), restricted to
    the sites and kinds that some row of that batch uses."""

    def __init__(self, model, adapters: dict, free_slots: int = 0, layout: AdapterWeights | None = None):
        """free_slots: empty slots kept for `assign`; layout: zero weights whose tensors the
        pool must also hold (`layout_of` an earlier pool), in one slot no row reads."""
        self.keys = list(adapters)
        self.slot = {k: i + 1 for i, k in enumerate(self.keys)}
        weights = [adapters[k] for k in self.keys]
        extra = [layout] if layout is not None else []
        self.stacked = stack_adapters(model, [None] + weights + extra + [None] * free_slots)
        first_free = len(weights) + len(extra) + 1
        self._free = list(range(first_free, first_free + free_slots))
        self._base_modules = {mod: {k: p.detach() for k, p in getattr(model, mod).named_parameters()}
                              for mod in ("fusion", "head")}
        self._uses = {k: _uses_of(w) for k, w in zip(self.keys, weights)}
        self._shapes = {k: _shapes_of(w) for k, w in zip(self.keys, weights)}
        # slot -> the site tensors holding something there (every other one is zero in it),
        # so that a slot's next adapter zeroes only what the last one wrote
        self._held = {self.slot[k]: _site_names(w) for k, w in zip(self.keys, weights)}
        self._lora_names: dict[str, list[str]] = {}   # block site -> its q/v LoRA tensor names
        for site in {s for _, _, lora in self._uses.values() for s in lora} | (_uses_of(layout)[2] if layout else set()):
            self.stacked.qkv_lora(site)  # fused q/v factors once per pool, gathered per batch

    def has_free_slot(self) -> bool:
        return bool(self._free)

    def release(self, key) -> None:
        """The slot of `key` becomes free (its contents stay until reassigned; no row reads it)."""
        slot = self.slot.pop(key, None)
        if slot is not None:
            self.keys.remove(key)
            self._uses.pop(key, None)
            self._shapes.pop(key, None)
            self._free.append(slot)

    def fits(self, weights: AdapterWeights) -> bool:
        """Every tensor of `weights` has a place in the pool's layout (same rank, no larger)."""
        stacked = self.stacked.tensors
        for name, t in weights.tensors.items():
            s = stacked.get(name)
            if s is None or s.dim() != t.dim() + 1 or any(a > b for a, b in zip(t.shape, s.shape[1:])):
                return False
        return True

    def assign(self, key, weights: AdapterWeights) -> bool:
        """Write `weights` into a free slot as member `key`; False (nothing changed) when no
        slot is free or the layout cannot hold it. Rows already handed out must not be used
        again (they may have gathered the old slot)."""
        own = getattr(weights, "pool_slot", None)
        if own is not None and own[0] is self and own[1] in self._free:
            # a view of one of this pool's free slots (a member released in the same step):
            # its contents are still there, so the slot is taken back without a copy
            slot = own[1]
            self._free.remove(slot)
            self._join(key, slot, weights)
            return True
        if not self._free or not self.fits(weights):
            return False
        slot = self._free.pop()
        held = self._held.get(slot, ())
        with torch.no_grad():
            for name, s in self.stacked.tensors.items():
                if name.endswith(".prefix.mask"):
                    kv = weights.tensors.get(name[: -len("mask")] + "kv")
                    s[slot] = False
                    if kv is not None:
                        s[slot, : kv.shape[0]] = True
                    continue
                t, dst = weights.tensors.get(name), s[slot]
                if t is None and name.startswith(MODULE_PREFIXES):   # a row without its own copy: the base's
                    mod, _, param = name.partition(".")
                    dst.copy_(self._base_modules[mod][param])
                elif t is None:
                    if name in held:
                        dst.zero_()                                   # zeros are exactly "no adapter here"
                elif tuple(t.shape) == tuple(dst.shape):
                    dst.copy_(t)
                else:
                    if name in held:
                        dst.zero_()                                   # the padding beyond t
                    dst[tuple(slice(0, n) for n in t.shape)].copy_(t)
            for site, fused in self.stacked._qkv.items():
                if fused is None:
                    continue
                # the adapter's own fused factors (made on the loader thread) where they have the
                # pool's shapes: the same products as the slot's padded ones, no rebuild here
                own = weights.qkv_lora(site)
                if own is None:                   # no LoRA at this site: its slot tensors were zeroed
                    own = tuple(dst[slot].zero_() for dst in fused)
                elif any(tuple(o.shape) != tuple(dst.shape[1:]) for o, dst in zip(own, fused)):
                    own = self._slot_lora(site, slot).qkv_lora(site)   # padded to the pool's ranks
                for dst, src in zip(fused, own):
                    if src.data_ptr() != dst[slot].data_ptr():
                        dst[slot].copy_(src)
        self._held[slot] = _site_names(weights)
        self._join(key, slot, weights)
        return True

    def _slot_lora(self, block_site: str, slot: int) -> AdapterWeights:
        """One slot's q/v LoRA tensors of a block, as unbatched weights (to fuse them). The
        names per block are found once per pool: scanning every stacked tensor for each of
        a dozen blocks was a third of a cold adapter's first batch."""
        names = self._lora_names.get(block_site)
        if names is None:
            names = self._lora_names[block_site] = [
                n for n in self.stacked.tensors if n.startswith((f"{block_site}.q.lora.", f"{block_site}.v.lora."))]
        return AdapterWeights({n: self.stacked.tensors[n][slot] for n in names})

    def _join(self, key, slot: int, weights: AdapterWeights) -> None:
        self.keys.append(key)
        self.slot[key] = slot
        self._uses[key] = _uses_of(weights)
        self._shapes[key] = _shapes_of(weights)

    def view(self, key) -> AdapterWeights:
        """Member `key`'s own weights as views of its slot (no copy): its tensors at their own
        shapes, and its fused q/v LoRA factors as the pool's (zero-padded: exactly the same
        products). What the adapter store keeps instead of the loaded tensors, so a resident
        version's tensors live once, here. Valid while `key` is a member: the slot is reused
        after `release`."""
        slot, stacked = self.slot[key], self.stacked.tensors
        w = AdapterWeights({name: stacked[name][slot][tuple(slice(0, n) for n in shape)]
                            for name, shape in self._shapes[key].items()})
        for site in self._uses[key][2]:
            fused = self.stacked._qkv.get(site)
            if fused is not None:
                w._qkv[site] = (fused[0][slot], fused[1][slot])
        w.pool_slot = (self, slot)
        return w

    def slot_nbytes(self) -> int:
        """Bytes one slot holds (every tensor of the layout and the fused q/v factors)."""
        total = sum(t[0].numel() * t.element_size() for t in self.stacked.tensors.values())
        return total + sum(t[0].numel() * t.element_size() for f in self.stacked._qkv.values() if f for t in f)

    def nbytes(self) -> int:
        """Bytes the whole pool holds (every slot, used or free)."""
        total = sum(t.numel() * t.element_size() for t in self.stacked.tensors.values())
        return total + sum(t.numel() * t.element_size() for f in self.stacked._qkv.values() if f for t in f)

    def layout_of(self) -> AdapterWeights:
        """Zero weights with every tensor of this pool's layout (for the next build)."""
        return AdapterWeights({name: torch.zeros(t.shape[1:], dtype=t.dtype)
                               for name, t in self.stacked.tensors.items() if not name.endswith(".prefix.mask")})

    def __contains__(self, key) -> bool:
        return key in self.slot

    def uses(self, key) -> tuple[set, set, set]:
        """(site, kind) pairs, own modules and LoRA block sites of adapter `key` (None: the base)."""
        return self._uses.get(key, (set(), set(), set()))

    def rows(self, keys: list) -> AdapterWeights:
        """Batched weights whose row i is adapter keys[i] (None = the base)."""
        idx = torch.tensor([0 if k is None else self.slot[k] for k in keys])
        site_kinds, modules, lora = set(), set(), set()
        for k in set(keys) - {None}:
            s, m, q = self._uses[k]
            site_kinds |= s
            modules |= m
            lora |= q
        return _PoolRows(self, keys, idx, site_kinds, modules, lora)


def slot_bytes(weights: list[AdapterWeights]) -> int:
    """Bytes one slot of a pool of these adapters takes: every tensor name of any of them,
    at the largest shape (what stacking pads to), in the pool's dtype, and the fused q/v
    LoRA copy (A once more, B over all three q/k/v widths)."""
    shapes: dict[str, tuple[tuple[int, ...], int]] = {}
    for w in weights:
        for name, t in w.tensors.items():
            old = shapes.get(name, ((0,) * t.dim(), t.element_size()))[0]
            shapes[name] = (tuple(max(a, b) for a, b in zip(old, t.shape)), t.element_size())
    total = 0
    for name, (shape, width) in shapes.items():
        n = 2 if name.endswith(".lora.A") else 4 if name.endswith(".lora.B") else 1
        for d in shape:
            n *= d
        total += n * width
    return total


def _uses_of(w: AdapterWeights | None) -> tuple[set, set, set]:
    """(site, kind) pairs, modules with own copies, LoRA block sites of one adapter."""
    if w is None:
        return set(), set(), set()
    site_kinds = {(site, kind) for site, kinds in w.sites.items() for kind in kinds}
    modules = {m for m, p in w.modules.items() if p}
    lora = {site.rsplit(".", 1)[0] for site, kind in site_kinds if KINDS[kind].style == "parallel"}
    return site_kinds, modules, lora


def _site_names(w: AdapterWeights) -> set[str]:
    return {name for name in w.tensors if not name.startswith(MODULE_PREFIXES)}


def _shapes_of(w: AdapterWeights) -> dict[str, tuple[int, ...]]:
    return {name: tuple(t.shape) for name, t in w.tensors.items()}

