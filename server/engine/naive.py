"""The benchmark's baseline engine (`tail-serve --naive`): one request at a time, its
adapter's tensors copied into a single resident slot first (what a server that swaps
adapter weights into the model per request does), no cross-adapter batching. Any adapter
kind: the slot holds whatever tensors the version has.
"""
from __future__ import annotations

import torch

from adapters.base import get_kind
from server.engine.engine import Engine, Result, Work, fused_qkv_sites
from server.store.entries import AdapterEntry


class NaiveEngine(Engine):
    """Baseline: per request, copy the adapter's tensors into one resident slot, batch of one.

    The slot holds what the forward reads: every adapter tensor, except that q/v LoRA
    factors are read in their fused (serving) form, prepared once per adapter version
    like materialised prefixes. The model, its fused projections, the session token
    cache and the task cache are the batched engine's own; only cross-request batching
    and resident per-adapter weights are missing."""

    def __init__(self, *args, **kwargs):
        kwargs["merge_mb"] = 0       # no resident per-adapter weights of any form
        kwargs["step_graphs"] = 0    # (its run() serves each request through _run: no graph would be used)
        super().__init__(*args, **kwargs)
        self._slot = None            # AdapterWeights currently "in the model"
        self.swaps = 0

    @staticmethod
    def _serving_form(src) -> tuple[dict, dict]:
        """(every tensor the forward reads as stored, block site -> fused q/v factors): any
        kind's tensors are copied as they are, except the q/v tensors of parallel kinds,
        which the forward reads fused (`qkv_lora`, cached on the version's weights)."""
        fused = {site: src.qkv_lora(site) for site in sorted(fused_qkv_sites(src))}
        read_fused = {f"{site}.{point}.{kind}."
                      for site in fused for point in ("q", "v") for kind in src.sites.get(f"{site}.{point}", {})
                      if get_kind(kind).style == "parallel"}
        plain = {k: t for k, t in src.tensors.items() if not k.startswith(tuple(read_fused))}
        return plain, fused

    def _swap_in(self, entry: AdapterEntry):
        if entry.weights is None:
            return None
        plain, fused = self._serving_form(entry.weights)
        slot = self._slot
        same_layout = (slot is not None and slot.tensors.keys() == plain.keys() and slot._qkv.keys() == fused.keys()
                       and all(slot.tensors[k].shape == t.shape for k, t in plain.items())
                       and all(a.shape == b.shape for s, f in fused.items() for a, b in zip(slot._qkv[s], f)))
        if not same_layout:
            from adapters import AdapterWeights

            slot = AdapterWeights({k: t.clone() for k, t in plain.items()})
            slot._qkv = {s: tuple(t.clone() for t in f) for s, f in fused.items()}
            self._slot = slot
        else:
            for name, t in plain.items():
                slot.tensors[name].copy_(t)
            for site, f in fused.items():
                for dst, t in zip(slot._qkv[site], f):
                    dst.copy_(t)
        self.swaps += 1
        return slot

    def run(self, works: list[Work]) -> list[Result]:
        results = []
        self.between_batches()
        with torch.inference_mode():
            for w in works:
                slot = self._swap_in(w.entry)
                # the slot's contents change per request, so the stack/task caches must not key on it
                naive_entry = AdapterEntry(w.entry.adapter_id, w.entry.version, w.entry.fingerprint,
                                           w.entry.kinds, w.entry.size_bytes, weights=slot)
                one = Work(naive_entry, w.session_id, w.step, w.instruction, w.frame, w.kept_frames, w.kept_tokens)
                results += self._run([one])
        return results
