"""AdapterWeights: the one mechanism by which adapters reach the model.

Every model entry point takes `adapter=AdapterWeights | None`. The transformer blocks ask
it, site by site, for a parallel delta, a sequential transform or prefix keys/values; the
fusion module and policy head ask it for their own parameter copies.

The same object serves training and serving:
- shared: tensors have their natural shapes and apply to every row of the batch;
- batched (`stack_adapters`): every tensor has a leading batch dimension, one slice per
  sample, so a batch that mixes adapters (and kinds, ranks, prefix lengths) runs in one
  forward with batched matmuls. A sample without some kind gets zeros there, which is
  exactly the identity (zero LoRA delta, zero up-projection, masked prefix).

Tensor names: `<tower>.<layer>.<point>.<kind>.<param>` for site tensors (materialised
prefixes are `...prefix.kv`, with `...prefix.mask` when batched), `fusion.<p>` and
`head.<p>` for the fusion module and policy head copies.
"""
from __future__ import annotations

import copy
from collections import defaultdict
from collections.abc import Mapping

import torch

from adapters.bottleneck import bottleneck_apply
from adapters.lora import lora_delta
from adapters.prefix import materialise

MODULE_PREFIXES = ("fusion.", "head.")


def split_name(name: str) -> tuple[str, str, str]:
    """'vision.3.q.lora.A' -> ('vision.3.q', 'lora', 'A')."""
    parts = name.split(".")
    if len(parts) < 5:
        raise ValueError(f"not an adapter site tensor name: {name!r}")
    return ".".join(parts[:3]), parts[3], ".".join(parts[4:])


class AdapterWeights:
    def __init__(self, tensors: dict[str, torch.Tensor], batched: bool = False, group: int = 1):
        self.tensors = tensors
        self.batched = batched
        self.group = group  # consecutive batch rows that belong to one sample (e.g. 2 camera views)
        self._qkv: dict[str, tuple | None] = {}  # block site -> fused q/v LoRA factors (see qkv_lora)
        self._merged: dict | None = None           # block site -> merged q/k/v weight, when enabled (merged_view)
        self.sites: dict[str, dict[str, dict[str, torch.Tensor]]] = defaultdict(dict)
        self.modules: dict[str, dict[str, torch.Tensor]] = {"fusion": {}, "head": {}}
        for name, t in tensors.items():
            if name.startswith(MODULE_PREFIXES):
                mod, _, param = name.partition(".")
                self.modules[mod][param] = t
                continue
            site, kind, param = split_name(name)
            self.sites[site].setdefault(kind, {})[param] = t

    @classmethod
    def from_tensors(cls, tensors: dict[str, torch.Tensor]) -> "AdapterWeights":
        """Trainable/stored tensors (prefix as A, B factors) -> ready-to-apply weights."""
        out = {}
        for name, t in tensors.items():
            if name.endswith(".prefix.A"):
                base = name[: -len("A")]
                out[base + "kv"] = materialise(t, tensors[base + "B"])
            elif not name.endswith(".prefix.B"):
                out[name] = t
        return cls(out)

    def with_group(self, group: int) -> "AdapterWeights":
        w = copy.copy(self)  # same tensors and caches, another row grouping
        w.group = group
        return w

    @property
    def nbytes(self) -> int:
        return sum(t.numel() * t.element_size() for t in self.tensors.values())

    def to(self, dtype: torch.dtype) -> "AdapterWeights":
        cast = {k: (v.to(dtype) if v.is_floating_point() else v) for k, v in self.tensors.items()}
        return AdapterWeights(cast, self.batched, self.group)

    # -- what the blocks ask for -------------------------------------------------------
    def _grouped(self, x: torch.Tensor) -> torch.Tensor:
        # (rows, N, d) -> (samples, group * N, d): per-token ops need no copy of the weights
        return x.reshape(x.shape[0] // self.group, -1, x.shape[-1]) if self.batched else x

    def parallel(self, site: str, x: torch.Tensor) -> torch.Tensor | None:
        kinds = self.sites.get(site)
        if not kinds or "lora" not in kinds:
            return None
        p = kinds["lora"]
        return lora_delta(self._grouped(x), p["A"], p["B"], p["scale"]).reshape(*x.shape[:-1], -1)

    def qkv_lora(self, site: str) -> tuple[torch.Tensor, torch.Tensor] | None:
        """Block `site`'s q and v LoRA as one pair of factors for a fused (.., 3C) projection.

        A = [A_q | A_v] (d, r_q + r_v); B (r_q + r_v, 3C) holds scale_q * B_q over the q
        columns and scale_v * B_v over the v columns, zeros elsewhere (k gets exactly 0):
        x A B = [dq | 0 | dv]. Leading batch dimension when batched. Built once per object."""
        if site in self._qkv:
            return self._qkv[site]
        q = self.sites.get(f"{site}.q", {}).get("lora")
        v = self.sites.get(f"{site}.v", {}).get("lora")
        out = None
        if q is not None or v is not None:
            ref = q if q is not None else v
            lead, width = ref["A"].shape[:-2], ref["B"].shape[-1]
            parts_a, rows = [], []
            for col, p in ((0, q), (2, v)):
                if p is None:
                    continue
                scale = p["scale"][..., None, None] if p["scale"].dim() else p["scale"]
                parts_a.append(p["A"])
                rows.append((col, p["B"] * scale))
            b = ref["B"].new_zeros(*lead, sum(b.shape[-2] for _, b in rows), 3 * width)
            r0 = 0
            for col, bs in rows:
                b[..., r0:r0 + bs.shape[-2], col * width:(col + 1) * width] = bs
                r0 += bs.shape[-2]
            out = (torch.cat(parts_a, dim=-1), b)
        self._qkv[site] = out
        return out

    def merged_view(self) -> "AdapterWeights":
        """The same adapter, whose q/v LoRA is merged into the fused q/k/v weight of each block
        it reaches on first use (W + [s_q (A_q B_q)^T; 0; s_v (A_v B_v)^T], summed in float32
        and rounded once): one matmul per projection instead of three. Shared (unbatched)
        weights only; costs one q/k/v weight per LoRA block, so callers bound how many they keep."""
        if self.batched:
            raise ValueError("merged_view takes one unbatched adapter")
        w = copy.copy(self)
        w._merged = {}
        return w

    def merged_qkv(self, site: str, linear):
        """Block `site`'s fused q/k/v projection (policy.blocks.FrozenLinear, weight (3C, d))
        with this adapter's LoRA merged in, or None (merging not enabled, or no LoRA there:
        use `parallel_qkv`)."""
        merged = self._merged
        if merged is None:
            return None
        w = linear.weight
        hit = merged.get(site)
        if hit is None or hit[0] != (w.data_ptr(), w._version):
            fused = self.qkv_lora(site)
            dense = linear.dense
            out = None if fused is None else linear.with_weight(
                (dense.float() + (fused[0].float() @ fused[1].float()).t()).to(dense.dtype))
            hit = merged[site] = ((w.data_ptr(), w._version), out)
        return hit[1]

    def parallel_qkv(self, site: str, x: torch.Tensor, qkv: torch.Tensor) -> torch.Tensor:
        """qkv (rows, N, 3C) from a fused projection of x (rows, N, d) -> with the LoRA deltas added."""
        fused = self.qkv_lora(site)
        if fused is None:
            return qkv
        a, b = fused
        if torch.is_grad_enabled():
            if a.dim() == 2:
                return torch.addmm(qkv.reshape(-1, qkv.shape[-1]), x.reshape(-1, x.shape[-1]) @ a, b).view(qkv.shape)
            return torch.baddbmm(self._grouped(qkv), torch.bmm(self._grouped(x), a), b).view(qkv.shape)
        # no autograd (serving): accumulate into the projection's fresh output, no copy of it
        if a.dim() == 2:
            qkv.view(-1, qkv.shape[-1]).addmm_(x.reshape(-1, x.shape[-1]) @ a, b)
        else:
            self._grouped(qkv).baddbmm_(torch.bmm(self._grouped(x), a), b)
        return qkv

    def sequential(self, site: str, h: torch.Tensor) -> torch.Tensor:
        kinds = self.sites.get(site)
        if not kinds:
            return h
        for kind in ("bottleneck", "roboadapter"):
            if kind in kinds:
                p = kinds[kind]
                h = bottleneck_apply(self._grouped(h), p["down_w"], p["down_b"], p["up_w"], p["up_b"]).reshape(h.shape)
        return h

    def prefix(self, site: str, rows: int) -> tuple[torch.Tensor, torch.Tensor | None] | None:
        """-> kv (rows, n, 2d) and a keep-mask (rows, n) when batched, or None."""
        kinds = self.sites.get(site)
        if not kinds or "prefix" not in kinds:
            return None
        p = kinds["prefix"]
        kv, mask = p["kv"], p.get("mask")
        if not self.batched:
            return kv.unsqueeze(0).expand(rows, *kv.shape), None
        if self.group > 1:
            kv = kv.repeat_interleave(self.group, dim=0)
            mask = mask.repeat_interleave(self.group, dim=0)
        return kv, mask

    def module(self, name: str) -> dict[str, torch.Tensor] | None:
        return self.modules.get(name) or None


def _pad_to(t: torch.Tensor, shape: tuple[int, ...]) -> torch.Tensor:
    if tuple(t.shape) == tuple(shape):
        return t
    out = t.new_zeros(shape)
    out[tuple(slice(0, n) for n in t.shape)] = t
    return out


def stack_adapters(model, adapters: list[AdapterWeights | None]) -> AdapterWeights:
    """One batched AdapterWeights for a batch whose sample i uses adapters[i] (None = base).

    Ranks, bottleneck sizes and prefix lengths may differ between adapters: slices are
    zero-padded, which changes nothing (padded LoRA/bottleneck rows are zero; padded
    prefix positions are masked out). Fusion/head copies default to the base model's.
    """
    present = [a for a in adapters if a is not None]
    if any(a.batched for a in present):
        raise ValueError("stack_adapters takes unbatched adapters")
    ref = next(iter(model.parameters()))
    dtype, device = ref.dtype, ref.device
    out: dict[str, torch.Tensor] = {}
    names = sorted({n for a in present for n in a.tensors if not n.startswith(MODULE_PREFIXES)})
    by_site_kind: dict[tuple[str, str], list[str]] = defaultdict(list)
    for n in names:
        site, kind, param = split_name(n)
        by_site_kind[(site, kind)].append(param)
    for (site, kind), params in by_site_kind.items():
        key = f"{site}.{kind}"
        slices = [None if a is None else a.sites.get(site, {}).get(kind) for a in adapters]
        for param in params:
            shapes = [s[param].shape for s in slices if s is not None]
            full = tuple(max(dims) for dims in zip(*shapes)) if shapes[0] else ()
            stacked = [(_pad_to(s[param].to(dtype), full) if s is not None else torch.zeros(full, dtype=dtype, device=device))
                       for s in slices]
            out[f"{key}.{param}"] = torch.stack(stacked)
        if kind == "prefix":
            n_max = out[f"{key}.kv"].shape[1]
            mask = torch.zeros(len(adapters), n_max, dtype=torch.bool, device=device)
            for i, s in enumerate(slices):
                if s is not None:
                    mask[i, : s["kv"].shape[0]] = True
            out[f"{key}.mask"] = mask
    for mod in ("fusion", "head"):
        base = dict(getattr(model, mod).named_parameters())
        for pname, base_t in base.items():
            per = [(a.modules[mod].get(pname) if a is not None and a.modules[mod] else None) for a in adapters]
            if all(p is None for p in per):
                continue  # every sample uses the base's own module: no per-sample copy needed
            out[f"{mod}.{pname}"] = torch.stack([(p if p is not None else base_t.detach()).to(dtype) for p in per])
    return AdapterWeights(out, batched=True)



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
    """A batch's per-row view of an AdapterPool. Without autograd (serving), LoRA, bottleneck
    and fusion/head matrices are applied per run of consecutive rows that share an adapter,
    straight from the pool's slices; prefixes and vectors are gathered by slot index on first
    use. With autograd, every tensor is gathered (the plain batched path)."""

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
        g, d, width = x.shape[0] // self._n, x.shape[-1], qkv.shape[-1]
        for start, end, slot, (_, _, lora) in self._runs:
            if site in lora:  # rows without LoRA here get exactly nothing added
                rows = slice(start * g, end * g)
                qkv[rows].view(-1, width).addmm_(x[rows].reshape(-1, d) @ a[slot], b[slot])
        return qkv

    def sequential(self, site: str, h: torch.Tensor) -> torch.Tensor:
        if torch.is_grad_enabled():
            return super().sequential(site, h)
        kinds = self._pool.stacked.sites.get(site, {})
        present = [k for k in ("bottleneck", "roboadapter") if k in kinds and (site, k) in self._site_kinds]
        if not present:
            return h
        g, out = h.shape[0] // self._n, h.clone()
        for start, end, slot, (site_kinds, _, _) in self._runs:
            rows = slice(start * g, end * g)
            r, changed = out[rows], False
            for kind in present:
                if (site, kind) in site_kinds:  # zero weights are the identity: skipping is exact
                    p = kinds[kind]
                    r = bottleneck_apply(r, p["down_w"][slot], p["down_b"][slot], p["up_w"][slot], p["up_b"][slot])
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
            lora = {site.rsplit(".", 1)[0] for site, kind in site_kinds if kind == "lora"}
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
