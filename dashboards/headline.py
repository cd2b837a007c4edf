"""The answer first (issue 49): per env x algo x her, each task's normalised max return and SE80 against the
baseline's, as a difference of seed means with its interval (a bootstrap over seeds where both sides have
MIN_INTERVAL_SEEDS, else said to be none), the seeds' range and a sentence. The report opens with it, and
``auxrl submit`` and ``auxrl status`` close a finished grid with it. The baseline is the reference, shown once."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from dashboards.analysis import MIN_INTERVAL_SEEDS, Cell
from orchestrator.rules.scoring import SE80_AT_START, ScoringGroup


@dataclass(frozen=True)
class Difference:
    """mean(task) - mean(baseline) over their scored seeds, with a percentile bootstrap 95% interval (each side's
    seeds resampled on their own) where both have MIN_INTERVAL_SEEDS; None where a side has no seed."""

    point: float | None
    low: float | None
    high: float | None
    n_task: int
    n_base: int

    @property
    def interval(self) -> str:
        if self.point is None:
            return "-"
        if self.low is None:
            return f"n = {min(self.n_task, self.n_base)}: not an interval"
        return f"[{_signed(self.low)}, {_signed(self.high)}]"

    @property
    def text(self) -> str:
        if self.point is None:
            return "-"
        return f"{_signed(self.point)} " + (f"({self.interval})" if self.low is None else self.interval)


def _signed(x: float) -> str:
    """``+0.38``; a value that rounds to zero is ``+0.00``, never ``-0.00``."""
    return f"{0.0 if abs(x) < 0.005 else x:+.2f}"


def difference(base: np.ndarray, task: np.ndarray, *, reps: int = 2000, seed: int = 0) -> Difference:
    """The one rule of a task-minus-baseline difference (the headline's and ``auxrl report A B``'s)."""
    if not base.size or not task.size:
        return Difference(None, None, None, task.size, base.size)
    point = float(task.mean() - base.mean())
    if min(base.size, task.size) < MIN_INTERVAL_SEEDS:
        return Difference(point, None, None, task.size, base.size)
    rng = np.random.default_rng(seed)
    diffs = (task[rng.integers(0, task.size, (reps, task.size))].mean(1)
             - base[rng.integers(0, base.size, (reps, base.size))].mean(1))
    low, high = np.quantile(diffs, [0.025, 0.975])
    return Difference(point, float(low), float(high), task.size, base.size)


def _values(values: Sequence[float | None]) -> np.ndarray:
    return np.array([v for v in values if v is not None], dtype=float)


def _range(values: np.ndarray) -> str:
    if not values.size:
        return "-"
    low, high = f"{values.min():.2f}", f"{values.max():.2f}"
    return low if values.size == 1 else f"{low} each" if low == high else f"{low}-{high}"


@dataclass(frozen=True)
class Line:
    """One task of one group against its baseline (``aux`` "none": the baseline itself, the reference)."""

    group: ScoringGroup
    aux: str
    norm: np.ndarray
    """The task's scored seeds' normalised max returns."""
    se80: np.ndarray
    """The SE80 of its seeds that reached the threshold."""
    scored: int
    norm_diff: Difference | None
    se80_diff: Difference | None
    reason: str = ""
    """Why the group has no score ("" when it has)."""

    @property
    def reached(self) -> str:
        return f"{self.se80.size}/{self.scored}"

    def sentence(self) -> str:
        """The line in words: ``fsp +0.38 over the baseline, seeds 1.17-1.59, n = 2: too few seeds for an
        interval; SE80 -0.10 (seeds 0.30-0.45, 2/2 reached)``."""
        if self.reason:
            return f"{self.aux}: not scored ({self.reason})"
        if self.norm_diff is None:  # the baseline
            return (f"baseline: normalised max return {self.norm.mean():.2f} (seeds {_range(self.norm)}, "
                    f"n = {self.scored}), SE80 {self._se80_mean()} ({self.reached} reached): the reference")
        d = self.norm_diff
        if d.point is None:
            return f"{self.aux}: no scored seed yet"
        why = (f"n = {min(d.n_task, d.n_base)}: too few seeds for an interval" if d.low is None
               else f"95% interval {d.interval}" + (", which holds 0" if d.low <= 0 <= d.high else ""))
        where = ("level with the baseline (within 0.005)" if abs(d.point) < 0.005
                 else f"{d.point:+.2f} {'over' if d.point > 0 else 'under'} the baseline")
        said = f"{self.aux} {where}, seeds {_range(self.norm)}, {why}"
        s = self.se80_diff
        if s is not None and s.point is not None:
            sooner = "as soon" if abs(s.point) < 0.005 else "sooner" if s.point < 0 else "later"
            said += (f"; SE80 {_signed(s.point)} ({sooner}; seeds {_range(self.se80)}, {self.reached} reached"
                     + ("" if s.low is None else f", 95% interval {s.interval}") + ")")
        else:
            said += f"; SE80: {self.reached} of its seeds reached the threshold"
        if at_start := int((self.se80 == 0).sum()):
            said += f" (SE80 0 for {at_start}: {SE80_AT_START})"
        return said

    def _se80_mean(self) -> str:
        return f"{self.se80.mean():.2f}" if self.se80.size else "-"

    def row(self) -> dict:
        """Its row of the headline table (and headline.csv)."""
        base = self.norm_diff is None
        return {"env": self.group.env, "algo": self.group.algo + ("+her" if self.group.her else ""),
                "task": "baseline (reference)" if base else self.aux,
                "norm max return": "-" if not self.norm.size else f"{self.norm.mean():.2f}",
                "norm max - baseline": "reference" if base else (self.norm_diff.text if not self.reason else "-"),
                "seeds": _range(self.norm), "n": self.scored,
                "SE80": self._se80_mean(), "SE80 - baseline": "reference" if base else
                (self.se80_diff.text if self.se80_diff and not self.reason else "-"),
                "SE80 seeds (reached)": f"{_range(self.se80)} ({self.reached})",
                "in words": self.sentence()}


def headline(cells: Sequence[Cell], *, reps: int = 2000) -> list[Line]:
    """Every scored or unscored group's lines: its baseline first (the reference), then each task."""
    out = []
    for group in dict.fromkeys(c.group for c in cells):
        group_cells = [c for c in cells if c.group == group]
        base = next((c for c in group_cells if c.aux == "none"), None)
        base_norm = _values(base.norm) if base else np.array([])
        base_se80 = _values(base.se80) if base else np.array([])
        for cell in sorted(group_cells, key=lambda c: c.aux != "none"):
            norm, se80 = _values(cell.norm), _values(cell.se80)
            is_base = cell.aux == "none"
            out.append(Line(group, cell.aux, norm, se80, cell.scored,
                            None if is_base else difference(base_norm, norm, reps=reps),
                            None if is_base else difference(base_se80, se80, reps=reps), cell.unscored_reason))
    return out


def sentences(lines: Sequence[Line]) -> list[str]:
    """The headline as text, a paragraph per group (``auxrl submit``, ``auxrl status``, the report's CLI)."""
    out = []
    for group in dict.fromkeys(line.group for line in lines):
        out.append(f"{group.label}:")
        out += [f"  {line.sentence()}" for line in lines if line.group == group]
    return out
