"""What the adapter store knows of one adapter version (`AdapterEntry`), and its errors."""
from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

BASE_ID = "base"


class UnknownAdapter(KeyError):
    def __str__(self) -> str:
        return str(self.args[0])


class LoadQueueFull(RuntimeError):
    """The loader thread has too many adapters queued; str(err) is one line."""


@dataclass
class AdapterEntry:
    adapter_id: str
    version: int
    fingerprint: str             # sha256 of the file's bytes (first 16 hex digits); base: its fingerprint
    kinds: list[str]
    size_bytes: int
    path: Path | None = None
    weights: Any = None          # None for `base`, and while unloaded; views of an engine pool slot once pooled
    weight_bytes: int = 0        # what `weights` holds: the loaded tensors, or the pool slot's size once pooled
    meta: dict = field(default_factory=dict)
    loaded_at: float | None = None
    load_ms: float = 0.0
    requests: int = 0
    last_used: float = 0.0
    file_key: tuple | None = None  # the stat key of the file this version was read from

    @property
    def resident(self) -> bool:
        return self.adapter_id == BASE_ID or self.weights is not None

    def describe(self) -> dict:
        return {"id": self.adapter_id, "version": self.version, "fingerprint": self.fingerprint or None,
                "kinds": self.kinds, "size_bytes": self.size_bytes, "weight_bytes": self.weight_bytes,
                "resident": self.resident, "loaded_at": self.loaded_at, "load_ms": round(self.load_ms, 2),
                "requests": self.requests, "suite": self.meta.get("suite"),
                "base_fingerprint": self.meta.get("base_fingerprint")}


def file_fingerprint(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()[:16]


def one_line(text: str, limit: int = 300) -> str:
    return " ".join(str(text).split())[:limit]
