"""The efficiency map (Fig. 5): per environment, each algorithm x task's normalised max return (mean over all
seeds, bars from the worst to the best seed) against its SE80, with the notes of the cells it cannot place.

SE80 is the seed mean where every seed reached the threshold, else the best seed with a bar to the end of
training. Markers that would hide each other (both algorithms' baselines near (SE80, 1.0), tasks that tie)
are drawn a few points apart on screen, each agent to its own side (its registration's plot style).
"""

from __future__ import annotations

import textwrap
from collections.abc import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib import transforms

from dashboards.analysis import Cell, task_rank
from dashboards.figures import LABELS, suptitle
from workers.agents import AGENTS, agent_style, styles_said
from workers.auxiliary import color
from workers.records import RETURN_METRIC

SE80_MARGIN = 0.12  # data units beyond SE80's [0, 1]: room for the markers' side-by-side offsets


COINCIDE = (0.03, 0.04)  # markers closer than this (SE80 units; fraction of the panel's y span) hide each other


def offset(algo: str, aux: str) -> float:
    """Screen offset (points) of an algorithm x task marker that would coincide with another (both baselines
    near (SE80, 1.0), tasks that tie), so that they stay side by side: TD3 to the left, SAC to the right, a
    step per task."""
    return agent_style(algo).side * 2.5 * (1 + task_rank(aux))


def coinciding(points: Sequence[tuple[float, float, float, float]]) -> list[bool]:
    """For each marker (x, y, y_low, y_high) of one panel: whether another marker lies within COINCIDE of it.
    Only those are shifted on screen; every other marker sits at its values, so the map reads as the table."""
    span = (max((p[3] for p in points), default=0) - min((p[2] for p in points), default=0)) or 1.0
    return [any(j != i and abs(x - q[0]) < COINCIDE[0] and abs(y - q[1]) < COINCIDE[1] * span
                for j, q in enumerate(points)) for i, (x, y, _, _) in enumerate(points)]


def _score_name(cells: Sequence[Cell]) -> str:
    metrics = sorted({r.metric for c in cells for r in c.runs}) or [RETURN_METRIC]
    return " / ".join(m.removeprefix("eval/") for m in metrics)


STEP0_LABEL = "x: SE80 0, met at step 0"  # before training: a weak baseline range, not a fast learner


def efficiency_figure(cells: Sequence[Cell], reading: str = "raw") -> tuple[plt.Figure, list[str]]:
    """Fig. 5 as its caption reads: per task, the normalised max return averaged over all seeds (y,
    bars from the worst to the best seed) against SE80 (x). The SE80 marker is the seed mean only when
    every seed reached the threshold; otherwise the marker sits at the best seed and its bar runs to the
    end of training (SE80 = 1), and a note says so. Returns the figure and its notes."""
    panels = sorted({(c.group.env, c.group.her) for c in cells})
    fig, axes = plt.subplots(1, len(panels), figsize=(4.6 * len(panels), 4.4), squeeze=False)
    notes = []
    for ax, (env, her) in zip(axes[0], panels, strict=True):
        markers, unplaced = [], {}
        panel = [c for c in cells if (c.group.env, c.group.her) == (env, her)]
        several = len({c.group.algo for c in panel}) > 1  # TD3 and SAC share a panel: name each cell's agent
        for cell in panel:
            where = f"{cell.group.label} / {cell.aux}"
            task = LABELS.get(cell.aux, cell.aux)
            name = f"{cell.group.algo}/{task}" if several else task
            norm = np.array([n for n in cell.norm if n is not None])
            reached = np.array([s for s in cell.se80 if s is not None])
            diverged = len(cell.diverged)
            if not norm.size:
                why = cell.unscored_reason or (
                    "every seed diverged" if diverged == len(cell.runs)
                    else f"no finished run that did not diverge ({diverged} diverged)" if diverged
                    else "no finished run")
                notes.append(f"{where}: not drawn ({why})")
                unplaced.setdefault(why, []).append(name)
                continue
            if not reached.size:
                notes.append(f"{where}: not drawn, no seed reached the threshold (normalised max return "
                             f"{norm.mean():.3f}, in the table)")
                unplaced.setdefault("no seed reached the threshold", []).append(name)
                continue
            y = norm.mean()
            if reached.size == norm.size:
                x, xerr = reached.mean(), [[reached.mean() - reached.min()], [reached.max() - reached.mean()]]
            else:
                x, xerr = reached.min(), [[0.0], [1.0 - reached.min()]]
                notes.append(f"{where}: {reached.size} of {norm.size} seeds reached the threshold; the SE80 marker "
                             "is the best seed's, its bar runs to the end of training (no mean)")
            markers.append((cell, where, x, xerr, y, norm))
        # Markers that would coincide (TD3's and SAC's baselines both sit near (SE80, 1.0); tasks that tie) are
        # shifted apart by a few points on screen, so that every cell stays visible; the others sit at their values.
        hidden = coinciding([(x, y, norm.min(), norm.max()) for _, _, x, _, y, norm in markers])
        for (cell, where, x, xerr, y, norm), shifted in zip(markers, hidden, strict=True):
            points = offset(cell.group.algo, cell.aux) if shifted else 0.0
            if points:
                notes.append(f"{where}: marker shifted {abs(points):g} pt {'left' if points < 0 else 'right'} on "
                             "screen, beside another it would hide (its values are in the table)")
            shift = transforms.offset_copy(ax.transData, fig=fig, x=points, units="points")
            bars = ax.errorbar([x], [y], xerr=xerr, yerr=[[y - norm.min()], [norm.max() - y]],
                               fmt=agent_style(cell.group.algo).marker, color=color(cell.aux), capsize=3,
                               label=f"{cell.group.algo}/{LABELS.get(cell.aux, cell.aux)} (n={norm.size})",
                               markerfacecolor="none" if agent_style(cell.group.algo).hollow else None)
            for line in bars[2]:
                line.set_linestyle(agent_style(cell.group.algo).linestyle)
            artists = [bars[0], *bars[1], *bars[2]]
            if any(v == 0.0 for v in cell.se80 if v is not None):
                # SE80 0 (scoring.SE80_AT_START): crossed out so that it never reads as the best point of the map.
                first = not any(line.get_label() == STEP0_LABEL for line in ax.get_lines())
                artists += ax.plot([0.0], [y], marker="x", color="black", markersize=9, linestyle="none",
                                   label=STEP0_LABEL if first else "_nolegend_")  # at the bar's SE80-0 end
            # Drawn in data coordinates (so the axes fit them), then moved by the screen offset.
            for artist in artists:
                artist.set_transform(shift)
        if not markers:  # an empty panel says why on itself, not only in the notes beside it
            _say_empty(ax, unplaced)
        ax.axhline(1.0, color="#999999", linewidth=0.8)
        # SE80 lies in [0, 1]; the margins keep the markers shifted left or right of 0 and 1 inside the axes (a
        # marker drawn outside them would leave its legend entry pointing at nothing).
        ax.set_xlim(-SE80_MARGIN, 1 + SE80_MARGIN)
        ax.set_title(f"{env}{' + HER' if her else ''}")
        ax.set_xlabel("SE80 (fraction of training steps, lower is better)")
        ax.set_ylabel(f"normalised max {_score_name([c for c in cells if (c.group.env, c.group.her) == (env, her)])}")
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:  # below the axes: never over a marker; only cells drawn have one
            ax.legend(fontsize=7, ncol=2 if len(panels) == 1 else 4, loc="upper center", bbox_to_anchor=(0.5, -0.22),
                      frameon=False,
                      title="algorithm/task: mean over seeds (cells with no point are in the notes)", title_fontsize=7)
    left_out = sum(len(c.diverged) for c in cells)
    diverged = f"; {left_out} diverged run{'s' if left_out > 1 else ''} left out (see the notes)" if left_out else ""
    suptitle(fig, "Efficiency map: mean over seeds, bars from worst to best seed; "
                f"{styles_said(sorted({c.group.algo for c in cells}, key=_agent_order))}; scores read from the "
                f"{reading} curves{diverged}")
    fig.tight_layout()
    return fig, notes


def _say_empty(ax: plt.Axes, unplaced: dict[str, list[str]]) -> None:
    """Write on a panel with no marker why each of its cells has none (a degenerate baseline reference, a
    baseline still running) and where its runs can be read instead."""
    lines = ["Nothing to place:"]
    for why, tasks in unplaced.items():
        lines += textwrap.wrap(f"{', '.join(dict.fromkeys(tasks))}: {why}", 46)
    lines += ["", *textwrap.wrap("Each run's curve is in the learning curves; its best and final evaluation "
                                 "in the table.", 46)]
    ax.text(0.5, 0.5, "\n".join(lines), transform=ax.transAxes, ha="center", va="center", fontsize=7.5,
            color="#444444", bbox={"facecolor": "white", "edgecolor": "#bbbbbb", "boxstyle": "round"})


def _agent_order(algo: str) -> tuple[int, str]:
    """The registry's order (the built-in agents first), then names no longer registered."""
    names = list(AGENTS)
    return (names.index(algo), "") if algo in names else (len(names), algo)
