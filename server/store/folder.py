"""What the adapter store may read from its folder, and reading it safely.

Only `<id>.safetensors` entries that are regular files count, or symlinks to regular files
inside the folder. Anything else with that name (a directory, a FIFO, a socket, a device,
a dangling link or a link loop, a link leading out of the folder, a file over the size cap)
is a `problem`: the store rejects it once, with a reason that never quotes the entry's
contents, and nothing is ever opened that could block (no FIFO, no device) or read past
the cap.
"""
from __future__ import annotations

import os
import stat
from dataclasses import dataclass
from pathlib import Path

from adapters.file import SUFFIX  # noqa: F401  (the adapter file's own suffix; importers use folder.SUFFIX)
_KINDS = ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISSOCK, "a socket"),
          (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"))


class Changed(Exception):
    """The file changed while it was being read; look again on a later scan."""


class Unreadable(ValueError):
    """The entry cannot be an adapter file; str(err) is the one-line reason."""


@dataclass(frozen=True)
class FolderEntry:
    path: Path
    key: tuple                   # (mtime_ns, size, inode) of the file; ("problem", reason) otherwise
    problem: str = ""

    @property
    def inode(self) -> int | None:
        return None if self.problem else self.key[2]


def _kind(mode: int) -> str:
    return next((name for test, name in _KINDS if test(mode)), "not a regular file")


def stat_key(st: os.stat_result) -> tuple:
    return (st.st_mtime_ns, st.st_size, st.st_ino)


def inspect(path: Path, folder: Path, max_bytes: int) -> FolderEntry:
    """One folder entry as the store sees it (never opens it)."""
    def problem(reason: str) -> FolderEntry:
        return FolderEntry(path, ("problem", reason), reason)

    try:
        st = os.lstat(path)
    except FileNotFoundError:
        raise
    except OSError as exc:
        return problem(f"cannot stat the entry ({exc.strerror})")
    if stat.S_ISLNK(st.st_mode):
        try:
            target = path.resolve(strict=True)
        except (OSError, RuntimeError):
            return problem("a symlink that leads nowhere (dangling, or a loop)")
        if target.parent != folder.resolve():
            return problem("a symlink to a file outside the adapter folder (links may only point inside it)")
        try:
            st = os.stat(target)
        except OSError as exc:
            return problem(f"cannot stat the symlink's target ({exc.strerror})")
    if not stat.S_ISREG(st.st_mode):
        return problem(f"not a regular file ({_kind(st.st_mode)})")
    if st.st_size > max_bytes:
        return problem(f"larger than the {max_bytes / 2**20:g} MiB cap on adapter files (--max-adapter-file-mb)")
    return FolderEntry(path, stat_key(st))


def scan(folder: Path, max_bytes: int) -> dict[str, FolderEntry]:
    """adapter id -> entry, for every non-hidden `<id>.safetensors` name in the folder."""
    found: dict[str, FolderEntry] = {}
    try:
        names = os.listdir(folder)
    except FileNotFoundError:
        return found
    for name in names:
        if name.startswith(".") or not name.endswith(SUFFIX) or len(name) == len(SUFFIX):
            continue
        try:
            found[name[: -len(SUFFIX)]] = inspect(folder / name, folder, max_bytes)
        except FileNotFoundError:
            continue  # renamed away between listing and stat
    return found


def read_head(path: Path, max_bytes: int, expect_key: tuple | None = None,
              header_length=None) -> tuple[bytes, int]:
    """-> (the file's first 8 + N bytes, its size): a safetensors header without its tensors.
    `header_length(first8, size) -> N` checks the length (it raises for a bad one). The same
    guarantees as read_regular: Unreadable, FileNotFoundError, or Changed."""
    fd = _open(path)
    try:
        before = _check_open(fd, max_bytes)
        first = os.pread(fd, 8, 0)
        n = header_length(first, before.st_size) if header_length is not None else 0
        head = first + (os.pread(fd, n, 8) if n else b"")
        after = os.fstat(fd)
    finally:
        os.close(fd)
    if stat_key(after) != stat_key(before) or (expect_key is not None and stat_key(after) != expect_key):
        raise Changed(path.name)
    return head, after.st_size


def _open(path: Path) -> int:
    try:
        return os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_NOCTTY", 0))
    except FileNotFoundError:
        raise
    except OSError as exc:
        raise Unreadable(f"cannot open the file ({exc.strerror})") from None


def _check_open(fd: int, max_bytes: int) -> os.stat_result:
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode):
        raise Unreadable(f"not a regular file ({_kind(st.st_mode)})")
    if st.st_size > max_bytes:
        raise Unreadable(f"larger than the {max_bytes / 2**20:g} MiB cap on adapter files (--max-adapter-file-mb)")
    return st


def read_regular(path: Path, max_bytes: int, expect_key: tuple | None = None) -> tuple[bytes, tuple]:
    """-> (the file's bytes, its stat key). Never blocks on a FIFO or reads past max_bytes;
    raises Unreadable, FileNotFoundError, or Changed if it is not what the scan saw."""
    fd = _open(path)
    try:
        before = _check_open(fd, max_bytes)
        chunks, left = [], before.st_size + 1
        while left > 0 and (chunk := os.read(fd, min(left, 1 << 20))):
            chunks.append(chunk)
            left -= len(chunk)
        after = os.fstat(fd)
    finally:
        os.close(fd)
    data = b"".join(chunks)
    key = stat_key(after)
    if key != stat_key(before) or len(data) != after.st_size or (expect_key is not None and key != expect_key):
        raise Changed(path.name)
    return data, key
