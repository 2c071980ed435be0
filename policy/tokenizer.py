"""CLIP's byte-level BPE tokenizer, offline.

With a Hugging Face CLIP folder (vocab.json + merges.txt) it reproduces CLIP's token
ids. Without one it is the same tokenizer with no merges: every byte of a word is a
token, ids 0-511 are CLIP's own byte tokens, so nothing has to be downloaded. The
start/end tokens are the two highest ids the tokenizer emits (49406/49407 in CLIP, 512/513
with no merges), so the text tower pools at the end token by argmax, as CLIP does.
"""
from __future__ import annotations

import functools
import json
import re
from pathlib import Path

import torch

# CLIP's pre-tokenisation: contractions, runs of letters, single digits, runs of other symbols.
_WORD = re.compile(r"'s|'t|'re|'ve|'m|'ll|'d|[^\W\d_]+|\d|[^\s\w]+|_", re.IGNORECASE)


@functools.lru_cache(maxsize=1)
def bytes_to_unicode() -> dict[int, str]:
    """GPT-2/CLIP's reversible map from bytes to printable unicode characters."""
    bs = list(range(ord("!"), ord("~") + 1)) + list(range(ord("¡"), ord("¬") + 1)) + list(range(ord("®"), ord("ÿ") + 1))
    cs = bs[:]
    n = 0
    for b in range(256):
        if b not in bs:
            bs.append(b)
            cs.append(256 + n)
            n += 1
    return dict(zip(bs, map(chr, cs)))


class CLIPTokenizer:
    def __init__(self, vocab: dict[str, int], merges: list[tuple[str, str]], context: int = 77):
        self.encoder = vocab
        self.bpe_ranks = {pair: i for i, pair in enumerate(merges)}
        self.context = context
        self.sot = vocab["<|startoftext|>"]
        self.eot = vocab["<|endoftext|>"]
        self.byte_encoder = bytes_to_unicode()
        self._cache: dict[str, list[str]] = {}

    @property
    def vocab_size(self) -> int:
        return len(self.encoder)

    @classmethod
    def byte_level(cls, context: int = 77) -> "CLIPTokenizer":
        """CLIP's vocabulary with no merges (514 ids): works with no files at all."""
        chars = list(bytes_to_unicode().values())
        tokens = chars + [c + "</w>" for c in chars] + ["<|startoftext|>", "<|endoftext|>"]
        return cls({t: i for i, t in enumerate(tokens)}, [], context)

    @classmethod
    def from_folder(cls, folder: str | Path, context: int = 77) -> "CLIPTokenizer":
        folder = Path(folder)
        vocab = json.loads((folder / "vocab.json").read_text(encoding="utf-8"))
        lines = (folder / "merges.txt").read_text(encoding="utf-8").splitlines()
        merges = [tuple(line.split()) for line in lines if line and not line.startswith("#version")]
        return cls(vocab, merges, context)

    def _bpe(self, word: str) -> list[str]:
        if word in self._cache:
            return self._cache[word]
        parts = list(word[:-1]) + [word[-1] + "</w>"]
        while len(parts) > 1:
            pairs = [(self.bpe_ranks.get(p, 1 << 30), i) for i, p in enumerate(zip(parts, parts[1:]))]
            rank, i = min(pairs)
            if rank == 1 << 30:
                break
            parts = parts[:i] + [parts[i] + parts[i + 1]] + parts[i + 2:]
        self._cache[word] = parts
        return parts

    def encode(self, text: str) -> list[int]:
        text = " ".join(text.strip().lower().split())
        ids = [self.sot]
        for word in _WORD.findall(text):
            chars = "".join(self.byte_encoder[b] for b in word.encode("utf-8"))
            ids.extend(self.encoder[piece] for piece in self._bpe(chars))
        ids = ids[: self.context - 1] + [self.eot]
        return ids

    def __call__(self, texts: list[str]) -> torch.Tensor:
        """(B, context) int64 ids, zero-padded after the end token."""
        out = torch.zeros(len(texts), self.context, dtype=torch.long)
        for row, text in enumerate(texts):
            ids = self.encode(text)
            out[row, : len(ids)] = torch.tensor(ids)
        return out
