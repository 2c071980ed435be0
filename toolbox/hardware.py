"""What the CPU can compute quickly: whether bfloat16 is native here.

bf16 matmuls are fast only where the hardware has them: AVX-512 BF16 or AMX on x86 CPUs,
and CUDA devices. On an AVX2-only CPU PyTorch emulates them, many times slower than
float32 (a paper-preset served step: results/serve_paper). Choices that default to bf16 ask
this first.
"""
from __future__ import annotations

import torch


def native_bf16(device: torch.device | str = "cpu") -> bool:
    """True where bfloat16 matmuls run in hardware on `device` (CUDA, or a CPU with AVX-512 BF16 / AMX)."""
    if torch.device(device).type == "cuda":
        return True
    probes = (getattr(torch.cpu, "_is_avx512_bf16_supported", None), getattr(torch.cpu, "_is_amx_tile_supported", None))
    return any(probe() for probe in probes if probe is not None)


def cpu_model() -> str:
    """The CPU's model name (/proc/cpuinfo), for benchmark records: figures differ by machine."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    import platform

    return platform.processor() or "unknown"
