"""Model calls for one batch of act requests: task embeddings, step tokens, decode, action.

A batch may mix adapters (and kinds): the per-row adapter weights come from the adapter
package's `stack_adapters`, so each of the three stages is one forward pass whatever the
mix. A batch with a single adapter passes that adapter's shared weights directly.

Windows of different lengths (a session's first steps have fewer than 8 tokens) are
right-padded: the decoder is causal, so a step's output never sees the padding, and each
row's action is read at its own last real step.

`NaiveEngine` is the benchmark's baseline: one request at a time, its adapter's tensors
copied into a single resident slot first (what a server that swaps adapter weights into
the model per request does), no cross-adapter batching.
"""
from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
import torch

from server.sessions import Frame, Session, TaskCache, TokenKey
from server.store import AdapterEntry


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
                 stack_cache_size: int = 32):
        self.model = model.eval()
        self.dtype = dtype
        self.cfg = model.cfg
        self.task_cache = task_cache or TaskCache()
        self._stacks: OrderedDict[tuple, object] = OrderedDict()
        self._stack_cache_size = stack_cache_size
        self.reencoded_frames = 0

    # ---------------------------------------------------------------- adapters per row
    def adapter_for(self, entries: list[AdapterEntry]):
        """None (all base), one shared AdapterWeights, or a stacked per-row one (cached by row layout)."""
        ids = {(e.adapter_id, e.version) for e in entries}
        if len(ids) == 1:
            return entries[0].weights
        key = tuple((e.adapter_id, e.version) for e in entries)
        stacked = self._stacks.get(key)
        if stacked is None:
            from adapters import stack_adapters

            stacked = stack_adapters(self.model, [e.weights for e in entries])
            self._stacks[key] = stacked
            while len(self._stacks) > self._stack_cache_size:
                self._stacks.popitem(last=False)
        else:
            self._stacks.move_to_end(key)
        return stacked

    # ---------------------------------------------------------------- stages
    def _pixels(self, frames: list[Frame]) -> tuple[torch.Tensor, torch.Tensor]:
        images = np.stack([f.images for f in frames])                        # (R, 2, H, W, 3) uint8
        pixels = torch.from_numpy(images).permute(0, 1, 4, 2, 3).to(self.dtype).div_(255.0)  # (R, 2, 3, H, W)
        state = torch.from_numpy(np.stack([f.state for f in frames])).to(self.dtype)         # (R, 9)
        return pixels, state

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
            return self._run(works)

    def _run(self, works: list[Work]) -> list[Result]:
        task = self.task_embeddings(works)                                   # (B, E)
        # rows to encode: every re-encoded kept frame, then each request's new frame
        owner, row_frames = [], []
        for i, w in enumerate(works):
            frames = (w.kept_frames if w.kept_tokens is None else []) + [w.frame]
            owner += [i] * len(frames)
            row_frames += frames
        self.reencoded_frames += len(row_frames) - len(works)
        pixels, state = self._pixels(row_frames)
        owner_t = torch.tensor(owner)
        new_tokens = self.model.encode_step(pixels, state, task[owner_t],
                                            adapter=self.adapter_for([works[i].entry for i in owner]))  # (R, D)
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
        dist = self.model.decode(tokens, adapter=self.adapter_for([w.entry for w in works]))
        last = torch.tensor(lengths) - 1
        rows = torch.arange(len(works))
        dist_last = type(dist)(*(field[rows, last][:, None] for field in dist))      # T = 1 per row
        actions = self.model.act_from(dist_last).float().numpy()                 # (B, 7)
        return [Result(actions[i].copy(), windows[i], w.kept_frames + [w.frame]) for i, w in enumerate(works)]


class NaiveEngine(Engine):
    """Baseline: per request, copy the adapter's tensors into one resident slot, batch of one."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._slot = None            # AdapterWeights currently "in the model"
        self.swaps = 0

    def _swap_in(self, entry: AdapterEntry):
        if entry.weights is None:
            return None
        src = entry.weights
        slot = self._slot
        same_layout = slot is not None and slot.tensors.keys() == src.tensors.keys() and all(
            slot.tensors[k].shape == t.shape for k, t in src.tensors.items())
        if not same_layout:
            from adapters import AdapterWeights

            slot = AdapterWeights({k: t.clone() for k, t in src.tensors.items()})
            self._slot = slot
        else:
            for name, t in src.tensors.items():
                slot.tensors[name].copy_(t)
        self.swaps += 1
        return slot

    def run(self, works: list[Work]) -> list[Result]:
        results = []
        with torch.inference_mode():
            for w in works:
                slot = self._swap_in(w.entry)
                # the slot's contents change per request, so the stack/task caches must not key on it
                naive_entry = AdapterEntry(w.entry.adapter_id, w.entry.version, w.entry.fingerprint,
                                           w.entry.kinds, w.entry.size_bytes, weights=slot)
                one = Work(naive_entry, w.session_id, w.step, w.instruction, w.frame, w.kept_frames, w.kept_tokens)
                results += self._run([one])
        return results
