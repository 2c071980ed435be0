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
import functools
from collections import defaultdict

import torch

from adapters.base import get_kind, kinds_of_style, merged_weight

MODULE_PREFIXES = ("fusion.", "head.")


@functools.lru_cache(maxsize=8192)   # a fleet's names are few (hundreds), parsed for every view of every slot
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
        """Trainable/stored tensors (prefix as A, B factors) -> ready-to-apply weights: each
        kind's `applied` form of its tensors at each site."""
        out, by_site_kind = {}, defaultdict(dict)
        for name, t in tensors.items():
            if name.startswith(MODULE_PREFIXES):
                out[name] = t
            else:
                site, kind, param = split_name(name)
                by_site_kind[(site, kind)][param] = t
        for (site, kind), params in by_site_kind.items():
            for param, t in get_kind(kind).applied(params).items():
                out[f"{site}.{kind}.{param}"] = t
        return cls(out)

    def with_group(self, group: int) -> "AdapterWeights":
        w = copy.copy(self)  # same tensors and caches, another row grouping
        w.group = group
        return w

    @property
    def nbytes(self) -> int:
        # cached: a tensor's shape and dtype never change, and the serving pool asks for every
        # member's size on each assignment (one sum over hundreds of tensors per member)
        nbytes = getattr(self, "_nbytes", None)
        if nbytes is None:
            nbytes = self._nbytes = sum(t.numel() * t.element_size() for t in self.tensors.values())
        return nbytes

    def to(self, dtype: torch.dtype) -> "AdapterWeights":
        cast = {k: (v.to(dtype) if v.is_floating_point() else v) for k, v in self.tensors.items()}
        return AdapterWeights(cast, self.batched, self.group)

    # -- what the blocks ask for -------------------------------------------------------
    def _grouped(self, x: torch.Tensor) -> torch.Tensor:
        # (rows, N, d) -> (samples, group * N, d): per-token ops need no copy of the weights
        return x.reshape(x.shape[0] // self.group, -1, x.shape[-1]) if self.batched else x

    def parallel(self, site: str, x: torch.Tensor) -> torch.Tensor | None:
        """The parallel kinds' delta for projection `site` (e.g. 'vision.3.q'), or None."""
        kinds = self.sites.get(site)
        out = None
        for name, kind in kinds_of_style(kinds or (), "parallel"):
            d = kind.delta(self._grouped(x), kinds[name]).reshape(*x.shape[:-1], -1)
            out = d if out is None else out + d
        return out

    def qkv_lora(self, site: str) -> tuple[torch.Tensor, torch.Tensor] | None:
        """Block `site`'s q and v parallel deltas (LoRA) as one pair of factors for a fused
        (.., 3C) projection.

        A = [A_q | A_v] (d, r_q + r_v); B (r_q + r_v, 3C) holds scale_q * B_q over the q
        columns and scale_v * B_v over the v columns, zeros elsewhere (k gets exactly 0):
        x A B = [dq | 0 | dv]. Leading batch dimension when batched. Built once per object."""
        if site in self._qkv:
            return self._qkv[site]
        parts = []  # (column block, a, b): q is block 0 of the fused q/k/v output, v block 2
        for col, point in ((0, "q"), (2, "v")):
            kinds = self.sites.get(f"{site}.{point}", {})
            parts += [(col, *kind.factors(kinds[name])) for name, kind in kinds_of_style(kinds, "parallel")]
        out = None
        if parts:
            ref_a, ref_b = parts[0][1], parts[0][2]
            lead, width = ref_a.shape[:-2], ref_b.shape[-1]
            b = ref_b.new_zeros(*lead, sum(bs.shape[-2] for _, _, bs in parts), 3 * width)
            r0 = 0
            for col, _, bs in parts:
                b[..., r0:r0 + bs.shape[-2], col * width:(col + 1) * width] = bs
                r0 += bs.shape[-2]
            out = (torch.cat([a for _, a, _ in parts], dim=-1), b)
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
            out = None if fused is None else linear.with_weight(merged_weight(linear.dense, *fused))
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
        for name, kind in kinds_of_style(kinds or (), "sequential"):
            h = kind.apply(self._grouped(h), kinds[name]).reshape(h.shape)
        return h

    def prefix(self, site: str, rows: int) -> tuple[torch.Tensor, torch.Tensor | None] | None:
        """The prefix kind's keys and values at `site`: kv (rows, n, 2d) and a keep-mask
        (rows, n) when batched, or None."""
        kinds = self.sites.get(site)
        found = kinds_of_style(kinds or (), "prefix")
        if not found:
            return None
        p = kinds[found[0][0]]
        kv, mask = p["kv"], p.get("mask")
        if not self.batched:
            return kv.unsqueeze(0).expand(rows, *kv.shape), None
        if self.group > 1:
            kv = kv.repeat_interleave(self.group, dim=0)
            mask = mask.repeat_interleave(self.group, dim=0)
        return kv, mask

    def module(self, name: str) -> dict[str, torch.Tensor] | None:
        return self.modules.get(name) or None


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
            # zeros, then each present slice copied in: rows without this tensor (the base,
            # free pool slots) and padding cost nothing (a pool of 32 small-preset adapters
            # has ~300 tensors a slot)
            stacked = out[f"{key}.{param}"] = torch.zeros((len(adapters), *full), dtype=dtype, device=device)
            for i, s in enumerate(slices):
                if s is not None:
                    t = s[param]
                    (stacked[i] if tuple(t.shape) == full else stacked[i][tuple(slice(0, n) for n in t.shape)]).copy_(t)
        if get_kind(kind).style == "prefix":  # a keep-mask over the padded prefix positions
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
