"""SE80 and normalised maximum return (paper Sect. 6), as pure functions over learning curves.

For one environment x algorithm (x HER) group, the baseline (``aux: none``) runs define
R0 = mean of the seeds' step-0 evaluations and Rmax = maximum of the baseline's seed-mean
curve. threshold = R0 + 0.8 (Rmax - R0). A run's SE80 is the first training step whose
evaluation reaches the threshold, divided by the total training steps (lower is better); its
normalised max return is (max of its curve - R0) / (Rmax - R0). Returns may be negative, so
nothing is ever divided by a raw return.

Two readings of "the maximum return of the baseline" (docs/scoring.md): ``raw`` scores the curves as
evaluated; ``smoothed`` scores them after the trailing mean the report draws them with (the paper's
figures are "smoothed slightly"), R0 unchanged (a trailing mean keeps the first point).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

SE80_FRACTION = 0.8
# A baseline whose range Rmax - R0 is below this fraction of |R0| normalises nothing: every ratio by it
# would be noise blown up (FetchSlideDense's dense return without HER moves by a few percent at most).
DEGENERATE_FRACTION = 0.05
# A success score (a fraction of evaluation episodes) starts near 0, where a fraction of |R0| is no floor at
# all: a baseline that gains fewer than 10 points of success over its start (10 of FetchSlide's 100
# episodes; one lucky episode of 10) is within its evaluation's noise (at 3% success over 100 episodes one
# evaluation's sd is 1.7 points, and the best of 30 of them lands a few points up by chance), and a ratio by
# that range would rank tasks by noise. So a success score's baseline must gain more than this, too.
SUCCESS_MIN_RANGE = 0.1


@dataclass(frozen=True, slots=True)
class Curve:
    """One run's evaluation curve: scores at increasing training steps, the first at step 0."""

    steps: np.ndarray
    values: np.ndarray

    @classmethod
    def of(cls, steps: Sequence[float], values: Sequence[float]) -> Curve:
        s, v = np.asarray(steps, dtype=float), np.asarray(values, dtype=float)
        if s.shape != v.shape or s.ndim != 1 or s.size == 0:
            raise ValueError(f"a curve needs equally long, non-empty 1-d steps and values (got {s.shape}, {v.shape})")
        if np.any(np.diff(s) <= 0):
            raise ValueError("curve steps must be strictly increasing")
        return cls(s, v)


    def smoothed(self, k: int) -> Curve:
        """The curve under a trailing mean over ``k`` evaluations (``smooth``); itself for k <= 1."""
        return self if k <= 1 else Curve(self.steps, smooth(self.values, k))


def smooth(values: np.ndarray, k: int) -> np.ndarray:
    """Trailing moving average over k evaluations (k = 1: none); the first points average fewer, so the
    step-0 value is kept."""
    if k <= 1:
        return values
    cumsum = np.cumsum(np.insert(values, 0, 0.0))
    idx = np.arange(1, len(values) + 1)
    lo = np.maximum(idx - k, 0)
    return (cumsum[idx] - cumsum[lo]) / (idx - lo)


SE80_READINGS = ("raw", "smoothed")
"""What R0, Rmax, the 80% crossing and a run's maximum are read from: the evaluations as logged, or the
curves under the report's trailing mean (docs/scoring.md)."""


@dataclass(frozen=True, slots=True)
class Reference:
    """R0 and Rmax of a group's baseline."""

    r0: float
    rmax: float
    min_range: float = 0.0
    """The least Rmax - R0 that normalises anything besides DEGENERATE_FRACTION of |R0| (success scores:
    SUCCESS_MIN_RANGE)."""

    @property
    def threshold(self) -> float:
        return self.r0 + SE80_FRACTION * (self.rmax - self.r0)

    @property
    def degenerate(self) -> bool:
        """The baseline's range is (next to) nothing: it never improved on its untrained score by more
        than DEGENERATE_FRACTION of |R0| (and ``min_range``), so nothing can be normalised by it."""
        return not self.rmax - self.r0 > self.floor

    @property
    def floor(self) -> float:
        """The range Rmax - R0 must exceed to normalise anything."""
        return max(DEGENERATE_FRACTION * abs(self.r0), self.min_range)


def baseline_reference(baseline: Sequence[Curve], *, success: bool = False) -> Reference:
    """R0 and Rmax from the baseline runs (seed-mean over the evaluation steps they share); ``success``: the
    curves are success scores (fractions of episodes), whose range must exceed SUCCESS_MIN_RANGE."""
    if not baseline:
        raise ValueError("no baseline runs: SE80 and normalised return need the group's 'none' runs")
    if any(c.steps[0] != 0 for c in baseline):
        raise ValueError("every baseline curve must start with an evaluation at step 0")
    common = baseline[0].steps
    for c in baseline[1:]:
        common = np.intersect1d(common, c.steps)
    mean_curve = np.mean([c.values[np.searchsorted(c.steps, common)] for c in baseline], axis=0)
    r0 = float(np.mean([c.values[0] for c in baseline]))
    return Reference(r0=r0, rmax=float(mean_curve.max()), min_range=SUCCESS_MIN_RANGE if success else 0.0)


def se80(curve: Curve, ref: Reference, total_steps: float) -> float | None:
    """Fraction of the training steps needed to first reach the threshold; None if never reached."""
    if ref.degenerate:
        return None
    if total_steps <= 0:
        raise ValueError("total_steps must be positive")
    reached = np.nonzero(curve.values >= ref.threshold)[0]
    return float(curve.steps[reached[0]] / total_steps) if reached.size else None


def normalized_max_return(curve: Curve, ref: Reference) -> float | None:
    """(max of the curve - R0) / (Rmax - R0): 1.0 is the baseline's best; None if degenerate."""
    if ref.degenerate:
        return None
    return float((curve.values.max() - ref.r0) / (ref.rmax - ref.r0))
