"""Cost estimates for ``auxrl submit --dry-run``, from throughput measured on this project's machines.

STEPS_PER_SEC holds training env steps/s at 1 torch thread, as printed by
``benchmarks/throughput.py`` (HalfCheetah-v5) and ``benchmarks/learning_pendulum.py``
(Pendulum-v1) on the 2-core Xeon development machine; see README "Benchmarks". Environments
not measured are assumed to train at HalfCheetah's rate, and the estimate says so.
"""

from __future__ import annotations

from collections.abc import Iterable

from workers.config import TrialConfig

# (env, algo, uses OFENet) -> training env steps/s, 1 thread, batch 256, Table 1 OFENet preset.
# Measured 2026-12-13 (benchmarks/results/): HalfCheetah rates are training steps only;
# Pendulum rates are whole 15k-step trials (warm-up and evaluations included), OFENet averaged
# over rwp/fsp/fsdp.
STEPS_PER_SEC: dict[tuple[str, str, bool], float] = {
    ("HalfCheetah-v5", "td3", False): 148.3,
    ("HalfCheetah-v5", "td3", True): 33.4,
    ("HalfCheetah-v5", "sac", False): 94.1,
    ("HalfCheetah-v5", "sac", True): 25.6,
    ("Pendulum-v1", "td3", False): 145.6,
    ("Pendulum-v1", "td3", True): 89.8,
    ("Pendulum-v1", "sac", False): 91.7,
    ("Pendulum-v1", "sac", True): 71.5,
}
FALLBACK_ENV = "HalfCheetah-v5"


def estimate_cpu_hours(trials: Iterable[TrialConfig]) -> tuple[float, list[str]]:
    seconds, guessed = 0.0, set()
    for cfg in trials:
        key = (cfg.resolved_env, cfg.algo, cfg.uses_ofenet)
        rate = STEPS_PER_SEC.get(key)
        if rate is None:
            guessed.add(cfg.resolved_env)
            rate = STEPS_PER_SEC[(FALLBACK_ENV, cfg.algo, cfg.uses_ofenet)]
        seconds += cfg.steps / rate
    notes = [f"{env}: not measured, assumed to train at {FALLBACK_ENV}'s rate" for env in sorted(guessed)]
    return seconds / 3600, notes
