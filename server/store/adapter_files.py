"""How the adapter store reads files: the full loader and the header-only indexer.

Both run adapters.file's checks and turn every failure into `AdapterRejected` with a
one-line reason: the loader on a file's bytes read once (format, base fingerprint, the
served config and shapes, finite values), the indexer on its first 8 + N bytes only (all
but the values), which is what start-up reads of every file in a large folder.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from server.store import folder as folder_io


class AdapterRejected(ValueError):
    """An adapter file that cannot be served; str(err) is the one-line reason."""


class Unsigned(Exception):
    """A file without a content digest changed in place, not yet still for the interval such
    files need (server.store.watcher): nothing proves it is not a write in progress."""


@dataclass
class LoadedFile:
    weights: Any                 # adapters.AdapterWeights (already cast to the serving dtype)
    meta: dict
    weight_bytes: int
    signed: bool = False         # its content digest was checked (adapters.file.DIGEST_KEY)


Loader = Callable[[Path, bytes], LoadedFile]  # (path for its name, the file's bytes); raises AdapterRejected
Indexer = Callable[[Path, int, tuple], tuple[dict, int]]   # (path, max bytes, stat key) -> (metadata, size)


def safetensors_indexer(base_fingerprint: str, policy_cfg=None) -> Indexer:
    """Header-only checks (adapters.file.inspect_adapter) on the first 8 + N bytes of a file."""
    from adapters.file import MAX_HEADER_BYTES, AdapterFileError, inspect_adapter
    from toolbox.safetensors_io import FileFormatError, header_length

    def index(path: Path, max_bytes: int, key: tuple) -> tuple[dict, int]:
        def length(first8: bytes, size: int) -> int:
            n = header_length(first8, path.name, size)
            if n > MAX_HEADER_BYTES:   # refused before those bytes are read
                raise FileFormatError(f"{path.name}: not an adapter file (its header would be {n} bytes, "
                                      f"over {MAX_HEADER_BYTES >> 20} MiB)")
            return n

        try:
            head, size = folder_io.read_head(path, max_bytes, key, length)
            return inspect_adapter(path.name, head, size, base_fingerprint, policy_cfg), size
        except (AdapterFileError, FileFormatError) as exc:
            raise AdapterRejected(str(exc)) from None
        except (folder_io.Changed, folder_io.Unreadable, FileNotFoundError):
            raise
        except Exception as exc:  # whatever else a hostile header makes the checks raise
            raise AdapterRejected(f"{path.name}: unreadable adapter header ({type(exc).__name__})") from None

    return index


def safetensors_loader(base_fingerprint: str, dtype, policy_cfg=None) -> Loader:
    """The real loader: adapters.file's checks (format, base fingerprint, shapes on the
    served base's config `policy_cfg`, finite values, the content digest when the file has
    one), on bytes already read."""
    from adapters import AdapterWeights
    from adapters.file import DIGEST_KEY, AdapterFileError, load_adapter

    def load(path: Path, data: bytes) -> LoadedFile:
        try:
            tensors, meta = load_adapter(path, base_fingerprint=base_fingerprint, policy_cfg=policy_cfg, data=data)
        except AdapterFileError as exc:
            raise AdapterRejected(str(exc)) from None
        except Exception as exc:  # whatever else a hostile file makes the reader raise
            raise AdapterRejected(f"unreadable adapter file ({type(exc).__name__})") from None
        weights = AdapterWeights.from_tensors(tensors).to(dtype)
        return LoadedFile(weights, meta, weights.nbytes, signed=DIGEST_KEY in meta)

    return load
