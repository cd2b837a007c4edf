"""Where a trial computes: the torch device and the precision of its updates' matmuls."""

from __future__ import annotations

import contextlib
import math
import platform
from collections.abc import Callable
from functools import cache
from pathlib import Path

import torch


def resolve_device(name: str) -> torch.device:
    """``auto`` is CUDA when present, else the CPU; an explicit CUDA device must exist."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise RuntimeError(f"device {name!r} requested but CUDA is not available on this machine")
    return device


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


def machine() -> str:
    """One line naming the machine a benchmark ran on: its figures hold for that CPU kind only."""
    return f"machine: {cpu_model()}, bf16 ISA {cpu_isa()}, torch {torch.__version__}"


def hardware(device: torch.device) -> dict[str, str]:
    """What chose the precision, for the run's params: the CPU model and its bf16 ISA (and the GPU)."""
    out = {"cpu_model": cpu_model(), "cpu_isa": cpu_isa()}
    if device.type == "cuda":
        out["gpu_model"] = torch.cuda.get_device_name(device)
    return out


def resolve_precision(precision: str, device: torch.device) -> str:
    """``auto``: bf16 where the hardware has it (CUDA with bf16, or a CPU with AVX512-BF16/AMX), else fp32."""
    if precision != "auto":
        return precision
    if device.type == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp32"
    return "bf16" if cpu_has_bf16() else "fp32"


def update_context(precision: str, device: torch.device) -> Callable[[], contextlib.AbstractContextManager]:
    """What the training updates run under: nothing for fp32; for bf16, autocast of the matmuls to
    bf16 (weights, optimiser state and gradients stay fp32: no loss scaling is needed for bf16)."""
    if precision == "fp32":
        return contextlib.nullcontext
    return lambda: torch.autocast(device.type, dtype=torch.bfloat16)


# How far the first bf16 training step may land from the fp32 one on the same batch and weights:
# bf16 keeps 8 bits of mantissa (0.4% per rounding). Measured on an Intel Xeon with AMX, TD3/SAC x
# none/rwp/fsp/fsdp x 2 seeds on Pendulum, Hopper and HalfCheetah: at most 11% (SAC's actor loss,
# whose sampled actions go through bf16 log-stds), TD3 at most 3%. A broken kernel gives NaN or
# numbers far off; a false alarm costs speed only (the trial trains in fp32).
PROBE_RTOL, PROBE_ATOL = 0.25, 0.02


def precision_disagreement(fp32: dict[str, float], bf16: dict[str, float],
                           bf16_later: dict[str, float] | None = None) -> str | None:
    """Why bf16 cannot stand for fp32 (None when it can): a metric of the bf16 step that is not
    finite or far from the fp32 one, or a later bf16 metric (``bf16_later``) that is not finite."""
    for name, value in (bf16_later or {}).items():
        if not math.isfinite(value):
            return f"{name} is {value} in bf16 after a second step"
    for name, ref in fp32.items():
        value = bf16.get(name, math.nan)
        if not math.isfinite(value):
            return f"{name} is {value} in bf16 (fp32: {ref:.4g})"
        if abs(value - ref) > PROBE_RTOL * abs(ref) + PROBE_ATOL:
            return f"{name} is {value:.4g} in bf16, {ref:.4g} in fp32"
    return None
