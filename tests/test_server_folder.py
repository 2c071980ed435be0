"""A messy adapter folder under load: a real tail-serve, two clients stepping, bad entries arriving.

Directories, symlink loops, FIFOs, links to /dev/zero and /etc/passwd, an oversized (sparse)
file, an adapter made for another base config with the real fingerprint copied in, and a
slow in-place overwrite: none of them may fail a request for another adapter, stop hot
swap for a good file, or keep SIGTERM from stopping the server.
"""
from __future__ import annotations

import dataclasses
import os
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from toolbox.files import atomic_copy
from server.store.store import file_fingerprint
from bench.testkit import make_adapter, make_base
from tail_client.client import PolicyError
from tests.server_fixtures import overwrite_in_place, request, served_folder

pytestmark = pytest.mark.slow
CAP_MB = 8


def _bad_entries(folder: Path, tag: str) -> list[str]:
    """The hostile entries, named <kind><tag>.safetensors; -> their adapter ids."""
    (folder / f"dir{tag}.safetensors").mkdir()
    os.symlink(f"loop{tag}b.safetensors", folder / f"loop{tag}.safetensors")
    os.symlink(f"loop{tag}.safetensors", folder / f"loop{tag}b.safetensors")
    os.mkfifo(folder / f"fifo{tag}.safetensors")
    os.symlink("/dev/zero", folder / f"zero{tag}.safetensors")
    os.symlink("/etc/passwd", folder / f"passwd{tag}.safetensors")
    with open(folder / f"big{tag}.safetensors", "wb") as f:
        f.truncate(2 << 30)  # 2 GiB, sparse
    return [f"{k}{tag}" for k in ("dir", "loop", "fifo", "zero", "passwd", "big")] + [f"loop{tag}b"]


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("folder")
    folder, spare = root / "adapters", root / "spare"
    folder.mkdir()
    spare.mkdir()
    model, fp = make_base(root / "base.safetensors")
    make_adapter(folder / "a.safetensors", model, fp, "lora", seed=1)
    make_adapter(folder / "b.safetensors", model, fp, "lora", seed=2)
    make_adapter(folder / "c.safetensors", model, fp, "lora", seed=3)
    (spare / "v2").mkdir()
    make_adapter(spare / "v2" / "c.safetensors", model, fp, "lora", seed=4)   # same id: same file size
    make_adapter(spare / "d.safetensors", model, fp, "prefix", seed=5)
    from policy.model import TAILPolicy

    other = TAILPolicy(dataclasses.replace(model.cfg, film_hidden=2 * model.cfg.film_hidden))
    make_adapter(spare / "wrong.safetensors", other, fp, "lora", seed=6)   # real fingerprint, other config
    startup_bad = _bad_entries(folder, "0")
    with served_folder(root / "base.safetensors", folder, root / "serve.log", replica_id="f0",
                       extra=["--max-adapter-file-mb", str(CAP_MB)]) as served:
        yield {"root": root, "folder": folder, "spare": spare, "client": served.client, "proc": served.proc,
               "events": served.events, "startup_bad": startup_bad}


class Stepper(threading.Thread):
    """A client stepping episodes of one adapter until stopped; counts failures."""

    def __init__(self, client, adapter: str, seed: int):
        super().__init__(daemon=True)
        self.client, self.adapter, self.rng = client, adapter, np.random.default_rng(seed)
        self.stop, self.ok, self.failures = threading.Event(), 0, []
        self.versions = set()

    def run(self):
        episode = 0
        while not self.stop.is_set():
            for step in range(10):
                try:
                    reply = self.client.act(request(self.adapter, f"{self.adapter}-ep{episode}", step, self.rng))
                    self.ok += 1
                    self.versions.add(reply.adapter_version)
                except PolicyError as exc:
                    self.failures.append(str(exc))
                time.sleep(0.01)
            episode += 1


def _rejections(events, adapter_id):
    return [e for e in list(events) if e["event"] == "rejected" and e.get("adapter_id") == adapter_id]


def _slow_write(path: Path, data: bytes, chunks: int = 8, pause_s: float = 0.06) -> None:
    """A new file written under its final name a chunk at a time (a slow copy, no rename)."""
    step = -(-len(data) // chunks)
    with open(path, "wb") as f:
        for i in range(0, len(data), step):
            f.write(data[i:i + step])
            f.flush()
            time.sleep(pause_s)


def test_messy_folder_under_load(setup):
    client, events, folder, spare, proc = (setup[k] for k in ("client", "events", "folder", "spare", "proc"))
    # entries present at start-up: each rejected once, with a reason, and start-up went on
    for adapter_id in setup["startup_bad"]:
        with pytest.raises(PolicyError, match="adapter_invalid"):
            client.act(request(adapter_id, "probe", 0, np.random.default_rng(0)))
    steppers = [Stepper(client, "a", 1), Stepper(client, "b", 2)]
    for s in steppers:
        s.start()
    time.sleep(0.5)

    new_bad = _bad_entries(folder, "1")
    atomic_copy(spare / "wrong.safetensors", folder / "b.safetensors")     # replaces b: must be refused
    c_old, c_new = (folder / "c.safetensors").read_bytes(), (spare / "v2" / "c.safetensors").read_bytes()
    assert len(c_old) == len(c_new)
    overwrite_in_place(folder / "c.safetensors", c_new, chunks=8, pause_s=0.06)
    _slow_write(folder / "e.safetensors", (spare / "d.safetensors").read_bytes())   # a slow cp, no rename
    time.sleep(0.2)
    dropped = time.monotonic()
    atomic_copy(spare / "d.safetensors", folder / "d.safetensors")
    rng = np.random.default_rng(3)
    while True:   # a good file dropped among all of that is served within 1 s
        try:
            client.act(request("d", "d-probe", 0, rng))
            break
        except PolicyError as exc:
            assert "unknown_adapter" in str(exc) and time.monotonic() - dropped < 5, exc
            time.sleep(0.02)
    served_after = time.monotonic() - dropped
    time.sleep(1.5)   # more scans: a bad entry is reported once, not every 150 ms
    for s in steppers:
        s.stop.set()
    for s in steppers:
        s.join(timeout=30)

    print(f"\nfolder abuse: a {steppers[0].ok} ok / {len(steppers[0].failures)} failed, "
          f"b {steppers[1].ok} ok / {len(steppers[1].failures)} failed; d served {served_after * 1000:.0f} ms "
          f"after its rename")
    for s in steppers:
        assert s.ok > 20 and not s.failures, s.failures[:3]
    assert steppers[1].versions == {1}                                       # the wrong-config file never served
    assert served_after < 1.0
    wrong = _rejections(events, "b")
    assert len(wrong) == 1 and "another config" in wrong[0]["reason"] and wrong[0]["serving_version"] == 1
    for adapter_id in new_bad:
        found = _rejections(events, adapter_id)
        assert len(found) == 1, (adapter_id, found)
    reasons = {e["adapter_id"]: e["reason"] for e in events if e["event"] == "rejected"}
    assert "outside the adapter folder" in reasons["passwd1"] and "root" not in reasons["passwd1"]
    assert "a directory" in reasons["dir1"] and "a FIFO" in reasons["fifo1"]
    assert "leads nowhere" in reasons["loop1"] and f"{CAP_MB} MiB" in reasons["big1"]
    # the in-place overwrite: only whole files were ever published, the last one is the new file
    published = [e for e in events if e.get("adapter_id") == "c" and e["event"] in ("loaded", "replaced")]
    whole = {file_fingerprint(c_old), file_fingerprint(c_new)}
    assert published and all(e["fingerprint"] in whole for e in published), published
    assert published[-1]["fingerprint"] == file_fingerprint(c_new)
    assert not _rejections(events, "c")
    assert not _rejections(events, "e")                                   # a slow copy is not "broken"
    assert [e["version"] for e in events if e.get("adapter_id") == "e" and e["event"] == "loaded"] == [1]
    listing = {row["id"]: row for row in client.adapters()["adapters"]}
    assert listing["c"]["fingerprint"] == file_fingerprint(c_new) and listing["d"]["version"] == 1

    start = time.monotonic()
    assert proc.stop(timeout_s=10) == 0, proc.log()[-3000:]
    stopped = time.monotonic() - start
    print(f"SIGTERM -> exit in {stopped:.2f} s")
    assert stopped < 2.0
    assert "Traceback" not in proc.log(), proc.log()[-3000:]
