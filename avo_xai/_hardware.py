"""What this machine is: the CPU model, and whether it multiplies bfloat16 in hardware."""

from __future__ import annotations

import platform
from pathlib import Path


def cpu_name() -> str:
    """The CPU model (Linux: /proc/cpuinfo, where platform.processor() is often empty)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def cpu_has_native_bf16() -> bool | None:
    """Whether this CPU multiplies bfloat16 in hardware (AMX or AVX512-BF16); None when torch
    cannot tell. Elsewhere autocast emulates bfloat16, and a training step got 13x slower
    (AMD EPYC with AVX2 only, ``benchmarks/train_bench.py``)."""
    import torch

    # torch has no public probe for these; its private ones are used where they exist
    probes = [getattr(torch.cpu, name, None) for name in ("_is_amx_tile_supported", "_is_avx512_bf16_supported")]
    probes = [p for p in probes if callable(p)]
    if not probes:
        return None
    return any(bool(p()) for p in probes)
