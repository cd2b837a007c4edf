"""What ``auxrl tune``'s best is read against: the baseline (no OFENet) and the cell with OFENet's default widths,
each as the seed mean of its runs on the study's own objective and scale, run or reused.

Both are ordinary trial runs (the cell's baseline trials, and the cell's trials with the spec's own OFENet settings,
once per seed of ``tune.seeds``). Where the spec's experiment (a grid the user ran of it) or one of the tuner's own
references experiments (``<spec name>.tune-references.<digest>``) holds finished, counted runs of them (the
baseline: of its group; the default widths: whose resolved config is the trial's, the rule of
``--reuse-baseline-from``, tracking.reuse.difference), they are used as they are; otherwise ``auxrl tune`` runs the
missing ones first, as one grid, before any study starts. That grid has an experiment of its own, named by the
digest of what it runs: in an experiment that holds another grid, the newer grid's spec digest is the one that
counts (tracking.counting), so a grid of references beside the user's grid, or beside an earlier set of references
(another cell tuned later), would make those runs stop counting.
Their objective is computed by the very function a study trial's is (``objective_of``), so the three numbers are
on one scale: with ``auc``, 1.0 is the baseline's best throughout.
"""

from __future__ import annotations

import hashlib
import logging
from dataclasses import dataclass

import numpy as np
import yaml

from orchestrator.rules.errors import UserError
from orchestrator.rules.spec import GridSpec, parse_spec
from orchestrator.tracking.readback import baseline_runs
from orchestrator.tracking.reuse import difference
from orchestrator.tracking.store import client_for
from workers.config import TrialConfig
from workers.records import COUNTED_TAG, KIND_TAG, CellKey, Kind, Status, tag_filter

log = logging.getLogger("auxrl")


def references_prefix(spec: GridSpec) -> str:
    """The tuner's reference experiments are named this, then the digest of what each ran."""
    return f"{spec.name}.tune-references."


def experiments(spec: GridSpec, uri: str) -> list[str]:
    """Where references are looked for, in this order: the spec's experiment, then the tuner's own (newest first)."""
    prefix = references_prefix(spec)
    found = client_for(uri).search_experiments(filter_string=f"name LIKE '{prefix}%'", order_by=["creation_time DESC"])
    return [spec.name, *(e.name for e in found if e.name.startswith(prefix))]


def baseline_of(spec: GridSpec, cell: TrialConfig, uri: str) -> list:
    """The baseline runs (scoring.RunData) of ``cell``'s group that the study is normalised by and read against:
    the first of ``experiments`` that holds a finished one."""
    for experiment in experiments(spec, uri):
        runs = baseline_runs(experiment, cell, tracking_uri=uri)
        if any(r.scorable for r in runs):
            return runs
    return []


@dataclass(frozen=True)
class ReferenceScore:
    """One reference's objective on the study's scale, and where it came from."""

    objective: float | None
    seeds: tuple[int, ...]
    what: str
    """``no OFENet`` / ``OFENet default widths 2x10, lr 0.0003`` (the spec's own OFENet settings: Table 1's widths
    where it sets none)."""

    def line(self, name: str) -> str:
        if self.objective is None:
            return f"  {name:<9} -         {self.what}: no finished run to score"
        return f"  {name:<9} {self.objective:.4f}    {self.what} (seeds {', '.join(map(str, self.seeds))})"


def default_runs(client, experiment_id: str, cell: TrialConfig, seeds) -> dict[int, object]:
    """Seed -> the experiment's finished, counted run of ``cell`` with its resolved config (the default widths),
    for the seeds of ``seeds`` that have one."""
    wanted = {KIND_TAG: Kind.TRIAL, COUNTED_TAG: "true", **CellKey.group_filter(cell.env, cell.algo, cell.her),
              "aux": cell.aux}
    runs = client.search_runs([experiment_id], tag_filter(wanted), max_results=50_000)
    out = {}
    for run in runs:
        found, seed = CellKey.from_tags(run.data.tags)
        if found != cell.cell or seed not in seeds or run.info.status != Status.FINISHED:
            continue
        if difference(run.data.params, cell.model_copy(update={"seed": seed})) is None:
            out[seed] = run
    return out


def defaults_of(client, spec: GridSpec, cell: TrialConfig, uri: str) -> dict[int, object]:
    """Seed -> ``cell``'s run at the default widths, from the first of ``experiments`` that has one of that seed."""
    found: dict[int, object] = {}
    for name in reversed(experiments(spec, uri)):  # the earlier in the list win
        if (experiment := client.get_experiment_by_name(name)) is not None:
            found |= default_runs(client, experiment.experiment_id, cell, spec.tune.seeds)
    return found


def missing_defaults(spec: GridSpec, cells: list[TrialConfig], uri: str) -> list[TrialConfig]:
    """The cells whose default-widths runs lack some seed of ``tune.seeds``."""
    client = client_for(uri)
    return [c for c in cells if len(defaults_of(client, spec, c, uri)) < len(spec.tune.seeds)]


def references_spec_text(spec_text: str, spec: GridSpec, baselines: list[TrialConfig],
                         defaults: list[TrialConfig]) -> str:
    """One grid of the missing references in the spec's experiment, with the spec's own settings: the baseline
    trials (``aux: none``) of ``baselines``' groups and the trials of ``defaults``' cells, each seed of
    ``tune.seeds``. It is named (its experiment too) by its blocks' digest, and its Tune state goes under the
    storage root's ``tune-references/<digest>``: a resume finds the same grid, another set of references makes
    another."""
    data = yaml.safe_load(spec_text)
    data.pop("tune", None)
    seeds = list(spec.tune.seeds)
    blocks = [{"env": [c.env], "algo": [c.algo], "aux": ["none"], "seed": seeds, "her": [c.her]} for c in baselines]
    blocks += [{"env": [c.env], "algo": [c.algo], "aux": [c.aux], "seed": seeds, "her": [c.her]} for c in defaults]
    data["grid"] = blocks
    digest = hashlib.sha256(yaml.safe_dump(blocks).encode()).hexdigest()[:10]
    data["name"] = references_prefix(spec) + digest
    data.setdefault("execution", {})["storage_path"] = str(spec.storage_root / "tune-references" / digest)
    if spec.plugins:  # those --plugin gave as well as the spec's: the trials need them as the studies do
        data["plugins"] = list(spec.plugins)
    return yaml.safe_dump(data, sort_keys=False)


def run_missing_references(spec: GridSpec, spec_text: str, cells: list[TrialConfig], *, address: str | None,
                           uri: str) -> list[TrialConfig]:
    """Run, once, the references the experiment lacks: the baselines ``auc`` needs (any objective: the baseline's
    own objective is shown beside the best) and the default widths. Returns the trials it ran. A reference trial
    that fails stops the tuning before any study starts, with what failed."""
    groups: dict[tuple, TrialConfig] = {}
    for cell in cells:  # a finished baseline is a reference, a degenerate one too (the study then says so)
        if not baseline_of(spec, cell, uri):
            groups.setdefault((cell.env, cell.algo, cell.her), cell)
    defaults = missing_defaults(spec, cells, uri)
    if not groups and not defaults:
        return []
    from orchestrator.driver import submit

    text = references_spec_text(spec_text, spec, list(groups.values()), defaults)
    grid = parse_spec(text, "the tuner's reference grid", check_envs=False)
    said = [f"the baseline of {c.env} {c.algo}{'+her' if c.her else ''}" for c in groups.values()]
    said += [f"{c.env} {c.algo} {c.aux} at the default widths ({c.ofenet_layers}x{c.ofenet_units})" for c in defaults]
    log.info("tune: the references the best is read against, run first in experiment %s (seeds %s): %s",
             grid.name, list(spec.tune.seeds), "; ".join(said))
    resume = (grid.storage_root / grid.name / "tuner.pkl").exists()
    result = submit(grid, text, address=address, tracking_uri=uri, resume=resume, progress=True)
    if result.failed or result.interrupted:
        raise UserError(f"auxrl tune: the reference trials ({'; '.join(said)}) did not all finish "
                        f"({result.failed} failed{', interrupted' if result.interrupted else ''}); see experiment "
                        f"{grid.name}")
    return [*groups.values(), *defaults]


def seed_mean(curves: list[np.ndarray]) -> np.ndarray | None:
    """The seeds' mean curve over the evaluations they all have (the shortest's length)."""
    curves = [c for c in curves if c is not None and len(c)]
    if not curves:
        return None
    n = min(len(c) for c in curves)
    return np.mean([c[:n] for c in curves], axis=0)


def references(spec: GridSpec, cell: TrialConfig, objective, *, uri: str) -> tuple[ReferenceScore, ReferenceScore]:
    """The baseline's and the default widths' objective for ``cell``'s study (``objective``: the curve -> number
    function the study uses, with its scale bound)."""
    base = [r for r in baseline_of(spec, cell, uri) if r.scorable]
    base_mean = seed_mean([np.asarray(r.curve.values) for r in base])
    baseline = ReferenceScore(None if base_mean is None else objective(base_mean),
                         tuple(sorted(r.seed for r in base)), "no OFENet")
    client = client_for(uri)
    found = defaults_of(client, spec, cell, uri)
    curves = []
    for run in found.values():
        history = sorted(client.get_metric_history(run.info.run_id, cell.score_metric), key=lambda m: m.step)
        curves.append(np.array([m.value for m in history]))
    mean = seed_mean(curves)
    what = f"OFENet default widths {cell.ofenet_layers}x{cell.ofenet_units}, lr {cell.ofenet.lr:g}"
    return baseline, ReferenceScore(None if mean is None else objective(mean), tuple(sorted(found)), what)
