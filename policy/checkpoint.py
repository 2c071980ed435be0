"""The base checkpoint: base.safetensors with its config (and tokenizer) as JSON metadata.

Its fingerprint, a hash of the config and every weight, is what adapter files are
checked against: an adapter trained on one base is refused by a server running another.
"""
from __future__ import annotations

import hashlib
import time
from pathlib import Path

import torch

from policy.config import PolicyConfig
from policy.model import TAILPolicy
from toolbox.safetensors_io import FileFormatError, non_finite, read_tail_file, save_file
from policy.tokenizer import CLIPTokenizer

FORMAT = "tail-base"
FORMAT_VERSION = 1


class CheckpointError(FileFormatError):
    pass


def fingerprint(model: TAILPolicy) -> str:
    """sha256 over the config and every tensor's name, dtype, shape and bytes (16 hex digits)."""
    h = hashlib.sha256(model.cfg.to_json().encode())
    for name, t in sorted(model.state_dict().items()):
        t = t.detach().contiguous().cpu()
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)}".encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()[:16]


def _tokenizer_meta(tok: CLIPTokenizer) -> dict:
    if not tok.bpe_ranks:
        return {"kind": "byte_level"}
    merges = [" ".join(p) for p, _ in sorted(tok.bpe_ranks.items(), key=lambda kv: kv[1])]
    return {"kind": "bpe", "vocab": tok.encoder, "merges": merges}


def _tokenizer_from_meta(meta: dict, context: int) -> CLIPTokenizer:
    if meta.get("kind", "byte_level") == "byte_level":
        return CLIPTokenizer.byte_level(context)
    return CLIPTokenizer(meta["vocab"], [tuple(m.split()) for m in meta["merges"]], context)


def save_base(path: str | Path, model: TAILPolicy, extra_meta: dict | None = None) -> str:
    """Atomically write the base; returns its fingerprint."""
    fp = fingerprint(model)
    meta = {"format": FORMAT, "format_version": FORMAT_VERSION, "config": model.cfg.to_dict(),
            "fingerprint": fp, "tokenizer": _tokenizer_meta(model.tokenizer),
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), **(extra_meta or {})}
    save_file(Path(path), model.state_dict(), meta)
    return fp


def load_base(path: str | Path, verify: bool = True) -> tuple[TAILPolicy, str]:
    """-> (model in eval mode, fingerprint); raises CheckpointError with a one-line reason."""
    name = Path(path).name
    tensors, meta = read_tail_file(Path(path), FORMAT, FORMAT_VERSION, "base checkpoint", CheckpointError)
    try:
        cfg = PolicyConfig.from_dict(meta["config"])
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{name}: bad config in metadata ({exc})") from None
    model = TAILPolicy(cfg, _tokenizer_from_meta(meta.get("tokenizer", {}), cfg.text_context))
    expected = model.state_dict()
    missing, extra = sorted(set(expected) - set(tensors)), sorted(set(tensors) - set(expected))
    if missing or extra:
        raise CheckpointError(f"{name}: tensors do not match the config (missing {missing[:3]}, extra {extra[:3]})")
    for k, t in expected.items():
        if tuple(tensors[k].shape) != tuple(t.shape):
            raise CheckpointError(f"{name}: tensor {k} has shape {tuple(tensors[k].shape)}, config expects {tuple(t.shape)}")
    bad = non_finite(tensors)
    if bad:
        raise CheckpointError(f"{name}: tensor {bad} holds NaN or inf")
    model.load_state_dict(tensors)
    model.eval()
    fp = fingerprint(model) if verify else meta.get("fingerprint", "")
    if verify and meta.get("fingerprint") and meta["fingerprint"] != fp:
        raise CheckpointError(f"{name}: weights do not match the stored fingerprint (corrupt file?)")
    return model, fp
