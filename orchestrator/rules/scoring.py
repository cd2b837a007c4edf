"""The one scorer: SE80 and normalised maximum return of each run within its env x algo x her
group (paper Sect. 6), from plain run data. No MLflow, no Ray.

The driver (``summary.csv`` and the ``se80`` / ``norm_max_return`` metrics), ``auxrl report`` and
``auxrl tune`` (its baseline reference) all call it, so one grid gets one answer everywhere.

One rule for the baseline: a group is scored once none of its baseline runs (aux ``none``) is still
to come (pending or running). The reference R0 / Rmax is made from the baseline runs that finished;
failed seeds are left out and the note says how many. No finished baseline run, or one that never
improved on its step-0 score by more than 5% of |R0| (a success score: by more than 0.1, ten points of
success) (degenerate), and the group is not scored. Only
finished runs are scored: a failed run's curve stops early and has no SE80 over the whole training.

A diverged run (a non-finite loss, action, parameter or score: ``diverged_at`` set, or a non-finite
value in its curve, as runs recorded before divergence was detected have) is never scored, whatever
its status, and never part of a reference: no number is computed from NaN.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
from typing import NamedTuple

import numpy as np

from workers.config import SCORES
from workers.metrics import (
    DEGENERATE_FRACTION,
    SUCCESS_MIN_RANGE,
    Curve,
    Reference,
    baseline_reference,
    normalized_max_return,
    se80,
)
from workers.records import ENDED, SUCCESS_RATE_METRIC, Status

# What a run can be scored by (its ``score`` tag names one; workers.config.SCORES).
SCORE_METRICS = tuple(SCORES.values())
# What an SE80 of 0 means, wherever one is shown (the report, its headline, the run's se80_note tag in MLflow).
SE80_AT_START = "the threshold was met at step 0, before any training: a weak baseline range, not a fast learner"


def score_metric(available: Iterable[str], score: str | None = None) -> str:
    """The metric a run is scored by: its ``score`` (tag) when it has one; for runs recorded before
    scores were explicit, success rate where it was logged, else return."""
    if score is not None:
        return SCORES[score]
    names = set(available)
    return SUCCESS_RATE_METRIC if SUCCESS_RATE_METRIC in names else SCORES["return"]


@dataclass(frozen=True)
class RunData:
    """What the scorer needs of one run: its grid axes, status, length and scored curve."""

    key: str
    env: str
    algo: str
    her: bool
    aux: str
    seed: int
    status: str  # workers.records.Status: PENDING, RUNNING, FINISHED, FAILED, KILLED
    total_steps: int
    curve: Curve | None
    metric: str = SCORES["return"]
    diverged_at: int | None = None
    """Env step at which the trial diverged (tag ``auxrl.diverged_at``); None if it did not."""

    @property
    def diverged(self) -> bool:
        """Diverged: recorded as such, or its curve holds a non-finite value (a run recorded before
        divergence was detected)."""
        return self.diverged_at is not None or (self.curve is not None and not np.isfinite(self.curve.values).all())

    @property
    def divergence_step(self) -> int | None:
        """Where it diverged: the recorded step, else the first non-finite point of its curve."""
        if self.diverged_at is not None or self.curve is None:
            return self.diverged_at
        bad = np.nonzero(~np.isfinite(self.curve.values))[0]
        return int(self.curve.steps[bad[0]]) if bad.size else None

    @property
    def scorable(self) -> bool:
        """Finished, with a curve, and not diverged: the only runs a number is computed from."""
        return self.status == Status.FINISHED and self.curve is not None and not self.diverged

    @property
    def group(self) -> ScoringGroup:
        return group_of(self.env, self.algo, self.her)


class ScoringGroup(NamedTuple):
    """The group a run is scored in: its env x algo x her, against that group's baseline runs. The one type of it,
    the scorer's, the report's and MLflow's task views' (orchestrator/tracking/views.py, ``TaskView``); a tuple, as
    cheap to build and compare as the scorer's (env, algo, her) was (it keys every run of a grid)."""

    env: str
    algo: str
    her: bool

    @property
    def label(self) -> str:
        """As the report and the status say it: ``FetchSlideDense-v4 / td3 + HER``."""
        return f"{self.env} / {self.algo}{' + HER' if self.her else ''}"


def group_of(env: str, algo: str, her: bool) -> ScoringGroup:
    """The group a run is scored in: its env x algo x her, against that group's baseline runs."""
    return ScoringGroup(env, algo, bool(her))


@dataclass(frozen=True)
class RunScore:
    run: RunData
    se80: float | None
    """None: not scored, or never reached the threshold (see ``reached``)."""
    reached: bool
    norm_max_return: float | None
    """None: not scored."""
    reference: Reference | None
    note: str
    """About the group's reference (the same for every run of the group); "" when all is well."""

    @property
    def scored(self) -> bool:
        return self.norm_max_return is not None


def group_reference(baseline: Sequence[RunData]) -> tuple[Reference | None, str]:
    """R0 / Rmax of a group from its baseline runs, or None with the reason."""
    if not baseline:
        return None, "no baseline (aux: none) in this group: not scored"
    if any(r.status not in ENDED for r in baseline):
        return None, "baseline not finished yet: not scored"
    finished = [r for r in baseline if r.scorable]
    diverged = sum(r.diverged for r in baseline)
    if not finished:
        why = f" ({diverged} diverged)" if diverged else ""
        return None, f"no finished baseline run{why}: not scored"
    success = finished[0].metric != SCORES["return"]
    ref = baseline_reference([r.curve for r in finished], success=success)
    if ref.degenerate:
        floor = (f"{SUCCESS_MIN_RANGE:g} (a success score's least range: within it is its evaluations' noise)"
                 if ref.min_range >= DEGENERATE_FRACTION * abs(ref.r0) else
                 f"{DEGENERATE_FRACTION:.0%} of |R0| = {abs(ref.r0):.3g}")
        return None, f"baseline range Rmax - R0 = {ref.rmax - ref.r0:.3g} is not above {floor} (degenerate): not scored"
    left_out = len(baseline) - len(finished)
    why = ", ".join(part for part, n in ((f"{left_out - diverged} did not finish", left_out - diverged),
                                         (f"{diverged} diverged", diverged)) if n)
    note = f"reference from {len(finished)} of {len(baseline)} baseline seeds ({why})" if left_out else ""
    return ref, note


def score_runs(runs: Sequence[RunData], *, smooth_k: int = 1) -> list[RunScore]:
    """Every run's score (in the order given), each against its group's baseline reference. ``smooth_k`` > 1
    is the ``smoothed`` reading (docs/scoring.md): every curve, the baseline's included, is scored after a
    trailing mean over that many evaluations; 1 (the driver, status, the tuner) scores them as logged."""
    if smooth_k > 1:
        runs = [replace(r, curve=r.curve.smoothed(smooth_k)) if r.curve is not None and not r.diverged else r
                for r in runs]
    refs: dict[tuple, tuple[Reference | None, str]] = {}
    for group in dict.fromkeys(r.group for r in runs):
        refs[group] = group_reference([r for r in runs if r.group == group and r.aux == "none"])
    out = []
    for run in runs:
        ref, note = refs[run.group]
        if ref is None or not run.scorable:
            out.append(RunScore(run, None, False, None, ref, note))
            continue
        value = se80(run.curve, ref, run.total_steps)
        out.append(RunScore(run, value, value is not None, normalized_max_return(run.curve, ref), ref, note))
    return out
