"""What a grid asks for before it runs: the trial table, each trial's memory and checkpoint footprint
(once per distinct cell), the resources no node has (refused with the numbers), and ``--dry-run``."""

from __future__ import annotations

import logging
import os
import sys
from collections.abc import Iterable
from itertools import islice
from pathlib import Path
from typing import Any

import ray

from orchestrator.rules.costs import (
    GIB,
    KEEP_CHECKPOINTS,
    Footprint,
    cpu_kind,
    estimate_cpu_hours,
    footprint,
    gib,
    rates_note,
    trial_seconds,
)
from orchestrator.rules.errors import SubmitError
from orchestrator.rules.shards import Shard, partition
from orchestrator.rules.spec import GridSpec
from workers.config import TrialConfig, checkpoint_interval
from workers.envs import env_info
from workers.records import her_text

log = logging.getLogger("auxrl")


def trial_table(spec: GridSpec, trials: list[TrialConfig] | None = None) -> list[dict[str, Any]]:
    rows = []
    for cfg in spec.trials() if trials is None else trials:
        rows.append({"key": cfg.key, "env": cfg.env, "algo": cfg.algo, "aux": cfg.aux, "seed": cfg.seed,
                     "her": cfg.her, "steps": cfg.steps, "warmup": cfg.warmup,
                     "ofenet": f"{cfg.ofenet_layers}x{cfg.ofenet_units}" if cfg.uses_ofenet else "-",
                     "preset": cfg.preset or "none", "eval_episodes": cfg.eval_episodes, "score": cfg.score_name})
    return rows


def footprints(spec: GridSpec, trials: list[TrialConfig] | None = None) -> dict[str, Footprint]:
    """Each trial's memory and checkpoint size (orchestrator.rules.costs) from its env's dims: computed once per
    distinct config but for the seed (a cell's seeds share it), so a large grid answers in seconds."""
    out: dict[str, Footprint] = {}
    by_config: dict[str, Footprint] = {}
    for cfg in spec.trials() if trials is None else trials:
        unseeded = cfg.model_copy(update={"seed": 0}).model_dump_json()
        if unseeded not in by_config:
            info = env_info(cfg.env, cfg.make_kwargs)
            by_config[unseeded] = footprint(cfg, info.obs_dim, info.act_dim, cfg.target_dim(info),
                                            checkpoint_interval(cfg, spec.execution.checkpoint_every))
        out[cfg.key] = by_config[unseeded]
    return out


SHARED_REQUEST_SLACK = 0.10
"""A trial's memory request may be raised by this fraction of it to equal a larger one (``memory_requests``)."""


def memory_requests(spec: GridSpec) -> dict[str, int]:
    """Bytes of RAM Ray reserves for each trial: resources.memory (GiB) when the spec sets it, else its peak,
    raised to the next larger trial's request where that is within ``SHARED_REQUEST_SLACK`` of it.

    Tune reuses a finished trial's actor (its worker process, torch and MuJoCo imported) only for a trial
    with the same resource request. Peaks differ by a few MB between a grid's cells (606.2 MiB for Pendulum
    TD3, 606.4 for SAC + fsp), so every cell started its own worker processes: 12 for 16 trials of 8 cells.
    Within 10%, the larger request is shared."""
    if spec.resources.memory:
        return {cfg.key: int(spec.resources.memory * GIB) for cfg in spec.trials()}
    peaks = {key: f.peak for key, f in footprints(spec).items()}
    out: dict[str, int] = {}
    shared = None
    for key, peak in sorted(peaks.items(), key=lambda item: -item[1]):
        if shared is None or peak * (1 + SHARED_REQUEST_SLACK) < shared:
            shared = peak
        out[key] = shared
    return {key: out[key] for key in peaks}


def longest_first(trials: Iterable[TrialConfig]) -> list[TrialConfig]:
    """The order the driver hands trials to Tune: longest first by the measured rates (orchestrator/rules/costs.py),
    so that a grid's makespan is close to total work / workers instead of ending on one long trial."""
    return sorted(trials, key=lambda cfg: -trial_seconds(cfg))


def wall_clock_seconds(trials: Iterable[TrialConfig], slots: int, cpus: float | None = None) -> float:
    """The grid's makespan with ``slots`` trials at once, each started as a slot frees up, longest first.

    A trial runs one torch thread, so it goes at one core at most; with more trials running than ``cpus``
    (a fractional ``resources.cpu``: 4 trials at 0.5 CPU on 2 cores) they share the cores evenly, and the
    others speed up as one ends. ``cpus`` defaults to ``slots``: a core per trial."""
    cores = float(cpus if cpus is not None else slots)
    waiting = iter(sorted(map(trial_seconds, trials), reverse=True))  # longest first; seconds at one core each
    running: list[float] = []
    now = 0.0
    while True:
        running += islice(waiting, max(1, slots) - len(running))
        if not running:
            return now
        speed = min(1.0, cores / len(running))  # each running trial's share of a core
        first = min(running)
        now += first / speed
        running = [left - first for left in running if left - first > 1e-9 * max(first, 1.0)]


def cluster_cpus(address: str | None) -> tuple[int, str]:
    """The CPUs the grid would run on, and where that number comes from: the Ray cluster at ``address``
    (connected to briefly, nothing started on it), else this machine."""
    local = os.cpu_count() or 1
    if not address:
        return local, f"this machine's {local} CPUs"
    try:
        ray.init(address=address, include_dashboard=False, log_to_driver=False, logging_level=logging.ERROR)
        try:
            cpus = int(ray.cluster_resources().get("CPU", 0))
        finally:
            ray.shutdown()
    except Exception as err:  # unreachable, refused token: the estimate still answers, for this machine
        first = str(err).strip().splitlines()[0][:120] if str(err).strip() else type(err).__name__
        return local, f"this machine's {local} CPUs (the Ray cluster at {address} did not answer: {first})"
    return max(cpus, 1), f"the {cpus} CPUs of the Ray cluster at {address}"


def _duration(seconds: float) -> str:
    hours = seconds / 3600
    if hours >= 48:
        return f"{hours / 24:.1f} days"
    return f"{hours:.1f} h" if hours >= 1 else f"{seconds / 60:.0f} min"


def print_dry_run(spec: GridSpec, out=None, *, per_trial: bool = False, cpus: int | None = None,
                  cpus_from: str = "", shard: Shard | None = None, tracking_uri: str | None = None,
                  reuse_from: str | None = None) -> None:
    """The grid (or one ``shard`` of it) before it runs: a row per cell (env x algo x her x task: its seeds share
    everything else), or per trial with ``per_trial``; the trial count, env steps and CPU-hours; the wall-clock
    time on ``cpus`` CPUs (``cpus_from`` says whose); the largest trial's memory and the checkpoint storage.
    ``reuse_from``: the baseline trials that grid's runs would give (tracking.reuse) are said, and not priced."""
    out = out or sys.stdout
    pace = store_pace(spec, tracking_uri)
    scale = 1.0 / pace.ratio if pace else 1.0  # the store's measured pace on this CPU kind, where it has one
    trials = shard.trials(spec.trials()) if shard else spec.trials()
    if reuse_from:
        from orchestrator.tracking.reuse import plan_reuse
        from orchestrator.tracking.uri import resolve_tracking_uri

        reuse = plan_reuse(reuse_from, trials, tracking_uri=resolve_tracking_uri(tracking_uri or spec.tracking.uri))
        print("\n".join(reuse.lines()) + "\n", file=out)
        trials = [cfg for cfg in trials if cfg.key not in reuse.taken]
        if not trials:
            print("nothing left to run: every trial is taken", file=out)
            return
    if shard:
        print(f"shard {shard.label} of grid {spec.name}: {len(trials)} of its {len(spec.trials())} trials "
              f"(the same on every machine: orchestrator/rules/shards.py)\n", file=out)
    rows = trial_table(spec, trials)
    prints = footprints(spec, trials)
    configs = {cfg.key: cfg for cfg in trials}
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["key"],) if per_trial else (r["env"], r["algo"], r["her"], r["aux"]), []).append(r)
    lines = []
    for members in groups.values():
        r, f = members[0], prints[members[0]["key"]]
        hours = scale * sum(trial_seconds(configs[m["key"]]) for m in members) / 3600
        lines.append([r["env"], r["algo"], r["aux"], r["seed"] if per_trial else len(members), her_text(r["her"]),
                      r["steps"], r["warmup"], r["ofenet"], r["preset"], r["eval_episodes"], r["score"], gib(f.peak),
                      gib(f.checkpoint), f"{hours:.{1 if hours >= 10 else 2}f}"])
    header = ["env", "algo", "aux", "seed" if per_trial else "seeds", "her", "steps", "warm-up", "ofenet", "preset",
              "eval eps", "score", "peak RAM", "per ckpt", "CPU-h"]
    left = {"env", "algo", "aux", "her", "preset", "score"}  # names read left-aligned, numbers right-aligned
    widths = [max(len(str(v)) for v in column) for column in zip(header, *lines, strict=True)]
    for line in (header, *lines):
        print(" ".join(f"{v!s:<{w}}" if name in left else f"{v!s:>{w}}"
                       for name, v, w in zip(header, line, widths, strict=True)).rstrip(), file=out)
    if not per_trial:
        print(f"({len(groups)} rows, one per cell: env x algo x her x task, its seeds together; --trials for a row "
              "per trial)", file=out)
    total = sum(r["steps"] for r in rows)
    hours, notes = estimate_cpu_hours(trials)
    hours *= scale
    at = (f"{rates_note()}, x {pace.ratio:.2f}: the pace {pace.runs} trial runs of this store ({pace.uri}) "
          f"measured on this CPU kind ({cpu_kind()}), the median of their last training rate over those rates"
          if pace else f"{rates_note()}; no run of this store measured a rate on this CPU kind")
    unit = "trial-hours at the pace measured here" if pace else "CPU-hours at 1 core per trial"
    print(f"\n{len(rows)} trials, {total:,} env steps in all, about {hours:,.1f} {unit} ({at})", file=out)
    for note in [*notes, *unpriced(spec, trials)]:
        print(f"  note: {note}", file=out)
    cpus = cpus or os.cpu_count() or 1
    per = spec.resources.cpu or 1
    slots = max(1, int(cpus // per))
    capped = bool(spec.execution.max_concurrent) and spec.execution.max_concurrent < slots
    if capped:
        slots = spec.execution.max_concurrent
    slots = min(slots, len(configs))  # no more at once than the grid has trials (0.25 CPU each: 8 slots on 2 cores)
    longest = scale * max(trial_seconds(cfg) for cfg in configs.values())
    wall = scale * wall_clock_seconds(configs.values(), slots, cpus)
    shared = slots > cpus  # more trials at once than cores: they share them, each slower than alone
    print(f"wall clock: about {_duration(wall)} on {cpus_from or f'{cpus} CPUs'} "
          f"({slots} trials at once{' (execution.max_concurrent)' if capped else f' at {per:g} CPU each'}"
          f"{f', sharing the {cpus} cores' if shared else ''}, longest first as the driver schedules them; the "
          f"longest trial alone on a core {_duration(longest)}), at the rates above; "
          "--cpus N for another count", file=out)
    largest_key = max(prints, key=lambda k: prints[k].peak)
    largest = prints[largest_key]
    asked = f"resources.memory {spec.resources.memory:g} GiB per trial" if spec.resources.memory else \
        "each trial's peak"
    print(f"memory: largest trial peak {gib(largest.peak)} ({largest_key}: buffer {gib(largest.buffer)}, model "
          f"{gib(largest.model)} with Adam state, the process); Ray reserves {asked}", file=out)
    print(f"checkpoints: each writes the transitions since the last one and the model state (the largest trial "
          f"{gib(largest.checkpoint)}); storage for the grid {gib(sum(f.storage for f in prints.values()))} "
          f"({len(prints)} trials: buffer segments once, model state x {KEEP_CHECKPOINTS} kept checkpoints) under "
          f"{spec.storage_root}", file=out)


def evaluation_steps(trials: Iterable[TrialConfig]) -> int:
    """Env steps the trials' evaluations roll out: each evaluation (every eval_every steps, and at step 0) runs
    eval_episodes episodes of at most the env's time limit (1,000 where it sets none)."""
    import gymnasium as gym

    horizon: dict[str, int] = {}
    total = 0
    for cfg in trials:
        if cfg.resolved_env not in horizon:
            try:
                horizon[cfg.resolved_env] = gym.spec(cfg.resolved_env).max_episode_steps or 1000
            except Exception:  # a plugin's env not registered in this process
                horizon[cfg.resolved_env] = 1000
        total += (cfg.steps // cfg.eval_every + 1) * cfg.eval_episodes * horizon[cfg.resolved_env]
    return total


def unpriced(spec: GridSpec, trials: list[TrialConfig]) -> list[str]:
    """What the hours above leave out, said where it matters: evaluation, and a GPU this machine lacks."""
    notes = []
    rollout, trained = evaluation_steps(trials), sum(cfg.steps for cfg in trials)
    if rollout:
        notes.append(f"evaluation is not in these hours: {rollout:,} env steps of policy rollouts "
                     f"({rollout / max(trained, 1):.1f}x the training steps; eval_episodes x episodes of up to the "
                     "env's time limit, every eval_every steps), unmeasured; it adds most where evaluations are "
                     "frequent and long (SAC's 100 episodes)")
    if spec.resources.gpu and not any(Path("/dev").glob("nvidia[0-9]*")):
        notes.append(f"resources.gpu {spec.resources.gpu:g}: this machine has no NVIDIA GPU; the hours are CPU "
                     "rates, and a local Ray here cannot start these trials (--address a cluster with GPUs)")
    return notes


def print_shards(spec: GridSpec, count: int, out=None, *, cpus: int | None = None, cpus_from: str = "",
                 tracking_uri: str | None = None) -> None:
    """``--dry-run --shards N``: each part's trials, CPU-hours and wall clock on ``cpus`` CPUs, and how even the
    partition is (its prices are machine-independent: orchestrator.rules.shards; the hours are this machine's)."""
    out = out or sys.stdout
    pace = store_pace(spec, tracking_uri)
    scale = 1.0 / pace.ratio if pace else 1.0
    trials = spec.trials()
    by_key = {cfg.key: cfg for cfg in trials}
    cpus = cpus or os.cpu_count() or 1
    slots = max(1, int(cpus // (spec.resources.cpu or 1)))
    if spec.execution.max_concurrent:
        slots = min(slots, spec.execution.max_concurrent)
    lines, exact = [], []
    for index, keys in enumerate(partition(trials, count), start=1):
        part = [by_key[k] for k in keys]
        hours = scale * sum(trial_seconds(c) for c in part) / 3600
        wall = scale * wall_clock_seconds(part, slots, cpus) if part else 0.0
        cells = len({c.cell for c in part})
        exact.append(hours)
        lines.append((f"{index}/{count}", len(part), cells, f"{hours:.2f}", _duration(wall) if part else "-"))
    header = ("shard", "trials", "cells", "CPU-h", "wall clock")
    widths = [max(len(str(v)) for v in column) for column in zip(header, *lines, strict=True)]
    for line in (header, *lines):
        print(" ".join(f"{v!s:>{w}}" for v, w in zip(line, widths, strict=True)), file=out)
    empty = sum(line[1] == 0 for line in lines)
    mean = sum(exact) / count
    print(f"\n{len(trials)} trials in {count} shards (longest first onto the lightest, priced at one CPU kind's rates "
          f"so every machine makes the same parts); the largest part {max(exact) / mean if mean else 1:.2f}x the mean"
          f"{f'; {empty} parts empty: more shards than trials' if empty else ''}", file=out)
    at = f"x {pace.ratio:.2f}, the pace this store measured on this CPU kind" if pace else "no pace measured here"
    print(f"hours at {rates_note()} ({at}); wall clock with {slots} trials at once on {cpus_from or f'{cpus} CPUs'}; "
          f"run one with: auxrl submit SPEC --shard K/{count}", file=out)


def store_pace(spec: GridSpec, tracking_uri: str | None = None):
    """The pace the grid's tracking store (``tracking_uri``, else the spec's, else the default) measured on this
    CPU kind (readback.measured_pace), or None."""
    from orchestrator.tracking.readback import measured_pace
    from orchestrator.tracking.uri import resolve_tracking_uri

    try:
        return measured_pace(resolve_tracking_uri(tracking_uri or spec.tracking.uri), cpu_kind())
    except Exception as err:  # an unreadable store prices nothing: the dry run still answers
        log.debug("dry run: no measured pace (%s)", err)
        return None


def check_resources_fit(spec: GridSpec, requests: dict[str, int]) -> None:
    """Refuse a grid whose trials ask for more CPUs, GPUs or memory than the largest node of the Ray
    cluster has (Tune would wait for them forever), with the numbers."""

    nodes = [n.get("Resources", {}) for n in ray.nodes() if n.get("Alive")]
    cpu, gpu = (max((n.get(name, 0) for n in nodes), default=0) for name in ("CPU", "GPU"))
    where = "the largest node of the Ray cluster offers"
    if spec.resources.cpu > cpu:
        raise SubmitError(f"resources.cpu: each trial asks {spec.resources.cpu:g} CPUs; {where} {cpu:g}")
    if spec.resources.gpu > gpu:
        raise SubmitError(f"resources.gpu: each trial asks {spec.resources.gpu:g} GPUs; {where} {gpu:g}")
    largest = max((n.get("memory", 0) for n in nodes), default=0)
    key = max(requests, key=requests.get)
    if largest and requests[key] > largest:
        field = "resources.memory: " if spec.resources.memory else ""
        raise SubmitError(f"{field}trial {key} needs {gib(requests[key])} of RAM and {where} {gib(largest)}: lower "
                          f"train.buffer_size, set resources.memory, or add a larger node")


def machine_ram() -> int:
    """Bytes of RAM this machine has (what a trial run here, alone or on a local Ray, may use at most)."""
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def check_trial_fits_here(cfg: TrialConfig) -> None:
    """``auxrl run``'s check before its trial allocates anything: the trial's peak memory (orchestrator.rules.costs,
    from its env's dims, as ``submit`` reckons it) against this machine's RAM, refused with the numbers."""
    info = env_info(cfg.env, cfg.make_kwargs)
    need = footprint(cfg, info.obs_dim, info.act_dim, cfg.target_dim(info), checkpoint_interval(cfg)).peak
    if need > (ram := machine_ram()):
        raise SubmitError(f"the trial needs {gib(need)} of RAM (its replay buffer of {cfg.buffer_size:,} transitions "
                          f"and its networks) and this machine has {gib(ram)}: lower --buffer-size")


def check_local_resources(spec: GridSpec, requests: dict[str, int]) -> None:
    """Before a local Ray starts: a trial that asks for more CPUs, GPUs or memory than this machine has."""
    import torch

    cpus, gpus = os.cpu_count() or 1, torch.cuda.device_count()
    ram = machine_ram()
    key = max(requests, key=requests.get)
    if requests[key] > ram:
        field = "resources.memory: " if spec.resources.memory else ""
        raise SubmitError(f"{field}trial {key} needs {gib(requests[key])} of RAM; this machine has {gib(ram)}")
    if spec.resources.cpu > cpus:
        raise SubmitError(f"resources.cpu: each trial asks {spec.resources.cpu:g} CPUs; this machine has {cpus} "
                          "(a local Ray; --address / $RAY_ADDRESS for a cluster)")
    if spec.resources.gpu > gpus:
        raise SubmitError(f"resources.gpu: each trial asks {spec.resources.gpu:g} GPUs; this machine has {gpus} "
                          "(a local Ray; --address / $RAY_ADDRESS for a cluster)")
