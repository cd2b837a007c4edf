"""The CPU a trial runs on, from /proc/cpuinfo: its model and the ISA its matmuls run on (torch-free: the
dry run and ``auxrl status`` price trials by CPU kind without importing torch)."""

from __future__ import annotations

import platform
from functools import cache
from pathlib import Path


@cache
def _cpuinfo() -> str:
    try:
        return Path("/proc/cpuinfo").read_text()
    except OSError:
        return ""


@cache
def cpu_model() -> str:
    """The CPU's model name ("unknown" where /proc/cpuinfo does not say)."""
    for line in _cpuinfo().splitlines():
        if line.startswith("model name"):
            return line.partition(":")[2].strip()
    return platform.processor() or "unknown"


@cache
def cpu_isa() -> str:
    """The CPU's bf16 matmul hardware: ``amx_bf16`` (AMX tiles, Sapphire Rapids and later),
    ``avx512_bf16`` (AVX512-BF16 only, e.g. AMD Zen 4) or ``none``."""
    flags = set(_cpuinfo().split())
    return next((isa for isa in ("amx_bf16", "avx512_bf16") if isa in flags), "none")


def cpu_has_bf16() -> bool:
    """Whether this CPU multiplies bf16 in hardware (AVX512-BF16 or AMX): where bf16 pays on a CPU."""
    return cpu_isa() != "none"


@cache
def cpu_vector_isa() -> str:
    """The CPU's widest fp32 vector ISA: ``avx512f``, ``avx2``, ``avx`` or ``sse`` (what fp32 matmuls run on)."""
    flags = set(_cpuinfo().split())
    return next((isa for isa in ("avx512f", "avx2", "avx") if isa in flags), "sse")
