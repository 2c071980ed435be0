"""Make a base checkpoint and adapter files, and run a `tail-serve` process: for tests and the bench.

Real files through the real writers (policy.checkpoint.save_base, adapters.file.save_adapter)
and a real server process on a free loopback port; nothing here is a stand-in.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np


def make_base(path: Path, preset_name: str = "small", seed: int = 0, overrides: dict | None = None):
    """Write a randomly initialised base (the paper's "Random" start) of the preset with
    `overrides` (PolicyConfig fields); -> (model, fingerprint)."""
    import torch

    from policy.checkpoint import save_base
    from policy.config import preset
    from policy.model import TAILPolicy

    torch.manual_seed(seed)
    model = TAILPolicy(preset(preset_name, **(overrides or {}))).eval()
    return model, save_base(path, model)


def make_adapter(path: Path, model, base_fingerprint: str, method: str = "lora", seed: int = 1,
                 scale: float = 0.05) -> Path:
    """Write an adapter whose tensors are random (non-zero, so it changes the actions)."""
    import torch

    from adapters import AdapterConfig, AdapterSet
    from adapters.file import save_adapter

    torch.manual_seed(seed)
    aset = AdapterSet(model, AdapterConfig.from_method(method))
    with torch.no_grad():
        for name, t in aset.named_tensors().items():
            if t.requires_grad:
                t.add_(torch.randn_like(t) * scale)
    save_adapter(path, aset, base_fingerprint, suite="bench", tasks=[{"name": "t0", "instruction": "pick up the bowl"}])
    return path


FLEET_MIX = (("lora", 0.8), ("bottleneck", 0.1), ("prefix", 0.1))


def make_adapter_files(folder: Path, model, base_fingerprint: str, n: int, mix=FLEET_MIX, prefix: str = "ad",
                       seed: int = 0, scale: float = 0.05) -> list[str]:
    """Write n adapter files `<prefix><i>.safetensors` quickly, kinds in the proportions of
    `mix` (spread evenly over i); -> their ids. One adapter set per kind, fresh random
    values per file (each file differs)."""
    import torch

    from adapters import AdapterConfig, AdapterSet
    from adapters.file import save_adapter

    gen = torch.Generator().manual_seed(seed)
    sets = {method: AdapterSet(model, AdapterConfig.from_method(method)) for method, _ in mix}
    bounds, total = [], 0.0
    for method, share in mix:
        total += share
        bounds.append((total, method))
    ids = []
    for i in range(n):
        where = (i * 0.618034) % 1.0 * total          # a low-discrepancy spread of the kinds over i
        method = next(m for b, m in bounds if where < b)
        aset = sets[method]
        with torch.no_grad():
            for t in aset.named_tensors().values():
                if t.requires_grad:
                    t.copy_(torch.randn(t.shape, generator=gen) * scale)
        save_adapter(Path(folder) / f"{prefix}{i}.safetensors", aset, base_fingerprint, suite="bench",
                     tasks=[{"name": "t0", "instruction": "pick up the bowl"}])
        ids.append(f"{prefix}{i}")
    return ids


def observation(rng: np.random.Generator, image_size: int = 128) -> tuple[np.ndarray, np.ndarray]:
    images = rng.integers(0, 256, (2, image_size, image_size, 3), dtype=np.uint8)
    return images, rng.standard_normal(9).astype(np.float32)


class ServerProcess:
    """`tail-serve` as a child process; stop() sends SIGTERM and waits (the real shutdown path).
    port 0: none given (a --zenoh-config in `extra` says where it listens)."""

    def __init__(self, base: Path, adapters: Path, port: int, log_path: Path, extra: list[str] | None = None,
                 namespace: str = "tail", replica_id: str = ""):
        self.args = [sys.executable, "-m", "server.process.cli", "--base", str(base), "--adapters", str(adapters),
                     *(["--port", str(port)] if port else []), "--namespace", namespace, "--summary-s", "5",
                     *(extra or [])]
        if replica_id:
            self.args += ["--replica-id", replica_id]
        self.log_path = Path(log_path)
        self.proc: subprocess.Popen | None = None

    def start(self) -> "ServerProcess":
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        root = Path(__file__).resolve().parent.parent
        env["PYTHONPATH"] = str(root) + os.pathsep + env.get("PYTHONPATH", "")
        self._log = open(self.log_path, "w")
        self.proc = subprocess.Popen(self.args, stdout=self._log, stderr=subprocess.STDOUT, env=env, cwd=root)
        return self

    def log(self) -> str:
        return self.log_path.read_text() if self.log_path.exists() else ""

    def stop(self, timeout_s: float = 20.0) -> int:
        if self.proc is None:
            return 0
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()
        return self.proc.returncode
