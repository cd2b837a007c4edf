"""Read-back: what the dashboards (and the tuner) see of an experiment in MLflow, as plain records,
and the artifacts they attach to it. The only door from dashboards/ into the tracking store."""

from __future__ import annotations

import functools
import math
import os
import statistics
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any
from urllib.parse import urlsplit

from orchestrator.rules.errors import inert
from orchestrator.rules.scoring import RunData, score_metric
from orchestrator.rules.spec import GridSpec, SpecError, parse_spec
from orchestrator.tracking.counting import one_run_per_trial
from orchestrator.tracking.reader import Reader, reader_for
from orchestrator.tracking.store import client_for, store_error
from orchestrator.tracking.uri import (
    TrackingError,
    is_server,
    limit_http_retries,
    resolve_tracking_uri,
    sqlite_file,
    unreachable,
)
from workers.config import TrialConfig
from workers.metrics import Curve
from workers.plugins import reading_data
from workers.records import (
    ACTIVE,
    AUX_LOSS,
    AUX_TARGET_VAR,
    FAILURE_TAG,
    KIND_TAG,
    MACHINE_TAGS,
    PARENT_TAG,
    PLUGINS_TAG,
    RATE,
    REUSED_FROM_GRID_TAG,
    SCORE_TAG,
    SPEC_DIGEST_TAG,
    CellKey,
    Divergence,
    Kind,
    MachineParams,
    Status,
    cell_problem,
    diverged_step,
    is_kind,
    kind_filter,
)

RECENT_RATES = 20
"""A running trial's rate is the median of its last this many logged (every log_every steps: 20,000 steps at
the default 1,000): one interval slowed by a test run beside the grid, or sped by a pause, does not swing the
ETA by hours."""


@dataclass(frozen=True)
class RunRecord:
    """One trial run as read back from MLflow: its axes, status and scored curve."""

    run_id: str
    env: str
    algo: str
    aux: str
    seed: int
    her: bool
    status: str
    total_steps: int
    metric: str
    """The metric it is scored by (its ``score`` tag: eval/return, eval/success_any or eval/success_rate)."""
    curve: Curve | None
    steps_done: int = 0
    """Env steps it has reached (its last logged step; all of them once FINISHED)."""
    steps_per_sec: float | None = None
    """Its measured training rate (``time/steps_per_sec``: the trial logs it for intervals of training steps
    only, none during its warm-up): while it runs, the median of its last RECENT_RATES; once ended, its last."""
    warmup: int = 0
    """Its random-policy warm-up steps (param ``warmup_steps``)."""
    diverged_at: int | None = None
    """Env step at which it diverged (tag ``auxrl.diverged_at``); see ``data().diverged`` for old runs."""
    failure_reason: str | None = None
    """Why it failed (tag ``failure_reason``): "diverged at step N: <metric> is nan" for a diverged run."""
    divergence: Divergence | None = None
    """Why it diverged, as its tags say (workers.records.Divergence); None where it is not recorded so."""
    aux_loss: Curve | None = None
    """OFENet's auxiliary loss as logged (``aux/loss``, every log_every steps); None for a baseline."""
    aux_target_var: Curve | None = None
    """The loss of predicting the batch's mean target beside it (``aux/target_var``; None for runs recorded
    before it was logged): aux_loss over it is the fraction of the target OFENet does not explain."""
    parent_run_id: str | None = None
    """The grid run it belongs to (``mlflow.parentRunId``); None for a run outside any grid."""
    start_time: int = 0
    """When it started (ms since the epoch): which of several runs of one trial is the newer."""
    plugins: str | None = None
    """The plugins its trial ran with, ``module version`` each (tag ``auxrl.plugins``); None without any."""
    reused_from_grid: str | None = None
    """The grid whose run this baseline run is (``--reuse-baseline-from``, tracking.reuse); None: trained here."""
    machine: tuple[tuple[str, str], ...] = ()
    """Where and how it computed: the params of workers.records.MachineParams (``cpu_model``, ``cpu_isa``,
    ``precision_used``, ``gpu_model``) its trial logged, and the tags ``auxrl.commit`` / ``auxrl.commit_dirty``
    of the code that submitted it and ``precision_fallback`` (MACHINE_TAGS); a name it lacks (a run recorded
    before it existed) is absent."""

    @property
    def cell(self) -> CellKey:
        return CellKey(self.env, self.algo, self.her, self.aux)

    @property
    def machine_params(self) -> MachineParams:
        """Its ``machine`` params, typed."""
        return MachineParams.from_params(dict(self.machine))

    @property
    def trial(self) -> tuple[CellKey, int]:
        """Which trial of a grid it is a result of: its cell and seed (one result each)."""
        return self.cell, self.seed

    def data(self) -> RunData:
        """The run as the scorer sees it (orchestrator.rules.scoring)."""
        return RunData(key=self.run_id, env=self.env, algo=self.algo, her=self.her, aux=self.aux, seed=self.seed,
                       status=self.status, total_steps=self.total_steps, curve=self.curve, metric=self.metric,
                       diverged_at=self.diverged_at)


@dataclass(frozen=True)
class ExperimentRecord:
    experiment: str
    runs: list[RunRecord]
    parent_run_id: str | None
    spec_text: str | None
    expected: dict[tuple, int] | None = None
    """Trials per (env, algo, her, aux) in the grid's spec; None without a readable spec."""
    experiment_id: str = ""
    tracking_uri: str = ""
    left_out: tuple[str, ...] = ()
    """What ``one_run_per_trial`` left out of ``runs``, in a line each (empty: nothing, or ``all_runs``)."""
    spec_digest: str | None = None
    """The spec digest of the grid (its newest parent run's ``auxrl.spec_digest``); None without a parent."""

    @property
    def ui_base(self) -> str | None:
        """Where MLflow's UI of these runs is known to be: a tracking server serves its own (None for a
        database store, whose UI runs wherever `auxrl ui` starts it)."""
        if not is_server(self.tracking_uri):
            return None
        parts = urlsplit(self.tracking_uri)
        host = parts.hostname or ""
        host = f"[{host}]" if ":" in host else host
        # Never a login in a link: the netloc without its user and password.
        return f"{parts.scheme}://{host}{f':{parts.port}' if parts.port else ''}{parts.path.rstrip('/')}"

    def trials(self) -> list[TrialConfig] | None:
        """The grid's trials as its spec (on the parent run) describes them; None without a readable spec."""
        return spec_trials(self.spec_text)

    @property
    def max_concurrent(self) -> int:
        """The spec's ``execution.max_concurrent`` (0: as resources allow, or no readable spec)."""
        spec = grid_spec(self.spec_text)
        return spec.execution.max_concurrent if spec is not None else 0


def load_experiment(experiment: str, *, tracking_uri: str | None = None, allow_empty: bool = False,
                    all_runs: bool = False, aux_curves: bool = True) -> ExperimentRecord:
    """The auxrl trial runs of ``experiment``, one per trial of its newest grid (``one_run_per_trial``; every
    run with ``all_runs``), each with its curve (and OFENet's loss curves unless ``aux_curves`` is False), and
    the grid's parent run and spec (``allow_empty``: a grid whose trials have no run yet is a record too, not
    an error). A database store is read in a few queries (tracking.reader)."""
    uri = resolve_tracking_uri(tracking_uri)
    if error := unreachable(uri):
        raise error
    if is_server(uri):
        limit_http_retries("reader")  # fail in seconds, not after MLflow's default minutes of retries
    elif (path := sqlite_file(uri)) is not None and not path.exists():
        raise TrackingError(f"no MLflow store at {uri}")
    try:
        reader = reader_for(uri)
        experiment_id = reader.experiment_id(experiment)
        if experiment_id is None:
            names = sorted(reader.experiment_names())
            raise TrackingError(f"unknown experiment {experiment!r} in {uri}; experiments there: "
                                f"{', '.join(names) or '(none)'}")
        runs = reader.runs(experiment_id)
    except TrackingError:
        raise
    except Exception as err:  # connection refused, DNS, HTTP errors, a refused login
        raise store_error(uri, err) from None
    trials, unreadable = [], []
    for run in (r for r in runs if is_kind(r, Kind.TRIAL)):
        problem = cell_problem(run.data.tags)
        (unreadable.append(f"run {run.info.run_id[:8]}: {inert(problem)}: left out (edited in MLflow's UI? set it "
                           "back)") if problem else trials.append(run))
    if not trials and not allow_empty:
        raise TrackingError(f"experiment {experiment!r} holds no auxrl runs (runs tagged {KIND_TAG}={Kind.TRIAL})")
    parents = sorted((r for r in runs if is_kind(r, Kind.GRID)), key=lambda r: r.info.start_time)
    parent = parents[-1] if parents else None
    spec_text = reader.text(parent, "spec.yaml") if parent is not None else None  # None: an older parent
    records = _records(reader, trials, aux_curves=aux_curves)
    left_out: tuple[str, ...] = tuple(unreadable[:3]) + ((f"... and {len(unreadable) - 3} more runs whose tags "
                                                         "do not parse",) if len(unreadable) > 3 else ())
    if not all_runs:
        records, twice = one_run_per_trial(records, parents)
        left_out += twice
    return ExperimentRecord(experiment=experiment, runs=records, parent_run_id=parent.info.run_id if parent else None,
                            spec_text=spec_text, expected=expected_counts(spec_text),
                            experiment_id=experiment_id, tracking_uri=uri, left_out=left_out,
                            spec_digest=parent.data.tags.get(SPEC_DIGEST_TAG) if parent else None)


@functools.lru_cache(maxsize=8)
def grid_spec(spec_text: str | None) -> GridSpec | None:
    """The grid's spec from its parent run's ``spec.yaml`` (parsed once per text); None when unreadable."""
    if not spec_text:
        return None
    try:
        with reading_data():  # a store's spec: the plugins it names are not imported (workers.plugins)
            return parse_spec(spec_text, "spec.yaml of the parent run", check_envs=False)
    except SpecError:
        return None


def spec_trials(spec_text: str | None) -> list[TrialConfig] | None:
    spec = grid_spec(spec_text)
    return None if spec is None else spec.trials()


def expected_counts(spec_text: str | None) -> dict[tuple, int] | None:
    """Trials per (env, algo, her, aux) in a grid's spec text, or None without a readable spec."""
    trials = spec_trials(spec_text)
    if trials is None:
        return None
    counts: dict[tuple, int] = {}
    for t in trials:
        key = t.cell
        counts[key] = counts.get(key, 0) + 1
    return counts


def attach_artifacts(parent_run_id: str, directory: str | os.PathLike, *, tracking_uri: str | None = None,
                     artifact_path: str = "report") -> None:
    client_for(resolve_tracking_uri(tracking_uri)).log_artifacts(
        parent_run_id, str(directory), artifact_path)


def _records(reader: Reader, runs: Sequence[Any], *, aux_curves: bool = True) -> list[RunRecord]:
    """Trial runs as RunRecords, their histories read in one go."""
    scored = {run.info.run_id: score_metric(run.data.metrics, run.data.tags.get(SCORE_TAG)) for run in runs}
    wanted = [(run.info.run_id, name) for run in runs
              for name in (scored[run.info.run_id], *((AUX_LOSS, AUX_TARGET_VAR) if aux_curves else ()),
                           *((RATE,) if run.info.status in ACTIVE else ()))  # few: the runs running now
              if name in run.data.metrics]
    histories = reader.histories(wanted)
    return [_record(reader, run, scored[run.info.run_id], histories) for run in runs]


def _rate(history: Curve | None, last: float | None) -> float | None:
    """The median of the last RECENT_RATES finite rates of ``history`` where it was read (a running run), else
    ``last``."""
    if history is None:
        return last
    recent = [float(v) for v in history.values[-RECENT_RATES:] if math.isfinite(v) and v > 0]
    return statistics.median(recent) if recent else last


def _record(reader: Reader, run: Any, metric: str, histories: dict[tuple[str, str], Curve]) -> RunRecord:
    """One auxrl trial run as a RunRecord, with its scored curve."""
    tags, params, run_id = run.data.tags, run.data.params, run.info.run_id
    cell, seed = CellKey.from_tags(tags)
    curve = histories.get((run_id, metric))
    total = int(params.get("steps", curve.steps[-1] if curve else 0))
    done = int(curve.steps[-1]) if curve else 0
    if run.info.status == Status.FINISHED:
        done = total
    elif RATE in run.data.metrics:  # logged every log_every steps: closer to now than the last evaluation
        done = max(done, reader.last_step(run, RATE))
    aux = {name: histories.get((run_id, name)) for name in (AUX_LOSS, AUX_TARGET_VAR)}
    return RunRecord(
        aux_loss=aux[AUX_LOSS], aux_target_var=aux[AUX_TARGET_VAR],
        parent_run_id=tags.get(PARENT_TAG), start_time=int(run.info.start_time or 0),
        run_id=run_id, env=cell.env, algo=cell.algo, aux=cell.aux, seed=seed, her=cell.her, status=run.info.status,
        total_steps=total, metric=metric,
        curve=curve, steps_done=done, steps_per_sec=_rate(histories.get((run_id, RATE)), run.data.metrics.get(RATE)),
        warmup=int(params["warmup_steps"]) if params.get("warmup_steps", "").isdigit() else 0,
        diverged_at=diverged_step(tags), failure_reason=tags.get(FAILURE_TAG), divergence=Divergence.from_tags(tags),
        plugins=tags.get(PLUGINS_TAG), reused_from_grid=tags.get(REUSED_FROM_GRID_TAG),
        machine=tuple((name, value) for name, value in [*MachineParams.from_params(params)._asdict().items(),
                                                          *((t, tags.get(t)) for t in MACHINE_TAGS)]
                      if value is not None),
    )


def baseline_runs(experiment: str, cfg: TrialConfig, *, tracking_uri: str | None = None) -> list[RunData]:
    """The baseline (aux none) runs of cfg's env x algo x her group in ``experiment``, for the
    scorer's reference (``auxrl tune`` normalises its objective by it)."""
    reader = reader_for(resolve_tracking_uri(tracking_uri))
    experiment_id = reader.experiment_id(experiment)
    if experiment_id is None:
        return []
    runs = reader.runs(experiment_id)
    wanted = {**CellKey.group_filter(cfg.env, cfg.algo, cfg.her), "aux": "none"}
    baselines = [r for r in runs if is_kind(r, Kind.TRIAL) and all(r.data.tags.get(k) == v for k, v in wanted.items())]
    parents = sorted((r for r in runs if is_kind(r, Kind.GRID)), key=lambda r: r.info.start_time)
    chosen, _ = one_run_per_trial(_records(reader, baselines, aux_curves=False), parents)
    return [run.data() for run in chosen]


def log_figures(run_id: str, figures: dict[str, Any], *, tracking_uri: str | None = None) -> None:
    """Attach matplotlib figures (name -> figure, or name -> the reason it was not drawn) to a run."""
    client = client_for(resolve_tracking_uri(tracking_uri))
    for name, figure in figures.items():
        if isinstance(figure, str):
            client.set_tag(run_id, f"{name}_skipped", figure[:500])
        else:
            import matplotlib.pyplot as plt

            client.log_figure(run_id, figure, f"{name}.png")
            plt.close(figure)


@dataclass(frozen=True)
class MeasuredPace:
    """How fast trials trained on this CPU kind in a store, against ``orchestrator.rules.costs``' rates."""

    ratio: float
    """Median of each run's last time/steps_per_sec over the rate costs.py holds for its cell."""
    runs: int
    uri: str


def measured_pace(tracking_uri: str, kind: str, *, limit: int = 500) -> MeasuredPace | None:
    """The pace of the store's newest trial runs (``limit`` at most) that logged a training rate on a CPU of
    ``kind`` (their cpu_model / cpu_isa params); None where the store holds none, or is a tracking server or a
    file that does not exist (the dry run starts nothing and waits on nothing)."""
    from orchestrator.rules.costs import on_kind, pace, steps_per_sec

    if (path := sqlite_file(tracking_uri)) is None or not path.is_file():
        return None
    client = client_for(tracking_uri)
    ratios = []
    experiments = [e.experiment_id for e in client.search_experiments()]
    if not experiments:
        return None
    runs = client.search_runs(experiments, filter_string=kind_filter(Kind.TRIAL), max_results=limit,
                              order_by=["attributes.start_time DESC"])
    for run in runs:
        params, tags, rate = run.data.params, run.data.tags, run.data.metrics.get(RATE)
        machine = MachineParams.from_params(params)
        if not rate or not on_kind(machine.cpu_model, machine.cpu_isa, kind) or diverged_step(tags):
            continue
        try:
            with reading_data():  # a tag naming an env module imports nothing
                cell, _ = CellKey.from_tags(tags)
                cfg = TrialConfig(env=cell.env, algo=cell.algo, aux=cell.aux, seed=0, steps=1, her=cell.her)
        except (KeyError, ValueError):
            continue
        ratios.append(rate / steps_per_sec(cfg, kind)[0])
    ratio = pace(ratios)
    return None if ratio is None else MeasuredPace(ratio, len(ratios), tracking_uri)
