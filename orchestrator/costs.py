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


def steps_per_sec(cfg: TrialConfig) -> tuple[float, bool]:
    """Measured training rate for the trial's (env, algo, OFENet or not); False if assumed."""
    rate = STEPS_PER_SEC.get((cfg.resolved_env, cfg.algo, cfg.uses_ofenet))
    if rate is None:
        return STEPS_PER_SEC[(FALLBACK_ENV, cfg.algo, cfg.uses_ofenet)], False
    return rate, True


def trial_seconds(cfg: TrialConfig) -> float:
    return cfg.steps / steps_per_sec(cfg)[0]


def estimate_cpu_hours(trials: Iterable[TrialConfig]) -> tuple[float, list[str]]:
    seconds, guessed = 0.0, set()
    for cfg in trials:
        rate, measured = steps_per_sec(cfg)
        if not measured:
            guessed.add(cfg.resolved_env)
        seconds += cfg.steps / rate
    notes = [f"{env}: not measured, assumed to train at {FALLBACK_ENV}'s rate" for env in sorted(guessed)]
    return seconds / 3600, notes
