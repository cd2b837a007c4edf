"""Cost estimates for ``auxrl submit --dry-run``: CPU-hours from throughput measured on this project's
machines, and each trial's memory and checkpoint size (what Ray is asked to reserve for it).

RATES holds training env steps/s at 1 torch thread on every paper environment, as printed by
``benchmarks/throughput.py --rates`` into benchmarks/results/rates.json, for each kind of CPU they were
measured on (the same code runs
at different speeds per kind: bf16 gained 1.7x on an AMD EPYC and 5-10% on an Intel Xeon with AMX).
A machine of another kind borrows the first kind's rates, and the estimate says so; an environment
not in the table is assumed to train at HalfCheetah's rate, and the estimate says that too.
"""

from __future__ import annotations

import json
import math
import statistics
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from workers.agents import AGENTS
from workers.config import TrialConfig
from workers.cpu import cpu_isa, cpu_model

Rates = dict[tuple[str, str, bool, bool], float]
"""(env, algo, uses OFENet, HER) -> training env steps/s, 1 thread, batch 256 (HER: her_config's), the
Table 1 OFENet defaults, the default path (precision auto)."""


@dataclass(frozen=True)
class MeasuredRates:
    kind: str
    """The CPU kind (``cpu_kind``) the rates hold for."""
    machine: str
    """Where and how they were measured, for the estimate's note."""
    rates: Rates


RATES_FILE = Path(__file__).resolve().parents[2] / "benchmarks" / "results" / "rates.json"
RATES_FORMAT = 1


def load_rates(path: Path = RATES_FILE) -> tuple[MeasuredRates, ...]:
    """Every CPU kind's measured rates in the data file (auxrl's own agents', each under its name); the rates a
    registration brings (``register_agent(rates=...)``, a plugin's) are added where they are read
    (``measured_rates``)."""
    try:
        doc = json.loads(path.read_text())
        if doc.get("format") != RATES_FORMAT:
            raise ValueError(f"format {doc.get('format')!r}, not {RATES_FORMAT}")
        kinds = [(k["kind"], k["machine"], k["rates"]) for k in doc["kinds"]]
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise RuntimeError(f"auxrl's measured rates ({path}) cannot be read: {err}") from None
    out = []
    for kind, machine, by_agent in kinds:
        table = {(env, algo, bool(ofenet), bool(her)): float(rate)
                 for algo, rows in by_agent.items() for env, ofenet, her, rate in rows}
        out.append(MeasuredRates(kind, machine, table))
    return tuple(out)


RATES: tuple[MeasuredRates, ...] = load_rates()
FALLBACK_ENV = "HalfCheetah-v5"


def cpu_kind(model: str | None = None, isa: str | None = None) -> str:
    """A CPU's kind, as rates are keyed: its vendor and family (``AMD EPYC``, ``Intel Xeon``, else the
    model name) and its bf16 ISA, e.g. ``Intel Xeon / amx_bf16``; this machine's by default."""
    model = cpu_model() if model is None else model
    isa = cpu_isa() if isa is None else isa
    words = model.replace("(R)", "").replace("(TM)", "").split()
    family = " ".join(words[:2]) if words[:1] in (["AMD"], ["Intel"]) else model
    return f"{family} / {isa}"


def on_kind(cpu_model: str | None, cpu_isa: str | None, kind: str | None = None) -> bool:
    """Whether a run computed on a CPU of ``kind`` (this machine's by default), as its params say; a run that
    recorded no CPU (made before the params) counts as this kind's. Which runs a pace is measured over."""
    return not cpu_model or cpu_kind(cpu_model, cpu_isa or "") == (cpu_kind() if kind is None else kind)


def pace(ratios: Iterable[float]) -> float | None:
    """A grid's pace: the median of its runs' measured / benchmarked training rates (finite and positive ones),
    of runs that did not diverge (the callers' part; the dry run, pricing this machine, reads only runs of its
    CPU kind: ``on_kind``); None without any. The one rule of the status's ETA and the dry run's hours."""
    usable = sorted(r for r in ratios if math.isfinite(r) and r > 0)
    return float(statistics.median(usable)) if usable else None


def measured_rates(kind: str | None = None) -> tuple[MeasuredRates, bool]:
    """The rates of ``kind`` (this machine's by default), or the first kind's, borrowed (False)."""
    kind = cpu_kind() if kind is None else kind
    measured, own = next(((m, True) for m in RATES if m.kind == kind), (RATES[0], False))
    brought = {(env, name, ofenet, her): rate for name, agent in AGENTS.items()
               for (env, ofenet, her), rate in agent.rates.get(measured.kind, {}).items()}
    return (MeasuredRates(measured.kind, measured.machine, {**measured.rates, **brought}) if brought else measured), own


def rates_note(kind: str | None = None) -> str:
    """Where the estimate's rates come from, in words: measured on this CPU kind, or borrowed."""
    kind = cpu_kind() if kind is None else kind
    measured, own = measured_rates(kind)
    if own:
        return f"steps/s measured by benchmarks/throughput.py --rates on {measured.machine}"
    return (f"steps/s borrowed: none measured on this CPU kind ({kind}); these are {measured.kind}'s, measured on "
            f"{measured.machine} (run benchmarks/throughput.py --rates here to measure)")


def steps_per_sec(cfg: TrialConfig, kind: str | None = None) -> tuple[float, bool]:
    """Measured training rate for the trial's (env, algo, OFENet or not, HER or not) on this CPU kind
    (or borrowed, ``rates_note``); False if assumed.

    Any OFENet task, a weighted combination included, trains at the OFENet rate (the head's few extra
    outputs cost nothing measurable). An agent without a measured rate (a plugin's) is priced as the agent
    its registration names (``priced_as``), else at the slowest measured agent of the same env and OFENet
    use, and marked as assumed (``priced_as`` says which)."""
    table = measured_rates(kind)[0].rates
    rate = table.get((cfg.resolved_env, cfg.algo, cfg.uses_ofenet, cfg.her))
    if rate is not None:
        return rate, True
    algo = priced_as(cfg.algo, kind)
    for env, her in ((cfg.resolved_env, cfg.her), (FALLBACK_ENV, False)):
        rates = [r for (e, _, ofenet, h), r in table.items() if (e, ofenet, h) == (env, cfg.uses_ofenet, her)]
        if rates:
            return table.get((env, algo, cfg.uses_ofenet, her), min(rates)), False
    raise AssertionError("the fallback environment has measured rates")


def measured_agent(algo: str, kind: str | None = None) -> bool:
    """Whether ``algo`` has rates of its own in this CPU kind's table."""
    return any(a == algo for (_, a, _, _) in measured_rates(kind)[0].rates)


def priced_as(algo: str, kind: str | None = None) -> str:
    """The agent whose rates price ``algo``'s trials (on CPU ``kind``, this machine's by default): itself, or the
    one its registration names."""
    agent = AGENTS.get(algo)
    return agent.priced_as if agent is not None and agent.priced_as and not measured_agent(algo, kind) else algo


def trial_seconds(cfg: TrialConfig) -> float:
    return cfg.steps / steps_per_sec(cfg)[0]


def estimate_cpu_hours(trials: Iterable[TrialConfig]) -> tuple[float, list[str]]:
    seconds, guessed, agents = 0.0, set(), set()
    for cfg in trials:
        rate, measured = steps_per_sec(cfg)
        if not measured_agent(cfg.algo):
            agents.add(cfg.algo)
        elif not measured:
            guessed.add(cfg.resolved_env)
        seconds += cfg.steps / rate
    notes = [f"{env}: not measured, assumed to train at {FALLBACK_ENV}'s rate" for env in sorted(guessed)]
    for algo in sorted(agents):
        like = priced_as(algo)
        notes.append(f"{algo}: no rates measured, priced as {like}'s" if like != algo else
                     f"{algo}: no rates measured, priced as the slowest measured agent of each env")
    return seconds / 3600, notes


# --- memory and storage ------------------------------------------------------------------------
GIB = 2**30
# A trial worker's own RSS before its replay buffer fills (Python, torch, MuJoCo, the Ray worker):
# 610 MB measured here for a HalfCheetah TD3+OFENet trial holding 10 MB of transitions (`ps`, Ray worker).
PROCESS_BYTES = 600 * 2**20
FLOAT = 4
KEEP_CHECKPOINTS = 2  # per trial, as Tune keeps them: the newest and the one before (a crash mid-write loses neither)


@dataclass(frozen=True)
class Footprint:
    """What one trial holds and writes, in bytes."""

    buffer: int
    """The replay buffer once filled: min(buffer_size, steps) transitions, each observation stored once."""
    model: int
    """Networks, their targets and Adam's two moments per trained parameter."""
    segment: int
    """The transitions added between two checkpoints: what each checkpoint writes of the buffer."""

    @property
    def checkpoint(self) -> int:
        """Bytes one checkpoint writes: the new segment and the whole model state."""
        return self.segment + self.model

    @property
    def storage(self) -> int:
        """Checkpoint storage the trial holds: its buffer's segments (one interval more for the older of
        the KEEP kept checkpoints) and the model state of each kept checkpoint."""
        return self.buffer + self.segment + KEEP_CHECKPOINTS * self.model

    @property
    def peak(self) -> int:
        """RAM at a checkpoint: the process, the buffer, the model and the copy ``state_dict()`` makes of
        the model and the new segment (never of the filled buffer)."""
        return PROCESS_BYTES + self.buffer + 2 * self.model + self.segment


def transition_bytes(obs_dim: int, act_dim: int, *, her: bool) -> int:
    """One stored transition: its observation (once), action, reward, terminated, truncated, a final-
    observation flag (1 byte) and, for HER, the index of its episode's end (8 bytes)."""
    return (obs_dim + act_dim + 3) * FLOAT + 1 + (8 if her else 0)


def model_bytes(cfg: TrialConfig, obs_dim: int, act_dim: int, target_dim: int) -> int:
    """Parameters of the nets the trial builds (on torch's meta device, without its env or buffer): trained
    ones three times (weights and Adam's two moments), targets once."""
    import torch

    from workers.learners import build_learners

    def count(module: torch.nn.Module | torch.Tensor) -> int:
        return module.numel() if isinstance(module, torch.Tensor) else sum(p.numel() for p in module.parameters())

    with torch.device("meta"):  # shapes only: no memory, no initialisation (orthogonal init's QR took seconds)
        learners = build_learners(cfg.model_copy(update={"compile": False}), obs_dim, act_dim, target_dim, "meta")
    trained = {*learners.agent.trained(), "ofenet"}
    floats = sum((3 if name in trained else 1) * count(m) for name, m in learners.modules().items())
    return floats * FLOAT


def footprint(cfg: TrialConfig, obs_dim: int, act_dim: int, target_dim: int, checkpoint_every: int) -> Footprint:
    per = transition_bytes(obs_dim, act_dim, her=cfg.her)
    capacity = min(cfg.buffer_size, cfg.steps)
    return Footprint(buffer=capacity * per, model=model_bytes(cfg, obs_dim, act_dim, target_dim),
                     segment=min(checkpoint_every, capacity) * per)


def gib(n: float) -> str:
    return f"{n / GIB:.2f} GiB" if n >= GIB / 10 else f"{n / 2**20:.0f} MiB"
