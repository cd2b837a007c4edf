"""``auxrl tune``: Optuna searches over OFENet's widths (and lr) on Ray Tune, one study per cell.

A cell is an env x algo x task (x her) of the spec's grid, OFENet cells only (``none`` has no
widths). OptunaSearch cannot take grid axes, so each cell is its own Tune run with its own
persistent Optuna study (JournalStorage file by default, or an RDB URL); ``--resume`` adds
``n_trials`` more trials to the same studies. Each Tune trial runs every seed of
``tune.seeds`` in lockstep, reporting the objective after each evaluation round, so ASHA can
stop weak trials on env steps.

Objective (maximised), documented in the spec's ``tune.objective``:
- ``auc``: mean over evaluation points of the seed-mean curve normalised by the cell's
  baseline, (v - R0) / (Rmax - R0), i.e. the normalised area divided by the curve's length
  (1.0: as good as the baseline's best throughout). R0 and Rmax come from finished
  ``aux: none`` runs of the same env x algo x her in the spec's MLflow experiment (else the tuner's
  ``<name>.tune-references``). Where neither holds one, ``auxrl tune`` first runs them (a grid of the cell's
  baseline trials, once per seed of ``tune.seeds``, in the references experiment:
  orchestrator.tuning_references). A baseline that is degenerate (docs/scoring.md) normalises nothing:
  that study falls back to ``final`` and says so in its final lines, the snippet and its parent run's tags
  (``objective_used``, ``objective_note``);
- ``final``: mean of the seed-mean curve's last ``last_k`` evaluations.

The best is read against two references on the same objective and scale (orchestrator.tuning_references): the
baseline (no OFENet) and the cell at OFENet's default widths, run or reused. A trial ASHA stopped early is scored on
the part it ran: it is tagged ``stopped_by``, drawn grey in MLflow, and the best is the best of the trials that ran
the full length (a stopped trial that scored higher is said, not ranked with them).
"""

from __future__ import annotations

import functools
import json
import logging
from dataclasses import dataclass
from typing import Any

import numpy as np
import yaml
from ray import tune
from ray.tune.schedulers import ASHAScheduler
from ray.tune.search.optuna import OptunaSearch

from orchestrator.ray_runtime import init_ray
from orchestrator.rules.errors import UserError, first_line, writable_dir_problem
from orchestrator.rules.scoring import group_reference
from orchestrator.rules.spec import GridSpec
from orchestrator.rules.trial_messages import OBJECTIVE, TIME_ATTR, StudyReport
from orchestrator.rules.tune_spec import TUNABLE, Range, TuneSpec
from orchestrator.tracking.recorders import StudyRecorder
from orchestrator.tracking.store import check_store
from orchestrator.tracking.uri import limit_http_retries, resolve_tracking_uri
from orchestrator.tuning_references import ReferenceScore, baseline_of, references, run_missing_references
from workers.config import TrialConfig
from workers.metrics import Reference
from workers.records import RUN_COLOR_TAG, Status
from workers.trial import Trial

log = logging.getLogger("auxrl")

STOPPED_COLOR = "#bbbbbb"  # an ASHA-stopped study trial's run colour in MLflow


def search_space(space: dict[str, list | Range]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, dist in space.items():
        if isinstance(dist, list):
            out[name] = tune.choice([int(v) if name != "lr" else float(v) for v in dist])
        elif name == "lr":
            out[name] = (tune.loguniform if dist.log else tune.uniform)(dist.low, dist.high)
        else:
            out[name] = (tune.lograndint if dist.log else tune.randint)(int(dist.low), int(dist.high) + 1)
    return out


def objective_of(curve_mean: np.ndarray, spec: TuneSpec, ref: Reference | None) -> float:
    """The documented objective of a seed-mean curve (module docstring)."""
    if spec.objective == "final" or ref is None or ref.degenerate:
        return float(curve_mean[-spec.last_k:].mean())
    return float(((curve_mean - ref.r0) / (ref.rmax - ref.r0)).mean())


def run_tuning_trial(config: dict[str, Any]) -> None:
    """One Optuna trial: every seed of the cell with the sampled widths, in lockstep."""
    base = dict(config["base"])
    tspec = TuneSpec.model_validate(config["tune"])
    ref = Reference(**config["ref"]) if config.get("ref") else None
    ofenet = {**base.get("ofenet", {}), **{k: config[k] for k in TUNABLE if k in config}}
    trials = [Trial(TrialConfig.model_validate({**base, "seed": seed, "ofenet": ofenet})) for seed in tspec.seeds]
    cfg = trials[0].cfg
    try:
        targets = [*range(cfg.eval_every, cfg.steps, cfg.eval_every), cfg.steps]
        for target in [0, *targets]:
            for trial in trials:
                trial.run(progress=False, until=target)
            steps = np.array([e.step for e in trials[0].curve])
            metric = cfg.score_metric
            mean = np.mean([[e.metrics()[metric] for e in t.curve] for t in trials], axis=0)
            tune.report(StudyReport(objective=objective_of(mean, tspec, ref), env_step=int(target),
                                    curve=list(zip(steps.tolist(), mean.tolist(), strict=True)),
                                    curve_metric=metric).to_result())
    finally:
        for trial in trials:
            trial.close()


def _params(params: dict[str, Any]) -> str:
    return ", ".join(f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}" for k, v in params.items())


class TuningCallback(tune.Callback):
    """Sends each tuning trial's reports to its MLflow run (driver side)."""

    def __init__(self, recorder: StudyRecorder, *, first_number: int, seeds: list[int]):
        self.recorder, self.next_number, self.seeds = recorder, first_number, seeds
        self._runs: dict[str, tuple[str, set[int]]] = {}

    def on_step(self, iteration: int, trials: list, **info: Any) -> None:
        self.recorder.flush()  # retries buffered writes once due (returns at once during an outage)

    def on_trial_start(self, iteration: int, trials: list, trial, **info: Any) -> None:
        params = {k: trial.config[k] for k in TUNABLE if k in trial.config}
        key = self.recorder.start_trial(self.next_number, params, self.seeds)
        self._runs[trial.trial_id] = (key, set())
        self.next_number += 1

    def on_trial_result(self, iteration: int, trials: list, trial, result: dict, **info: Any) -> None:
        key, logged = self._runs[trial.trial_id]
        self.recorder.log_result(key, StudyReport.from_result(result), logged)

    def on_trial_complete(self, iteration: int, trials: list, trial, **info: Any) -> None:
        key, _ = self._runs[trial.trial_id]
        self.recorder.finish(key, Status.FINISHED)  # stopped early or not: said once the study ends (``rank``)

    def on_trial_error(self, iteration: int, trials: list, trial, **info: Any) -> None:
        key, _ = self._runs[trial.trial_id]
        self.recorder.finish(key, Status.FAILED, "see the Tune trial logs")


@dataclass(frozen=True)
class StudyResult:
    study: str
    cell: TrialConfig
    best: dict[str, Any]
    best_objective: float
    trials: int
    parent_run_id: str
    optuna_study: Any  # the optuna.Study, for the dashboards' figures
    objective: str = "auc"
    """The objective the study maximised: ``auc`` or ``final`` (the one asked, or the fallback)."""
    objective_note: str = ""
    """What the objective was normalised by, or why it fell back (said where its number is shown)."""
    ranking: Ranking | None = None
    baseline: ReferenceScore | None = None
    """The baseline's objective (no OFENet) on the study's scale (orchestrator.tuning_references)."""
    default: ReferenceScore | None = None
    """The cell's objective at OFENet's default widths, on the study's scale."""

    def lines(self) -> list[str]:
        """What ``auxrl tune`` prints of the study: the best beside its references, and how its trials ran."""
        out = [f"{self.study}: objective {self.objective} ({self.objective_note})",
               f"  {'best':<9} {self.best_objective:.4f}    {_params(self.best)}"
               + (f" (trial {self.ranking.best.number}, of {len(self.ranking.full)} full-length trials)"
                  if self.ranking else "")]
        out += [r.line(name) for name, r in (("default", self.default), ("baseline", self.baseline)) if r]
        if self.ranking:
            r = self.ranking
            out.append(f"  trials: {self.trials} finished, {len(r.full)} ran the full length, {len(r.stopped)} "
                       "stopped early by ASHA (scored on the part they ran: ranked apart, grey in MLflow)")
            if r.note:
                out.append(f"  note: {r.note}")
        return out


def cells(spec: GridSpec) -> list[TrialConfig]:
    """One representative trial config per OFENet cell (seed set per trial by tune.seeds)."""
    seen: dict[tuple, TrialConfig] = {}
    for cfg in spec.trials():
        if cfg.uses_ofenet and cfg.cell not in seen:
            seen[cfg.cell] = cfg
    return list(seen.values())


def study_name(spec: GridSpec, cfg: TrialConfig) -> str:
    return f"{spec.name}.{cfg.env}.{cfg.algo}{'+her' if cfg.her else ''}.{cfg.aux}"


def tune_spec(spec: GridSpec, spec_text: str, *, address: str | None = None, tracking_uri: str | None = None,
              resume: bool = False) -> list[StudyResult]:
    if spec.tune is None:
        raise ValueError("the spec has no tune: section (see experiments/tune_widths.yaml)")
    tspec = spec.tune
    storage_root = spec.storage_root
    uri = resolve_tracking_uri(tracking_uri or spec.tracking.uri)
    if problem := writable_dir_problem(str(storage_root)):
        raise UserError(f"execution.storage_path {storage_root}: {problem}")
    limit_http_retries()
    check_store(uri)
    if tspec.storage:
        optuna_storage_url = tspec.storage
    else:
        journal = storage_root / "optuna" / f"{spec.name}.journal"
        journal.parent.mkdir(parents=True, exist_ok=True)
        optuna_storage_url = str(journal)
    storage = _optuna_storage(optuna_storage_url)
    for cell in cells(spec):  # what resume means, asked of every study before anything runs
        check_resume(storage, study_name(spec, cell), tspec, resume=resume, where=optuna_storage_url)
    log.info("tune: %s", search_estimate(spec))
    init_ray(address, plugins=spec.plugins)
    run_missing_references(spec, spec_text, cells(spec), address=address, uri=uri)
    results = []
    for cell in cells(spec):
        name = study_name(spec, cell)
        ref, why = group_reference(baseline_of(spec, cell, uri))
        objective, note = tspec.objective, ""
        if objective == "auc":
            if ref is None:  # run_missing_references ran it, so only a degenerate one is left
                objective, note = "final", f"auc could not be normalised ({why}): the last {tspec.last_k} evaluations"
                log.warning("tune: study %s: objective final, not auc: %s", name, note)
            else:
                note = f"normalised by the baseline: R0 {ref.r0:.4g}, Rmax {ref.rmax:.4g}"
        ref = ref if objective == "auc" else None
        recorder = StudyRecorder(tracking_uri=uri, experiment=spec.name, study=name, cell=cell,
                                 spill_path=storage_root / "optuna" / f"{name}.outbox.jsonl")
        recorder.open(spec_text=spec_text, wait=spec.tracking.outage_wait)
        done_before = _completed_trials(storage, name, optuna_storage_url)
        searcher = OptunaSearch(metric=OBJECTIVE, mode="max", study_name=name, storage=storage,
                                seed=len(done_before))
        grace = tspec.asha.grace_period or max(cell.eval_every, cell.steps // 4)
        scheduler = ASHAScheduler(time_attr=TIME_ATTR, max_t=cell.steps, grace_period=min(grace, cell.steps),
                                  reduction_factor=tspec.asha.reduction_factor)
        base = cell.model_dump(mode="json")
        tuner = tune.Tuner(
            tune.with_resources(run_tuning_trial, {"cpu": spec.resources.cpu, "gpu": spec.resources.gpu}),
            param_space={"base": base, "tune": {**tspec.model_dump(mode="json"), "objective": objective},
                         "ref": {"r0": ref.r0, "rmax": ref.rmax} if ref else None, **search_space(tspec.space)},
            tune_config=tune.TuneConfig(search_alg=searcher, scheduler=scheduler, metric=OBJECTIVE, mode="max",
                                        num_samples=tspec.n_trials, max_concurrent_trials=tspec.max_concurrent or None,
                                        reuse_actors=True, trial_dirname_creator=lambda t: t.trial_id),
            run_config=tune.RunConfig(name=f"tune-{name}-{len(done_before)}", storage_path=str(storage_root),
                                      verbose=0, callbacks=[TuningCallback(recorder, first_number=len(done_before),
                                                                           seeds=tspec.seeds)]),
        )
        tuner.fit()
        study = _load_study(storage, name)
        study.set_user_attr(SPACE_ATTR, space_text(tspec))  # what a --resume must search again
        ranking = rank(study, cell, name)
        for t in ranking.stopped:  # the one rule (ran_full_length) says which, and MLflow shows them grey
            recorder.tag(f"trial{t.number}", "stopped_by",
                         f"ASHA after {len(t.intermediate_values) + 1} of {rounds(cell)} evaluations")
            recorder.tag(f"trial{t.number}", RUN_COLOR_TAG, STOPPED_COLOR)
        scale = TuneSpec.model_validate({**tspec.model_dump(mode="json"), "objective": objective})
        baseline, default = references(spec, cell, functools.partial(objective_of, spec=scale, ref=ref), uri=uri)
        recorder.close(study, best=ranking.best, normalised=objective == "auc", wait=spec.tracking.outage_wait,
                       tags={"objective_used": objective, "objective_note": note,
                             "stopped_early": str(len(ranking.stopped))},
                       metrics={"reference/baseline_objective": baseline.objective,
                                "reference/default_objective": default.objective})
        best = ranking.best
        results.append(StudyResult(study=name, cell=cell, best=dict(best.params), best_objective=float(best.value),
                                   trials=len(_completed_trials(storage, name)),
                                   parent_run_id=recorder.parent_run_id, optuna_study=study,
                                   objective=objective, objective_note=note, ranking=ranking, baseline=baseline,
                                   default=default))
    return results


def rounds(cell: TrialConfig) -> int:
    """The evaluation rounds of a study trial that runs the full length (step 0, every eval_every, the end):
    the reports Optuna holds of it (``run_tuning_trial``)."""
    return 1 + len([*range(cell.eval_every, cell.steps, cell.eval_every), cell.steps])


@dataclass(frozen=True)
class Ranking:
    """A study's trials split by how far they ran: the best is the best of those that ran the full length."""

    best: Any  # the optuna FrozenTrial ranked best
    full: list
    stopped: list
    """Trials ASHA stopped early, scored on the part they ran (``ran_full_length``: no)."""
    note: str = ""
    """Where a stopped trial scored above the best, or no trial ran the full length: said with the best."""


def ran_full_length(trial, cell: TrialConfig) -> bool:
    """Whether an Optuna trial of the study ran every evaluation round. Optuna holds a report of each round but
    the last as an intermediate value (measured: Tune hands the result ASHA stops a trial on, at a rung or at
    max_t, to the searcher as its completion only), so a full-length trial has ``rounds - 1`` of them and one
    stopped at the last rung before the end ``rounds - 2``."""
    return len(trial.intermediate_values) >= rounds(cell) - 1


def rank(study, cell: TrialConfig, name: str = "") -> Ranking:
    import optuna

    done = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE and t.value is not None]
    if not done:
        raise UserError(f"study {name or study.study_name}: no trial completed ({len(study.trials)} failed or "
                        "pruned): see the tuning trials' runs in MLflow and Tune's trial logs")
    full = [t for t in done if ran_full_length(t, cell)]
    stopped = [t for t in done if t not in full]
    top = max(done, key=lambda t: t.value)
    if not full:
        return Ranking(top, full, stopped, f"no trial ran the full {cell.steps:,} steps: the best is trial "
                                           f"{top.number}'s, scored on the part ASHA let it run")
    best = max(full, key=lambda t: t.value)
    note = "" if top in full else (f"trial {top.number} scored {top.value:.4f} on the part ASHA let it run "
                                   f"({len(top.intermediate_values) + 1} of {rounds(cell)} evaluations): not "
                                   "ranked against the full-length ones")
    return Ranking(best, full, stopped, note)


SPACE_ATTR = "auxrl.space"
"""The study's user attribute that holds the space it searches (``space_text``)."""


def space_text(tspec) -> str:
    return json.dumps(tspec.model_dump(mode="json")["space"], sort_keys=True)


def check_resume(storage, name: str, tspec, *, resume: bool, where: str) -> None:
    """Resume has one meaning: ``--resume`` adds n_trials to a study that exists, over the space it was started
    with; without it, a study that holds trials is not added to in silence. A UserError in one line otherwise."""
    trials = _completed_trials(storage, name, where)
    if trials and not resume:
        raise UserError(f"study {name} already holds {len(trials)} finished trials in {where}: `auxrl tune SPEC "
                        f"--resume` adds tune.n_trials ({tspec.n_trials}) more to it; to start afresh, remove that "
                        "storage or give the spec another name")
    if resume and trials:
        before = _load_study(storage, name).user_attrs.get(SPACE_ATTR)
        if before is not None and before != space_text(tspec):
            raise UserError(f"--resume: study {name} searched tune.space {before}, this spec {space_text(tspec)}: "
                            "resume it with the space it was started with, or start a new study (another name:)")


def search_estimate(spec: GridSpec) -> str:
    """What the search costs at most, said before it starts: every study's trials x seeds at full length (ASHA
    stops the weak ones early), at the measured rates."""
    from orchestrator.rules.costs import rates_note, steps_per_sec

    tspec, studies = spec.tune, cells(spec)
    seconds = sum(tspec.n_trials * len(tspec.seeds) * c.steps / steps_per_sec(c)[0] for c in studies)
    # The references (orchestrator.tuning_references), where missing: the default widths and the baseline per cell
    # (a baseline is shared by its group's cells: at most one per cell), each seed at full length.
    references = sum(len(tspec.seeds) * c.steps * (1 / steps_per_sec(c)[0] + 1 / steps_per_sec(
        c.model_copy(update={"aux": "none"}))[0]) for c in studies)
    return (f"{len(studies)} studies x {tspec.n_trials} trials x {len(tspec.seeds)} seeds: at most about "
            f"{seconds / 3600:,.2f} CPU-hours, and up to {references / 3600:,.2f} for the references the best is read "
            f"against where the store lacks them ({rates_note()}; ASHA stops weak trials early, evaluation not "
            "priced)")


def _optuna_storage(url: str):
    import optuna

    try:
        if "://" in url:
            return optuna.storages.RDBStorage(url)
        from optuna.storages.journal import JournalFileBackend

        return optuna.storages.JournalStorage(JournalFileBackend(url))
    except Exception as err:
        raise UserError(f"tune.storage {url}: not an Optuna storage auxrl can open ({first_line(err)}): give an "
                        "RDB URL (postgresql://..., sqlite:///...) or a journal file, or leave it out") from None


def _load_study(storage, name: str):
    import optuna

    return optuna.load_study(study_name=name, storage=storage)


def _completed_trials(storage, name: str, where: str = "") -> list:
    import optuna

    try:
        study = optuna.load_study(study_name=name, storage=storage)
    except KeyError:
        return []
    except Exception as err:  # a file that is not a journal, a database of another schema
        raise UserError(f"tune.storage {where or 'of the study'}: cannot read study {name} there "
                        f"({first_line(err)}): is it an Optuna journal or database?") from None
    return [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]


def snippet(results: list[StudyResult]) -> str:
    """Best settings as YAML to paste into a grid spec: per env, the best of its studies."""
    lines = ["# best OFENet settings found by auxrl tune (objective per study in the comments)"]
    for r in results:
        lines.append(f"#   {r.study}: {r.best} -> objective {r.objective} {r.best_objective:.4f} over {r.trials} "
                     f"trials ({r.objective_note})")
        for name, ref in (("default widths", r.default), ("baseline", r.baseline)):
            if ref is not None and ref.objective is not None:
                lines.append(f"#     {name}: {ref.objective:.4f} ({ref.what}, seeds {list(ref.seeds)})")
    per_env: dict[str, StudyResult] = {}
    for r in results:
        if r.cell.env not in per_env or r.best_objective > per_env[r.cell.env].best_objective:
            per_env[r.cell.env] = r
    overrides = {env: {"ofenet": {k: (int(v) if k != "lr" else float(v)) for k, v in r.best.items()}}
                 for env, r in per_env.items()}
    return "\n".join(lines) + "\n" + yaml.safe_dump({"overrides": overrides}, sort_keys=False)
