"""AdapterPool: many adapter versions stacked once, and a batch's per-row view of them.

What tail-serve's mixed batches read their adapter weights from (server/engine.py): the
pool is built when a version it lacks arrives, and each batch takes its rows by slot index,
the way multi-LoRA servers (S-LoRA, Punica) gather from a resident pool instead of stacking
each batch's adapters anew. The per-row view is an `AdapterWeights`, so the model code is
the same as for one adapter or for training.
"""
from __future__ import annotations

from collections.abc import Mapping

import torch

from adapters.base import KINDS, kinds_of_style
from adapters.weights import AdapterWeights, stack_adapters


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

    def __init__(self, model, adapters: dict):
        self.keys = list(adapters)
        self.slot = {k: i + 1 for i, k in enumerate(self.keys)}
        weights = [adapters[k] for k in self.keys]
        self.stacked = stack_adapters(model, [None] + weights)
        self._uses = {}
        for k, w in zip(self.keys, weights):
            site_kinds = {(site, kind) for site, kinds in w.sites.items() for kind in kinds} if w is not None else set()
            modules = {m for m, p in w.modules.items() if p} if w is not None else set()
            lora = {site.rsplit(".", 1)[0] for site, kind in site_kinds if KINDS[kind].style == "parallel"}
            self._uses[k] = (site_kinds, modules, lora)
        for site in {s for _, _, lora in self._uses.values() for s in lora}:
            self.stacked.qkv_lora(site)  # fused q/v factors once per pool, gathered per batch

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
