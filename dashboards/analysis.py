"""What the report computes from the runs read back from MLflow: pure functions, no I/O.

Groups are env x algo x her (SE80's unit, Sect. 6); within a group, each auxiliary task has
its seeds. Scores come from the one scorer (orchestrator.rules.scoring), the same the driver logs
with, so the report and MLflow agree on every run, a partial grid included.

A diverged run (``RunData.diverged``: tagged so, or NaN / inf in its curve) counts toward its cell's
seeds and is named as diverged; no curve mean, band, final, score or aggregate here is computed from it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from orchestrator.rules.scoring import RunData, ScoringGroup, group_of, score_runs
from orchestrator.tracking.readback import RunRecord
from workers.auxiliary import order as order_tasks
from workers.auxiliary import task_names
from workers.config import CellKey
from workers.metrics import Curve, Reference, smooth
from workers.records import Status


def task_rank(aux: str) -> int:
    """Where a task comes in tables and legends (the task registry's order; combinations after)."""
    return order_tasks([*task_names(), aux]).index(aux)


@dataclass
class Cell:
    """One group x auxiliary task: its runs and their scores (None where undefined)."""

    group: ScoringGroup
    aux: str
    runs: list[RunRecord]
    expected: int | None
    se80: list[float | None] = field(default_factory=list)
    norm: list[float | None] = field(default_factory=list)
    note: str = ""
    """The scorer's note on the group's reference ("" when all is well)."""
    reference: Reference | None = None
    """The group's R0 / Rmax; None: the group is not scored (``note`` says why)."""

    @property
    def key(self) -> CellKey:
        return CellKey(self.group.env, self.group.algo, self.group.her, self.aux)

    @property
    def unscored_reason(self) -> str:
        """Why no run of the cell has a score; "" when the group is scored (its note is then only a remark,
        e.g. that the reference leaves out a diverged baseline seed)."""
        return self.note if self.reference is None else ""

    @property
    def diverged(self) -> list[RunRecord]:
        """Its runs that diverged (left out of every number)."""
        return [r for r in self.runs if has_diverged(r)]

    @property
    def scored(self) -> int:
        """Seeds the scorer scored (finished, not diverged, in a scored group)."""
        return sum(v is not None for v in self.norm)

    @property
    def finals(self) -> list[float]:
        """Last evaluation of each run that has a curve and did not diverge."""
        return [float(curve.values[-1]) for r in self.runs if (curve := result_curve(r)) is not None]

    @property
    def bests(self) -> list[float]:
        """``run_best`` of each run that has one: what is left to read where the group is not scored, e.g. a
        degenerate baseline reference on FetchSlide."""
        return [best for r in self.runs if (best := run_best(r)) is not None]


def run_best(run: RunRecord) -> float | None:
    """A run's best evaluation as logged, in the score's own units (return, or success on a goal env), raw
    whatever the scoring reads; None for a run without a curve or one that diverged (its evaluations are not
    results). The table's "best eval" per seed, and over a cell's seeds ``auxrl status``'s."""
    curve = result_curve(run)
    return None if curve is None else float(curve.values.max())


def result_curve(run: RunRecord) -> Curve | None:
    """The run's scored curve where its evaluations are results: None for a run without one or one that
    diverged. What every number and line of the dashboards is read from."""
    return None if run.curve is None or has_diverged(run) else run.curve


def has_diverged(run: RunRecord) -> bool:
    """The scorer's rule (orchestrator.rules.scoring.RunData.diverged), for a run read back from MLflow."""
    return run.data().diverged


def divergence_step(run: RunRecord) -> int | None:
    return run.data().divergence_step


MIN_INTERVAL_SEEDS = 3
"""Below this many seeds, a spread is shown as its values, never as an interval (a bootstrap of 2 seeds has
at most 3 distinct resamples: its "95% CI" is the two values themselves)."""

BANDS = {"minmax": "min-max across seeds", "se": "mean +- standard error of the seeds",
         "ci": "bootstrap 95% CI of the seed mean"}
"""What a curve's band can span (``auxrl report --band``): se and ci need 2 and 3 seeds, below which no band
is drawn (the legend's seed count says why)."""


def seed_band(curves: Sequence[Curve], k: int = 1, band: str = "minmax", *, reps: int = 1000, seed: int = 0
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(steps, mean, low, high) over seeds on the evaluation steps all of them reached (finite curves
    only: a diverged run's is not drawn as a result); the band as ``band`` says (BANDS), low = high = mean
    where too few seeds make one."""
    if any(not np.isfinite(c.values).all() for c in curves):
        raise ValueError("seed_band: a curve holds NaN or inf (a diverged run): leave it out")
    if band not in BANDS:
        raise ValueError(f"band: choose from {', '.join(BANDS)} (got {band!r})")
    common = curves[0].steps
    for c in curves[1:]:
        common = np.intersect1d(common, c.steps)
    stacked = np.array([smooth(c.values[np.searchsorted(c.steps, common)], k) for c in curves])
    mean, n = stacked.mean(0), len(curves)
    if band == "minmax":
        return common, mean, stacked.min(0), stacked.max(0)
    if band == "se":
        if n < 2:
            return common, mean, mean, mean
        se = stacked.std(0, ddof=1) / np.sqrt(n)
        return common, mean, mean - se, mean + se
    if n < MIN_INTERVAL_SEEDS:
        return common, mean, mean, mean
    rng = np.random.default_rng(seed)
    means = stacked[rng.integers(0, n, (reps, n))].mean(1)  # (reps, steps): each resample's seed mean
    low, high = np.quantile(means, [0.025, 0.975], axis=0)
    return common, mean, low, high


def groups_of(runs: Sequence[RunRecord]) -> dict[ScoringGroup, dict[str, list[RunRecord]]]:
    out: dict[ScoringGroup, dict[str, list[RunRecord]]] = {}
    for run in sorted(runs, key=lambda r: (r.env, r.algo, r.her, r.seed)):
        out.setdefault(group_of(run.env, run.algo, run.her), {}).setdefault(run.aux, []).append(run)
    return out


def missing_runs(runs: Sequence[RunRecord], expected: dict[tuple, int] | None) -> dict[tuple, int]:
    """(env, algo, her, aux) -> how many of the spec's trials have no run yet (none without a spec)."""
    present: dict[tuple, int] = {}
    for r in runs:
        present[r.cell] = present.get(r.cell, 0) + 1
    return {k: n - present.get(k, 0) for k, n in (expected or {}).items() if n > present.get(k, 0)}


def score_cells(runs: Sequence[RunRecord], expected: dict[tuple, int] | None = None, *,
                smooth_k: int = 1) -> list[Cell]:
    """Cells of every group, each run scored by orchestrator.rules.scoring against its group's baseline (on curves
    smoothed over ``smooth_k`` evaluations: the ``smoothed`` reading; 1: as logged)."""
    data = [r.data() for r in runs]
    # Trials of the spec with no run yet are pending for the scorer: a baseline still to come
    # leaves its group unscored, as in the driver.
    for (env, algo, her, aux), count in missing_runs(runs, expected).items():
        data += [RunData(key=f"pending:{env}/{algo}/{her}/{aux}/{i}", env=env, algo=algo, her=her, aux=aux, seed=-1,
                         status=Status.PENDING, total_steps=0, curve=None) for i in range(count)]
    scores = {s.run.key: s for s in score_runs(data, smooth_k=smooth_k)}
    cells = []
    for group, by_aux in groups_of(runs).items():
        for aux in order_tasks(by_aux):
            runs_ = by_aux[aux]
            key = (group.env, group.algo, group.her, aux)
            first = scores[runs_[0].run_id]
            cell = Cell(group, aux, runs_, (expected or {}).get(key), note=first.note, reference=first.reference)
            for r in runs_:
                cell.se80.append(scores[r.run_id].se80)
                cell.norm.append(scores[r.run_id].norm_max_return)
            cells.append(cell)
    return cells


def iqm(values: np.ndarray) -> float:
    """Interquartile mean: the mean of the middle 50% (rliable's aggregate)."""
    values = np.sort(np.asarray(values, dtype=float))
    n = len(values)
    lo, hi = int(np.floor(0.25 * n)), int(np.ceil(0.75 * n))
    return float(values[lo:hi].mean()) if hi > lo else float(values.mean())


def _strata(cells: Sequence[Cell], aux: str) -> list[np.ndarray]:
    return [np.array([v for v in c.norm if v is not None]) for c in cells
            if c.aux == aux and any(v is not None for v in c.norm)]


def stratified_bootstrap(strata: Sequence[np.ndarray], statistic, *, reps: int = 2000, seed: int = 0,
                         alpha: float = 0.05) -> tuple[float, float, float]:
    """Point estimate and percentile CI, resampling runs with replacement within each stratum."""
    rng = np.random.default_rng(seed)
    point = statistic(strata)
    samples = [statistic([s[rng.integers(0, len(s), len(s))] for s in strata]) for _ in range(reps)]
    lo, hi = np.quantile(samples, [alpha / 2, 1 - alpha / 2])
    return point, float(lo), float(hi)


def probability_of_improvement(x: Sequence[np.ndarray], y: Sequence[np.ndarray]) -> float:
    """P(X > Y) averaged over strata (ties count one half), as in rliable."""
    probs = []
    for a, b in zip(x, y, strict=True):
        greater = (a[:, None] > b[None, :]).mean()
        ties = (a[:, None] == b[None, :]).mean()
        probs.append(greater + 0.5 * ties)
    return float(np.mean(probs))


@dataclass(frozen=True)
class Aggregate:
    aux: str
    runs: int
    """Runs aggregated (scored, so none diverged)."""
    iqm: float | None
    """None: no scored run (all diverged)."""
    iqm_low: float | None
    iqm_high: float | None
    p_improve: float | None
    p_low: float | None
    p_high: float | None
    diverged: int = 0
    """This task's runs that diverged, in the cells aggregated over: left out of IQM and P(improvement)."""
    pooled: str = ""
    """What the row pools: its algorithms and how many env groups (``td3 + sac over 5 envs``)."""
    fewest: int = 0
    """The fewest seeds of one stratum (a cell) behind the IQM interval (MIN_INTERVAL_SEEDS: below it, none)."""
    fewest_pair: int = 0
    """The fewest seeds on either side of one task-baseline pair behind P(improvement)'s interval."""



def aggregate(cells: Sequence[Cell], *, reps: int = 2000, seed: int = 0) -> list[Aggregate]:
    """Across environments, per auxiliary task: IQM of normalised max return (stratified
    bootstrap 95% CI) and the probability of improvement over the baseline in the same groups. Diverged
    runs have no score, so they are in neither; ``diverged`` counts them. ``pooled`` says what each row
    pools (every algorithm of ``cells``: call it per algorithm for rows that pool none)."""
    algos = sorted({c.group.algo for c in cells})
    envs = {(c.group.env, c.group.her) for c in cells}
    pooled = f"{' + '.join(algos)} over {len(envs)} env{'s' if len(envs) != 1 else ''}"
    out = []
    for aux in order_tasks(c.aux for c in cells):
        strata = _strata(cells, aux)
        diverged = sum(len(c.diverged) for c in cells if c.aux == aux)
        if not strata:
            if diverged:  # a row that says why there is no number
                out.append(Aggregate(aux, 0, None, None, None, None, None, None, diverged, pooled))
            continue
        point, lo, hi = stratified_bootstrap(strata, lambda s: iqm(np.concatenate(s)), reps=reps, seed=seed)
        p = p_lo = p_hi = None
        fewest_pair = 0
        if aux != "none":
            pairs = [(np.array([v for v in c.norm if v is not None]), np.array([v for v in b.norm if v is not None]))
                     for c in cells if c.aux == aux
                     for b in cells if b.aux == "none" and b.group == c.group]
            pairs = [(a, b) for a, b in pairs if len(a) and len(b)]
            if pairs:
                xs, ys = [a for a, _ in pairs], [b for _, b in pairs]
                n = len(xs)
                fewest_pair = min(min(len(a), len(b)) for a, b in pairs)
                p, p_lo, p_hi = stratified_bootstrap(
                    xs + ys, lambda s, n=n: probability_of_improvement(s[:n], s[n:]), reps=reps, seed=seed)
        out.append(Aggregate(aux, sum(len(s) for s in strata), point, lo, hi, p, p_lo, p_hi, diverged, pooled,
                             fewest=min(len(s) for s in strata), fewest_pair=fewest_pair))
    return out
