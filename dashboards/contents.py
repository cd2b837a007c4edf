"""What a report holds (``Report``): its figures, scored cells, aggregates, tables, notes and the SE80 reading
its scores were read by; built by dashboards.report, written by dashboards.page."""

from __future__ import annotations

from dataclasses import dataclass, field

import matplotlib.pyplot as plt

from dashboards.analysis import Aggregate, Cell
from dashboards.headline import Line


@dataclass
class Report:
    figures: dict[str, plt.Figure]
    cells: list[Cell]
    aggregates: list[Aggregate]
    notes: list[str]
    table_rows: list[dict]
    numbers: list[dict]
    experiment_id: str = ""
    ui_base: str | None = None
    """MLflow's UI where it is known (a tracking server's): the page's run links are absolute there."""
    se80_reference: str = "raw"
    """What the scores are read from (workers.metrics.SE80_READINGS): raw or smoothed curves."""
    smoothing: int = 1
    """The trailing mean of the drawn curves (and, under the smoothed reading, of the scored ones)."""
    machines: list[dict] = field(default_factory=list)
    """Machine and code rows: CPU, ISA, precision, commit, and how many runs each."""
    headline: list[Line] = field(default_factory=list)
    """The answer first: each task against its group's baseline (dashboards.headline)."""

    @property
    def reading(self) -> str:
        """The SE80 reading in one sentence (the page's header, the efficiency map, "How to read this")."""
        return reading_text(self.se80_reference, self.smoothing)


def reading_text(reading: str, smoothing: int) -> str:
    """Which SE80 reading a report's scores use (docs/scoring.md), said for its reader."""
    what = "R0, Rmax, each run's maximum and its first step at the 80% threshold are read from"
    if reading == "raw":
        return (f"{what} the evaluations as logged (auxrl's default; MLflow's se80 and norm_max_return metrics are "
                "the same)")
    mean = f"a trailing mean over {smoothing} evaluation{'s' if smoothing > 1 else ''}"
    same = " (1: the same as raw)" if smoothing <= 1 else ""
    return (f"{what} every curve under {mean}{same}, as drawn in the learning curves (R0 is unchanged: the mean "
            "keeps the step-0 point); MLflow's se80 and norm_max_return metrics are the raw reading")
