"""What the driver, the Tune trainable and the driver's callback pass each other, typed and said once.

- ``TrialAssignment``: a trial as the driver hands it to the trainable (its key is its entry in the grid's param
  space; the callback reads it back from Tune's trial config). Tune keeps the param space in its experiment
  state, so its shape is what a resumed grid reads: both shapes it has had are read.
- ``TrialReport``: each ``tune.report`` of the trainable (trainable -> callback): the metric records made since
  the previous report, in the first report of each start what the trial found out about itself (``TrialStart``),
  and in a diverged trial's last report why (workers.records.Divergence).
- ``StudyReport``: each report of an Optuna trial of ``auxrl tune`` (its trainable -> its callback -> the
  study's recorder): the objective Optuna and ASHA read, and the seed-mean curve so far.

Both travel as plain dicts (``to_dict`` / ``to_result``, read back by ``from_config`` / ``from_result``); Tune
adds its own keys to a result, which ``from_result`` ignores. No ray here: the messages are plain data.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

from workers.records import RETURN_METRIC, Divergence

GRID_PARAM = "grid"  # the param space's one key: each trial's config holds its trial key under it
OBJECTIVE = "objective"  # the result key Optuna's searcher and ASHA maximise (StudyReport)
TIME_ATTR = "env_step"  # the result key ASHA counts a trial's progress in (StudyReport)

Records = list[tuple[int, dict[str, float]]]


@dataclass(frozen=True)
class TrialAssignment:
    """One trial of the grid as the driver hands it to the trainable.

    The grid's param space searches over the trials' keys alone, and the assignments travel once, beside it
    (``tune.with_parameters``): Tune deep-copies the whole param space for each trial it makes, so a search
    over the assignments themselves cost each new trial time in proportion to the grid (a million copies of a
    trial's config for a 1,000-trial grid). A grid started before holds the whole assignment under
    ``GRID_PARAM`` in each trial's config: ``from_config`` and ``key_of`` read both."""

    key: str
    """The trial's key (workers.config.TrialConfig.key): its MLflow run's and its Tune trial's name."""
    trial: dict[str, Any]
    """Its TrialConfig, as JSON data (``model_dump(mode="json")``)."""
    checkpoint_every: int | None = None
    """The grid's execution.checkpoint_every (None: the trial's own rule, workers.config.checkpoint_interval)."""
    segments_dir: str | None = None
    """Where its replay buffer's segments live, beside the grid's Tune storage (the same path on every node)."""

    def to_dict(self) -> dict[str, Any]:
        """The assignment as plain data (what ``assignments`` of ``from_config`` holds, by key)."""
        return asdict(self)

    def trial_config(self) -> dict[str, Any]:
        """The config of its Tune trial, as Tune makes it from the param space (its key under ``GRID_PARAM``)."""
        return {GRID_PARAM: self.key}

    @classmethod
    def from_config(cls, config: Mapping[str, Any], assignments: Mapping[str, Mapping[str, Any]] | None = None
                    ) -> TrialAssignment:
        """From a Tune trial's config (``{GRID_PARAM: key}``, the assignment in ``assignments``; or, for a grid
        started before, ``{GRID_PARAM: {...}}``)."""
        grid = config[GRID_PARAM]
        if isinstance(grid, str):
            if assignments is None or grid not in assignments:
                raise KeyError(f"no assignment for trial {grid!r}")
            grid = assignments[grid]
        return cls(key=grid["key"], trial=grid["trial"], checkpoint_every=grid.get("checkpoint_every"),
                   segments_dir=grid.get("segments_dir"))

    @staticmethod
    def key_of(config: Mapping[str, Any]) -> str:
        """The trial key of a Tune trial's config."""
        grid = config[GRID_PARAM]
        return grid if isinstance(grid, str) else grid["key"]


@dataclass(frozen=True)
class TrialStart:
    """What a trial found out about itself once built or restored: in the first report of each start."""

    run_params: dict[str, str] = field(default_factory=dict)
    """What chose how it computes (workers.records.MachineParams' params): its run's params."""
    run_tags: dict[str, str] = field(default_factory=dict)
    """Tags for its run (why ``precision: auto`` fell back to fp32)."""
    notes: list[str] = field(default_factory=list)
    """Lines for the driver to print (a worker's own log does not reach the user's terminal), e.g. the
    checkpoint it skipped as unreadable."""
    resumed_from: int = 0
    """The env step it started from: its checkpoint's, 0 afresh."""


@dataclass(frozen=True)
class TrialReport:
    """One report of a trial on Tune: at each evaluation, and its last when it diverges."""

    env_step: int
    records: Records = field(default_factory=list)
    """(step, metrics) made since the previous report; after a retry, again from the checkpoint's step on (the
    driver drops the points it logged already)."""
    eval_return: float | None = None
    """The evaluation's return (none in a diverged trial's last report)."""
    start: TrialStart | None = None
    """In the first report of each start (a retry's included)."""
    divergence: Divergence | None = None
    """In its last report, when it diverged: why (the driver records it FAILED, never retried)."""

    def to_result(self) -> dict[str, Any]:
        """The dict ``tune.report`` takes (what a report does not carry is left out, not None)."""
        out: dict[str, Any] = {"env_step": self.env_step, "records": self.records}
        if self.eval_return is not None:
            out["eval_return"] = self.eval_return
        if self.start is not None:
            out["start"] = asdict(self.start)
        if self.divergence is not None:
            out["divergence"] = asdict(self.divergence)
        return out

    @classmethod
    def from_result(cls, result: Mapping[str, Any]) -> TrialReport:
        """From the result Tune hands the callback (Tune's own keys besides)."""
        start, divergence = result.get("start"), result.get("divergence")
        return cls(env_step=int(result.get("env_step", 0)), records=list(result.get("records", [])),
                   eval_return=result.get("eval_return"), start=TrialStart(**start) if start else None,
                   divergence=Divergence(**divergence) if divergence else None)


@dataclass(frozen=True)
class StudyReport:
    """One report of an Optuna trial: its seeds run in lockstep to ``env_step``."""

    objective: float
    """What the study maximises (orchestrator.tuning.objective_of), so far."""
    env_step: int
    curve: list[tuple[int, float]] = field(default_factory=list)
    """(env step, seed mean of the score metric) at each evaluation so far."""
    curve_metric: str = RETURN_METRIC
    """The score metric the curve is of (the cell's: eval/return, or a goal env's success)."""

    def to_result(self) -> dict[str, Any]:
        return {OBJECTIVE: self.objective, TIME_ATTR: self.env_step, "curve_metric": self.curve_metric,
                "curve": [[int(step), float(value)] for step, value in self.curve]}

    @classmethod
    def from_result(cls, result: Mapping[str, Any]) -> StudyReport:
        return cls(objective=float(result[OBJECTIVE]), env_step=int(result[TIME_ATTR]),
                   curve=[(int(step), float(value)) for step, value in result.get("curve", [])],
                   curve_metric=result.get("curve_metric", RETURN_METRIC))
