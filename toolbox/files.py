"""Atomic file writes, the one way every part of TAIL writes a file someone else may read
while it is written (tail-serve's folder watcher, a resumed run, a parallel worker): the
bytes go to a uniquely named `NAME.<random>.tmp` in the same folder, are flushed to disk,
then renamed over NAME. A reader sees the old file or the new one, never half of one; two
writers of one name never share a temporary file; a failed write leaves NAME as it was.
The file gets the mode `open()` would give it (0o666 less the umask), not mkstemp's 0o600:
a tail-serve running as another user must be able to read a dropped adapter."""
from __future__ import annotations

import os
import tempfile
from pathlib import Path


def _umask() -> int:
    # Linux reports it without changing it; elsewhere os.umask can only read it by setting it
    # (set straight back: another thread creating a file in between is the rare cost)
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except OSError:
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: str | Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_copy(src: str | Path, dst: str | Path) -> None:
    """Copy `src` to `dst` the way a file must be dropped into a watched folder."""
    atomic_write_bytes(dst, Path(src).read_bytes())
