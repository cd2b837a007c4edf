"""Which run of a trial counts: the one rule that status, report, scoring, tuning and MLflow's task views share.

A trial of a grid is a cell and a seed. A store can hold several runs of one (a grid run afresh, a second
parent of the same spec, ``auxrl run`` twice); exactly one of them is its result:

- the grid is the experiment's newest parent run; runs of a parent of another spec digest are never pooled
  with it, and runs outside any grid (no parent) count only where the experiment holds no grid;
- of the runs left for one trial, the newest finished one counts, else the newest (``preferred``).

The parts of a grid run in shards (orchestrator.rules.shards) and the runs imported from an export
(tracking.portable) are grid runs of the same spec digest, so the rule pools them as one grid: each (cell, seed)
counts once however many machines made its runs.

Readers apply the rule to what they read (``one_run_per_trial``). MLflow's UI cannot: its saved views
filter runs by tags. So every trial run carries the tag ``auxrl.counted`` ("true" on the run that counts,
"false" on the others), kept by whoever writes runs: the grid's driver whenever one of its runs is created
or ends (``TrialCounts``), ``auxrl run`` and ``auxrl ui`` with a pass over the experiment
(``recount_experiment``). The task views (tracking.views) show ``auxrl.counted = 'true'`` runs only.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

from orchestrator.tracking.store import client_for, store_error
from orchestrator.tracking.uri import TrackingError
from workers.config import TrialConfig
from workers.records import (
    COUNTED_TAG,
    KIND_TAG,
    PARENT_TAG,
    PARTITION_TAG,
    SHARD_TAG,
    SPEC_DIGEST_TAG,
    CellKey,
    Kind,
    Status,
    cell_problem,
    is_kind,
    tag_filter,
)

ALL_RUNS_FLAG = "--all-runs"


class Candidate(Protocol):
    """What the rule reads of a run (tracking.readback.RunRecord is one, ``Marker`` another)."""

    run_id: str
    status: str
    start_time: int
    parent_run_id: str | None

    @property
    def cell(self) -> CellKey: ...

    @property
    def trial(self) -> tuple[CellKey, int]: ...


def preferred(candidates: Iterable[Candidate]) -> list:
    """Runs of one trial, the one that counts first: finished before unfinished, then newer before older."""
    return sorted(candidates, key=lambda r: (r.status == Status.FINISHED, r.start_time), reverse=True)


def split_by_grid(runs: list, parents: Sequence[Any]) -> tuple[list, list]:
    """The runs the rule chooses among (those of the newest grid's spec digest; every run where the experiment
    holds no grid), and the others. ``parents`` are the experiment's grid runs (MLflow runs), oldest first."""
    if not parents:
        return list(runs), []
    digest = parents[-1].data.tags.get(SPEC_DIGEST_TAG)
    same = {p.info.run_id for p in parents if p.data.tags.get(SPEC_DIGEST_TAG) == digest}
    return [r for r in runs if r.parent_run_id in same], [r for r in runs if r.parent_run_id not in same]


def one_run_per_trial(runs: list, parents: Sequence[Any]) -> tuple[list, tuple[str, ...]]:
    """One result per trial of the grid (the module's rule), and a line for each thing left out."""
    runs, other = split_by_grid(runs, parents)
    by_trial: dict[tuple, list] = {}
    for run in runs:
        by_trial.setdefault(run.trial, []).append(run)
    chosen, twice = [], []
    for trial, candidates in by_trial.items():
        candidates = preferred(candidates)
        chosen.append(candidates[0])
        if len(candidates) > 1:
            twice.append((trial, candidates))
    lines = []
    for (cell, seed), candidates in sorted(twice, key=lambda t: (t[0][0], t[0][1]))[:3]:
        ids = ", ".join(r.parent_run_id[:8] if r.parent_run_id else r.run_id[:8] for r in candidates)
        finished = candidates[0].status == Status.FINISHED
        what = "the newest finished run" if finished else "the newest run (none finished)"
        lines.append(f"seed {seed} of {cell.aux} {cell.algo}{'+her' if cell.her else ''} {cell.env} was run "
                     f"{len(candidates)} times (grid runs {ids}): using {what}; {ALL_RUNS_FLAG} to see all")
    if len(twice) > 3:
        lines.append(f"... and {len(twice) - 3} more trials run more than once (the grid run afresh?): each uses its "
                     f"newest finished run; {ALL_RUNS_FLAG} to see all")
    if other:
        grids = sorted({r.parent_run_id[:8] for r in other if r.parent_run_id})
        loose = sum(r.parent_run_id is None for r in other)
        where = ", ".join(part for part in (f"grid runs {', '.join(grids)}" if grids else "",
                                            f"{loose} outside any grid" if loose else "") if part)
        lines.append(f"{len(other)} runs not of the spec of this experiment's newest grid run "
                     f"{parents[-1].info.run_id[:8]} ({where}) are not pooled with it; {ALL_RUNS_FLAG} to see all")
    return chosen, tuple(lines)


@dataclass(frozen=True)
class Marker:
    """A trial run as far as counting goes: no curves read, so a pass over a large experiment is one search."""

    run_id: str
    cell: CellKey
    seed: int
    status: str
    start_time: int
    parent_run_id: str | None
    counted: str | None = None
    """Its ``auxrl.counted`` tag as read ("true", "false", or None where it has none yet)."""

    @property
    def trial(self) -> tuple[CellKey, int]:
        return self.cell, self.seed

    @classmethod
    def of(cls, run) -> Marker:
        tags = run.data.tags
        cell, seed = CellKey.from_tags(tags)
        return cls(run_id=run.info.run_id, cell=cell, seed=seed, status=run.info.status,
                   start_time=int(run.info.start_time or 0), parent_run_id=tags.get(PARENT_TAG),
                   counted=tags.get(COUNTED_TAG))


def _trial_runs_and_parents(client, experiment_id: str) -> tuple[list[Marker], list]:
    runs = client.search_runs([experiment_id], max_results=50_000)
    markers = [Marker.of(r) for r in runs if is_kind(r, Kind.TRIAL) and cell_problem(r.data.tags) is None]
    parents = sorted((r for r in runs if is_kind(r, Kind.GRID)), key=lambda r: r.info.start_time)
    return markers, parents


def finished_trials(client, experiment_id: str, digest: str) -> set[tuple[CellKey, int]]:
    """The trials (cell, seed) with a FINISHED run under any grid run of spec digest ``digest``: its shards',
    its imports', its earlier runs'. A shard started afresh runs none of them again (orchestrator.rules.shards)."""
    markers, parents = _trial_runs_and_parents(client, experiment_id)
    same = {p.info.run_id for p in parents if p.data.tags.get(SPEC_DIGEST_TAG) == digest}
    return {m.trial for m in markers if m.parent_run_id in same and m.status == Status.FINISHED}


def recount_experiment(client, experiment_id: str) -> TrialCounts:
    """Apply the rule to every trial run of the experiment and set ``auxrl.counted`` where it differs (one
    search, a tag write per change). Returns the runs that may count from now on, per trial, for ``TrialCounts``."""
    markers, parents = _trial_runs_and_parents(client, experiment_id)
    chosen, _ = one_run_per_trial(markers, parents)
    counted = {m.run_id for m in chosen}
    for m in markers:
        value = str(m.run_id in counted).lower()
        if m.counted != value:
            client.set_tag(m.run_id, COUNTED_TAG, value)
    counts = TrialCounts()
    for m in split_by_grid(markers, parents)[0]:
        counts.add(m)
    return counts


class TrialCounts:
    """The runs of each trial the rule chooses among, kept by the grid's driver while its runs are created and
    end, so that ``auxrl.counted`` follows the rule without a search per event. ``change`` returns the tag
    writes (run id, value) that one event calls for."""

    def __init__(self) -> None:
        self._runs: dict[tuple[CellKey, int], dict[str, Marker]] = {}

    def add(self, marker: Marker) -> None:
        self._runs.setdefault(marker.trial, {})[marker.run_id] = marker

    def counted(self, trial: tuple[CellKey, int]) -> str | None:
        """The run id that counts for ``trial`` now (None: no run of it yet)."""
        runs = self._runs.get(trial)
        return preferred(runs.values())[0].run_id if runs else None

    def change(self, marker: Marker) -> list[tuple[str, str]]:
        """Record a run's creation or new status; the ``auxrl.counted`` writes that follow (the new or updated
        run's own value always comes first, so a new run can be created with it)."""
        before = self.counted(marker.trial)
        self.add(marker)
        after = self.counted(marker.trial)
        writes = [(marker.run_id, str(after == marker.run_id).lower())]
        if before != after:
            writes += [(run_id, value) for run_id, value in ((before, "false"), (after, "true"))
                       if run_id is not None and run_id != marker.run_id]
        return writes


# --- what the store holds of a grid, asked before a shard starts (orchestrator.driver) -------------------


def finished_in_store(tracking_uri: str, experiment: str, digest: str, trials: Mapping[str, TrialConfig]) -> set[str]:
    """Keys of ``trials`` that already have a FINISHED run in the store under a grid run of spec digest ``digest``
    (another shard's, an import's, an earlier run's); nothing is created to find out."""
    client = client_for(tracking_uri)
    try:
        found = client.get_experiment_by_name(experiment)
        done = set() if found is None else finished_trials(client, found.experiment_id, digest)
    except Exception as err:
        raise store_error(tracking_uri, err) from None
    return {key for key, cfg in trials.items() if (cfg.cell, cfg.seed) in done}


def partitions_in_store(tracking_uri: str, experiment: str, digest: str, count: int) -> set[str]:
    """The splits (``auxrl.partition``) that the store's shards of this grid in ``count`` parts were made with."""
    client = client_for(tracking_uri)
    try:
        found = client.get_experiment_by_name(experiment)
        if found is None:
            return set()
        runs = client.search_runs([found.experiment_id], filter_string=tag_filter(
            {KIND_TAG: Kind.GRID, SPEC_DIGEST_TAG: digest}), max_results=50_000)
    except Exception as err:
        raise store_error(tracking_uri, err) from None
    return {tags[PARTITION_TAG] for r in runs if PARTITION_TAG in (tags := r.data.tags)
            and tags.get(SHARD_TAG, "").endswith(f"/{count}")}


def pool_grids(records: list):
    """One record of several grids' ExperimentRecords (``auxrl report --pool``): only grids of one spec digest,
    which the counting rule pools as one grid anyway; else a TrackingError in one line."""
    from dataclasses import replace

    digests = {r.spec_digest for r in records}
    if len(digests) != 1 or None in digests:
        listed = ", ".join(f"{r.experiment} {r.spec_digest or '(no spec digest)'}" for r in records)
        raise TrackingError(f"--pool: the grids are of different specs ({listed}); seeds are pooled only across "
                            "grids of one spec digest (compare them without --pool)")
    expected: dict = {}
    for r in records:
        for key, n in (r.expected or {}).items():
            expected[key] = expected.get(key, 0) + n
    first = records[0]
    return replace(first, experiment="+".join(r.experiment for r in records), runs=[x for r in records for x in r.runs],
                   expected=expected or None, parent_run_id=None,
                   left_out=(*(line for r in records for line in r.left_out),
                             f"seeds pooled from {len(records)} grids of spec digest {first.spec_digest} (--pool)"))
