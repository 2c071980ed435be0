"""The adapter store's folder scans: what is in the folder, and which files are due a load.

- A scan every `poll_s` (150 ms; past FULL_SCAN_FILES files, a look at the folder's mtime,
  with a full scan once a second) looks at each `<id>.safetensors` entry (server.store.folder):
  only regular files (or symlinks to regular files inside the folder) under the size cap
  count; any other entry with such a name is rejected once, and never opened. Other
  suffixes (`.tmp`, `.partial`, ...) and hidden files are ignored, so writers drop
  `NAME.safetensors.tmp` and rename it.
- A renamed-in file (new inode) is loaded on the scan that first sees it. A file changed
  in place (same inode) is loaded only once its (mtime, size) has stayed the same for
  `settle_s`, and then only if it carries a content digest (save_adapter's, checked at
  load: a torn file never matches it). One without a digest is loaded only once its
  (mtime, size) has stayed the same for `unsigned_settle_s` (UNSIGNED_SETTLE_S, 3 s).
  A failure is reported only for a file that has settled (a copy in progress is not
  "broken"). A file that leaves the folder stops serving.
- Files present at start-up are indexed, not loaded (`initial_scan`).
- The loads a scan finds due run on the store's loader (server.store.loader), one at a time and
  behind every load a request waits for: a scan never holds up a cold request.
"""
from __future__ import annotations

import os
import threading
import time
from dataclasses import dataclass

from server.store import folder as folder_io
from server.store.adapter_files import AdapterRejected, Unsigned
from server.store.entries import BASE_ID, one_line

RESERVED = "the adapter id 'base' is reserved for the bare base model"


@dataclass
class _FileSeen:
    entry: folder_io.FolderEntry
    since: float                 # time.monotonic() when this stat key was first seen
    new_inode: bool              # not the inode seen before under this name (renamed in)
    tried: bool = False          # loaded once already for this stat key (a quiet attempt)
    handled: bool = False        # published or rejected for this stat key
    unsigned: bool = False       # changed in place and has no content digest: waits unsigned_settle_s


class FolderWatcher:
    """Scans `store.folder` for `store` (an AdapterStore): `initial_scan` once, then
    `poll_once` every poll_s on its own thread."""

    # A large folder is stat'ed file by file only every FULL_SCAN_S (1,000 files: ~15 ms of
    # Python holding the GIL from the serving loop); in between, a scan looks at the folder's
    # own mtime, which any file dropped in, renamed or removed changes. A file written in
    # place (same name, no rename) is then seen within FULL_SCAN_S instead of poll_s.
    FULL_SCAN_FILES = 64
    FULL_SCAN_S = 1.0
    # A file without a content digest cannot prove it is whole: changed in place, it is read
    # only once its (mtime, size) held this long. A writer pausing longer mid-write can still
    # get a torn unsigned file published; save_adapter's files, or a rename, are never torn.
    UNSIGNED_SETTLE_S = 3.0

    def __init__(self, store, poll_s: float, settle_s: float, unsigned_settle_s: float = UNSIGNED_SETTLE_S):
        self.store = store
        self.poll_s = poll_s
        self.settle_s = settle_s
        self.unsigned_settle_s = max(settle_s, unsigned_settle_s)
        self._seen: dict[str, _FileSeen] = {}
        self._folder_key: int | None = None     # the folder's mtime at the last full scan
        self._full_at = 0.0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def initial_scan(self) -> list[str]:
        """Index the files already there (header and metadata checked, no tensor read);
        -> the ids indexed."""
        store = self.store
        found = folder_io.scan(store.folder, store.max_file_bytes)
        now, indexed = time.monotonic(), []
        for adapter_id, entry in sorted(found.items()):
            seen = self._seen[adapter_id] = _FileSeen(entry, now, True, handled=True)
            if adapter_id == BASE_ID or entry.problem:
                store.reject(adapter_id, entry.path, entry.problem or RESERVED)
                continue
            try:
                store.index(adapter_id, entry.path, entry.key)
            except (folder_io.Changed, FileNotFoundError):
                seen.handled = False        # changing already: the watcher takes it when it settles
                continue
            except AdapterRejected as exc:
                store.reject(adapter_id, entry.path, str(exc))
                continue
            indexed.append(adapter_id)
        return indexed

    def _quiet(self) -> bool:
        """Nothing can have changed since the last full scan that a full scan would see now."""
        if len(self._seen) <= self.FULL_SCAN_FILES or time.monotonic() - self._full_at >= self.FULL_SCAN_S:
            return False
        try:
            folder_key = os.stat(self.store.folder).st_mtime_ns
        except OSError:
            return False
        return folder_key == self._folder_key and all(seen.handled for seen in self._seen.values())

    def poll_once(self) -> None:
        """One scan (stat only), then the loads it found due, each on its own: an entry
        that cannot be read is rejected once and never holds up the others."""
        if self._quiet():
            return
        store = self.store
        try:
            self._folder_key = os.stat(store.folder).st_mtime_ns   # before listing: a change during it shows
        except OSError:
            self._folder_key = None
        self._full_at = time.monotonic()
        found = folder_io.scan(store.folder, store.max_file_bytes)
        now, due = time.monotonic(), []
        for adapter_id, entry in found.items():
            seen = self._seen.get(adapter_id)
            if seen is None or seen.entry.key != entry.key:
                renamed_in = seen is None or seen.entry.inode != entry.inode
                seen = self._seen[adapter_id] = _FileSeen(entry, now, renamed_in)
            if seen.handled:
                continue
            settled = now - seen.since >= self.settle_s and seen.since < now
            still = now - seen.since >= self.unsigned_settle_s and seen.since < now
            if adapter_id == BASE_ID or entry.problem:
                seen.handled = True
                store.reject(adapter_id, entry.path, entry.problem or RESERVED)
            elif seen.unsigned and not still:
                continue    # an unsigned in-place write: not read again before it has held still
            elif settled or (seen.new_inode and not seen.tried):
                due.append((adapter_id, seen, settled, seen.new_inode or still))
        due.sort(key=lambda d: d[1].entry.key[1])   # smallest first: a big file delays no small one
        for adapter_id, seen, settled, unsigned_ok in due:
            # A renamed-in file is complete: it loads at once. A failure before the file
            # has settled may be a copy in progress, so it is only reported once settled.
            # Each load runs on the loader, after the loads that requests wait for.
            if self._stop.is_set():
                return
            seen.tried = True
            try:
                store.publish_scanned(adapter_id, seen.entry.path, quiet=not settled, expect_key=seen.entry.key,
                                      unsigned_ok=unsigned_ok)
                seen.handled = True
            except folder_io.Changed:
                pass  # written to while read: a later scan sees the new stat
            except Unsigned:
                seen.unsigned = True
            except AdapterRejected:
                seen.handled = settled
        for adapter_id in [a for a in self._seen if a not in found]:
            del self._seen[adapter_id]
            store.remove(adapter_id)

    def start(self) -> None:
        self._thread = threading.Thread(target=self._watch, name="adapter-watcher", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)

    def _watch(self) -> None:
        last_error = ""
        while not self._stop.wait(self.poll_s):
            try:
                self.poll_once()
                last_error = ""
            except Exception as exc:  # the watcher must outlive any one bad file system moment
                if self._stop.is_set():
                    return            # (a load the stopping loader did not run)
                reason = one_line(f"{type(exc).__name__}: {exc}")
                if reason != last_error:   # reported when it starts, not every scan
                    self.store.on_event({"event": "watcher_error", "reason": reason})
                last_error = reason
