"""Where a trial computes: the torch device and the precision of its updates' matmuls, bf16 proven on the machine
it runs on (``choose_precision``)."""

from __future__ import annotations

import contextlib
import copy
import logging
import math
import os
from collections.abc import Callable
from typing import TYPE_CHECKING

import torch

from workers.cpu import cpu_has_bf16, cpu_isa, cpu_model, cpu_vector_isa
from workers.guards import Diverged, check_parameters

if TYPE_CHECKING:
    from workers.learners import Learners
    from workers.replay import Batch

log = logging.getLogger("workers.trial")


def resolve_device(name: str) -> torch.device:
    """``auto`` is CUDA when present, else the CPU; an explicit CUDA device must exist."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise RuntimeError(f"device {name!r} requested but CUDA is not available on this machine")
    return device


def machine() -> str:
    """One line naming the machine a benchmark ran on: its figures hold for that CPU kind only."""
    return (f"machine: {cpu_model()}, {os.cpu_count()} logical CPUs, vector ISA {cpu_vector_isa()}, bf16 ISA "
            f"{cpu_isa()}, torch {torch.__version__}")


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


def choose_precision(requested: str, device: torch.device, learners: Learners, probe: Callable[[], Batch]
                     ) -> tuple[str, str | None]:
    """The precision a trial's updates run in, and why ``auto`` fell back to fp32 (None if it did not).

    ``auto`` proves bf16 on the machine it runs on: two training steps of the trial's own networks on the
    batch ``probe()`` makes (workers.auxiliary.probe_batch; made only where there is bf16 to prove), in fp32 and
    in bf16 from the same weights and RNG state (a few ms to a few hundred ms), must agree
    (``precision_disagreement``). A kernel that computes garbage here (as oneDNN's AMX matmul did, oneDNN
    #5717) makes the trial train in fp32, with one warning line and the ``precision_fallback`` tag, instead of
    diverging.
    """
    precision = resolve_precision(requested, device)
    if requested != "auto" or precision != "bf16":
        return precision, None
    batch = probe()
    (fp32, _), (bf16, bf16_later) = (_probe_steps(learners, batch, p, device) for p in ("fp32", "bf16"))
    if (why := precision_disagreement(fp32, bf16, bf16_later)) is None:
        return "bf16", None
    reason = f"bf16 self-check failed on {hardware(device)['cpu_model']}: {why}"
    log.warning("precision auto: %s; training in fp32", reason)
    return "fp32", reason


def _probe_steps(learners: Learners, batch: Batch, precision: str, device: torch.device
                 ) -> tuple[dict[str, float], dict[str, float]]:
    """Two training steps in ``precision`` on the probe batch: the first step's metrics (compared with fp32:
    same weights, same batch), and the second's with a flag for finite parameters (checked for finiteness only:
    Adam's first step moves every weight by about its learning rate in the direction of its gradient's sign,
    which bf16 flips for tiny gradients, so the second step starts from other weights). The second step
    reaches TD3's actor (policy_freq 2). The trial's weights, optimiser states and RNG are left as they were."""
    agent, aux = learners.agent, learners.aux_learner
    context = update_context(precision, device)
    saved = copy.deepcopy((agent.state_dict(), aux.state_dict() if aux else None))
    steps: list[dict[str, float]] = []
    with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
        torch.manual_seed(0)
        for _ in range(2):
            with context():
                metrics = dict(aux.learn(batch)) if aux is not None else {}
                metrics |= agent.update(batch)
            steps.append({k: float(v) for k, v in metrics.items()})
        try:
            check_parameters(0, learners.modules())
            steps[1]["parameters"] = 0.0
        except Diverged:
            steps[1]["parameters"] = math.nan
    agent.load_state_dict(saved[0])
    if aux is not None:
        aux.load_state_dict(saved[1])
    for module in learners.modules().values():
        for p in [module] if isinstance(module, torch.Tensor) else module.parameters():
            p.grad = None  # as if the probe never ran
    return steps[0], steps[1]
