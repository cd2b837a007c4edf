"""``--reuse-baseline-from GRID``: a grid's baseline trials taken from another grid's runs where nothing they
depend on differs.

A baseline trial (aux ``none``) trains without OFENet or any task, so its resolved config (``TrialConfig.resolved``,
flattened into its run's params) holds neither: two grids that differ in OFENet's widths, say, run the same
baseline cells. A second grid may take them from the first instead of training them again. A baseline trial is
reused where GRID's counted run of the same cell and seed finished, never diverged, and holds every param of the
trial's resolved config with the same value (``checkpoint_every`` / ``checkpoint_dir`` aside: where its
checkpoints went, not what it learned), and no config param the trial lacks. Anything else runs afresh, and the
dry run says why, param by param.

A reused trial is a run of the new grid (its parent, trial key, digest and tags, counted by the one rule) whose
params, machine params, curves and ``config.yaml`` are the source run's, with ``auxrl.reused_from`` (the source
run's id) and ``auxrl.reused_from_grid``. Its scores are computed anew in the new grid, against its own baseline.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from orchestrator.rules.errors import UserError
from orchestrator.tracking.store import CONFIG_FILE, artifact_text, client_for, flatten, log_params, trial_tags
from orchestrator.tracking.uri import sqlite_file, unreachable
from workers.auxiliary import BASELINE
from workers.config import TrialConfig
from workers.records import (
    COUNTED_TAG,
    DIVERGED_TAG,
    GRID_TAG,
    KIND_TAG,
    MACHINE_PARAMS,
    MACHINE_TAGS,
    PARENT_TAG,
    REUSED_FROM_GRID_TAG,
    REUSED_FROM_TAG,
    SCORE_METRIC_TAG,
    SCORED_TAG,
    SE80_NOTE_TAG,
    SHARD_TAG,
    TRIAL_KEY_TAG,
    CellKey,
    Kind,
    Status,
    cell_problem,
    tag_filter,
)

RESULT_NEUTRAL = frozenset({"checkpoint_every", "checkpoint_dir"})
"""Params that say where a trial kept its checkpoints, not what it learned: they may differ."""
SCORES_OF_ITS_GRID = frozenset({"norm_max_return", "se80"})
"""Metrics scored against the source grid's baseline: the new grid scores its runs itself."""
NOT_COPIED = frozenset({PARENT_TAG, GRID_TAG, TRIAL_KEY_TAG, SHARD_TAG, COUNTED_TAG, SCORED_TAG, SCORE_METRIC_TAG,
                        "se80_reached", SE80_NOTE_TAG})
"""The source run's tags that belong to its own grid (with MLflow's own, ``mlflow.*``): the new grid writes its
own."""


@dataclass(frozen=True)
class Reuse:
    """The plan: which of a grid's baseline trials are taken from ``source``, and why the others are not."""

    source: str
    taken: dict[str, object] = field(default_factory=dict)
    """Trial key -> the source grid's run (an MLflow Run) it takes."""
    refused: dict[str, str] = field(default_factory=dict)
    """Trial key (a baseline trial) -> why it runs afresh."""

    def lines(self) -> list[str]:
        """What the dry run and the driver say of it."""
        out = [f"--reuse-baseline-from {self.source}: {len(self.taken)} of the grid's "
               f"{len(self.taken) + len(self.refused)} baseline trials taken from grid {self.source}'s runs (the "
               "same resolved config: nothing a baseline trains with differs), not run again"]
        out += [f"  runs afresh: {key}: {why}" for key, why in self.refused.items()]
        return out


def check_reuse(*, shard: bool, resume: bool) -> None:
    """Where ``--reuse-baseline-from`` applies: when a whole grid starts."""
    if shard:
        raise UserError("--reuse-baseline-from takes a whole grid's baseline runs when it starts, not a shard's")
    if resume:
        raise UserError("--reuse-baseline-from applies when a grid starts; --resume finishes it with the runs it "
                        "took then")


def difference(params: Mapping[str, str], cfg: TrialConfig) -> str | None:
    """The first thing that makes a source run's params not the trial's resolved config, or None."""
    wanted = {k: v for k, v in flatten(cfg.resolved()).items() if k not in RESULT_NEUTRAL}
    for name, value in wanted.items():
        if name not in params:
            return f"{name} = {value} here, not recorded there"
        if params[name] != value:
            return f"{name} = {value} here, {params[name]} there"
    extra = sorted(set(params) - set(wanted) - RESULT_NEUTRAL - set(MACHINE_PARAMS))
    return f"{extra[0]} = {params[extra[0]]} there, not a param here" if extra else None


def plan_reuse(source: str, trials: Sequence[TrialConfig], *, tracking_uri: str) -> Reuse:
    """Match the baseline trials of ``trials`` with grid ``source``'s counted runs in the store (read only)."""
    if error := unreachable(tracking_uri):
        raise error
    if (path := sqlite_file(tracking_uri)) is not None and not path.exists():
        raise UserError(f"--reuse-baseline-from {source}: no store at {path} (--tracking-uri: where grid {source} "
                        "was recorded)")
    client = client_for(tracking_uri)
    experiment = client.get_experiment_by_name(source)
    if experiment is None:
        raise UserError(f"--reuse-baseline-from {source}: no grid {source!r} in {tracking_uri} (its name: as "
                        "`auxrl status` lists it)")
    runs = client.search_runs([experiment.experiment_id], tag_filter({KIND_TAG: Kind.TRIAL, COUNTED_TAG: "true",
                                                                      "aux": BASELINE}), max_results=50_000)
    by_cell = {}
    for run in runs:
        if cell_problem(run.data.tags) is None:
            cell, seed = CellKey.from_tags(run.data.tags)
            by_cell[(cell, seed)] = run
    reuse = Reuse(source)
    for cfg in trials:
        if cfg.aux != BASELINE:
            continue
        run = by_cell.get((cfg.cell, cfg.seed))
        why = None
        if run is None:
            why = f"grid {source} has no counted run of this cell and seed"
        elif run.info.status != Status.FINISHED:
            why = f"its run there is {run.info.status}, not FINISHED"
        elif DIVERGED_TAG in run.data.tags:
            why = "its run there diverged"
        else:
            why = difference(run.data.params, cfg)
        if why is None:
            reuse.taken[cfg.key] = run
        else:
            reuse.refused[cfg.key] = why
    if not reuse.taken and not reuse.refused:
        raise UserError(f"--reuse-baseline-from {source}: this grid has no baseline trial (aux: none) to take")
    return reuse


def copy_taken(client, reuse: Reuse, trials: Mapping[str, TrialConfig], *, experiment_id: str, parent_run_id: str,
               grid_name: str, user_tags: Mapping[str, str]) -> list[str]:
    """Make each taken run a run of the new grid under ``parent_run_id`` (finished; its params, curves, code
    commit and machine the source's). Returns the new runs' ids. ``auxrl.counted`` is left to the one counting
    rule, once the runs are all there."""
    from mlflow.entities import Metric

    made = []
    for key, source in reuse.taken.items():
        cfg = trials[key]
        tags = {k: v for k, v in source.data.tags.items() if k not in NOT_COPIED and not k.startswith("mlflow.")}
        tags |= {**user_tags, **trial_tags(cfg), TRIAL_KEY_TAG: key, PARENT_TAG: parent_run_id, GRID_TAG: grid_name,
                 REUSED_FROM_TAG: source.info.run_id, REUSED_FROM_GRID_TAG: reuse.source}
        for name in MACHINE_TAGS:  # the code that trained it, not this checkout (trial_tags' commit)
            tags.pop(name, None)
            if name in source.data.tags:
                tags[name] = source.data.tags[name]
        run = client.create_run(experiment_id, run_name=cfg.run_name, tags=tags,
                                start_time=source.info.start_time)
        run_id = run.info.run_id
        log_params(client, run_id, source.data.params.items())
        for name in source.data.metrics:
            if name in SCORES_OF_ITS_GRID:
                continue
            points = [Metric(m.key, m.value, m.timestamp, m.step)
                      for m in client.get_metric_history(source.info.run_id, name)]
            for i in range(0, len(points), 1000):
                client.log_batch(run_id, metrics=points[i:i + 1000])
        if (config := artifact_text(client, source.info.run_id, CONFIG_FILE)) is not None:
            client.log_text(run_id, config, CONFIG_FILE)
        client.set_terminated(run_id, Status.FINISHED, end_time=source.info.end_time)
        made.append(run_id)
    return made

