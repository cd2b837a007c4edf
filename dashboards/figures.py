"""The report's learning curves (Figs. 3, 4) and OFENet's auxiliary loss: one figure per algorithm (and HER
setting), a panel per environment, a line per auxiliary task, drawn from the runs read back from MLflow.

A line is the seed mean of the (smoothed) curves with a band across seeds (min-max by default); a run that
diverged is drawn in neither, and its legend entry and the caption say how many.
"""

from __future__ import annotations

import textwrap
from collections.abc import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from dashboards.analysis import BANDS, MIN_INTERVAL_SEEDS, has_diverged, result_curve, seed_band
from orchestrator.tracking.readback import RunRecord
from workers.auxiliary import color
from workers.auxiliary import order as order_tasks
from workers.metrics import Curve
from workers.records import RETURN_METRIC, SUCCESS_ANY_METRIC, SUCCESS_RATE_METRIC

LABELS = {"none": "baseline"}


def suptitle(fig: plt.Figure, text: str) -> None:
    """A suptitle wrapped to the figure's width (single-panel figures are narrow)."""
    width_chars = max(30, int(fig.get_figwidth() * 11))
    fig.suptitle(textwrap.fill(text, width_chars, break_on_hyphens=False), fontsize=10)


# What each score metric is called on an axis (the runs' ``score`` tag picks the metric).
SCORE_LABELS = {RETURN_METRIC: "return", SUCCESS_ANY_METRIC: "success at any step (fraction of episodes)",
                SUCCESS_RATE_METRIC: "success at the last step (fraction of episodes)"}


def _ylabel(runs: Sequence[RunRecord]) -> str:
    metrics = sorted({r.metric for r in runs}) or [RETURN_METRIC]
    return " / ".join(SCORE_LABELS.get(m, m) for m in metrics)


def smoothing_for(runs: Sequence[RunRecord], smooth_k: int) -> int:
    """The smoothing actually used: never longer than a third of the shortest curve drawn."""
    lengths = [len(c.steps) for r in runs if (c := result_curve(r)) is not None]
    return max(1, min(smooth_k, min(lengths) // 3)) if lengths else 1


def smoothing_text(runs: Sequence[RunRecord], asked: int) -> str:
    """What the caption says of the smoothing: the trailing mean used and, where it is shorter than
    ``--smooth`` asked, why (a third of the shortest curve drawn at most)."""
    used = smoothing_for(runs, asked)
    what = f"trailing mean over {used} evaluations" if used > 1 else "not smoothed"
    if used < asked:
        shortest = min(len(c.steps) for r in runs if (c := result_curve(r)) is not None)
        what += f" (--smooth {asked} is capped at a third of the shortest curve, {shortest} evaluations)"
    return what + (" (the table's final is the last evaluation)" if used > 1 else "")


def legend_below(ax) -> None:
    """The panel's legend under its axes, never over a curve (the early curves are where a legend inside sat)."""
    entries = len(ax.get_legend_handles_labels()[1])
    ax.legend(fontsize=8, title="task (seeds)", title_fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.2),
              ncol=min(entries, 3) or 1, frameon=False)


def curves_figure(runs: Sequence[RunRecord], algo: str, her: bool, smooth_k: int,
                  all_runs: Sequence[RunRecord] | None = None, band: str = "minmax") -> plt.Figure:
    """Seed mean and min-max band of the runs that did not diverge; diverged runs are left out of both,
    and their legend entry (and the caption) says how many. The trailing mean is ``smooth_k`` capped at a
    third of the shortest curve of ``all_runs`` (the report's: one smoothing for every figure and score)."""
    envs = sorted({r.env for r in runs})
    all_runs = runs if all_runs is None else all_runs
    asked, smooth_k = smooth_k, smoothing_for(all_runs, smooth_k)
    fig, axes = plt.subplots(1, len(envs), figsize=(4.2 * len(envs), 4.0), squeeze=False)
    for ax, env in zip(axes[0], envs, strict=True):
        env_runs = [r for r in runs if r.env == env and (r.curve is not None or has_diverged(r))]
        for drawn, aux in enumerate(order_tasks(r.aux for r in env_runs)):
            curves = [r.curve for r in env_runs if r.aux == aux and not has_diverged(r)]
            diverged = sum(has_diverged(r) for r in env_runs if r.aux == aux)
            label = f"{LABELS.get(aux, aux)} ({len(curves)}" + (f"; {diverged} diverged)" if diverged else ")")
            if not curves:  # every seed diverged: a legend entry only, so that the panel says so
                ax.plot([], [], color=color(aux), marker="x", linestyle="none", label=label)
                continue
            steps, mean, low, high = seed_band(curves, smooth_k, band)
            # Each task drawn thinner than the one before, so that a curve another one lies on stays in
            # sight as a border (FetchSlide's fsp and fsdp, flat at the same success all along).
            ax.plot(steps, mean, color=color(aux), label=label, linewidth=max(0.8, 2.6 - 0.45 * drawn))
            ax.fill_between(steps, low, high, color=color(aux), alpha=0.2, linewidth=0)
        ax.set_title(env)
        ax.set_xlabel("training steps")
        ax.set_ylabel(_ylabel(env_runs))
        ax.grid(alpha=0.3)
        legend_below(ax)
    fewest = {"se": 2, "ci": MIN_INTERVAL_SEEDS}.get(band, 1)
    few = f" (none where fewer than {fewest} seeds)" if fewest > 1 else ""
    title = f"{algo.upper()}{' + HER' if her else ''}: seed mean, band = {BANDS[band]}{few}, " + \
        smoothing_text(all_runs, asked)
    diverged = sum(has_diverged(r) for r in runs)
    suptitle(fig, title + (f"; {diverged} diverged run{'s' if diverged > 1 else ''} not drawn (legend: seeds drawn; "
                         "diverged)" if diverged else ""))
    fig.tight_layout()
    return fig


def aux_loss_figure(runs: Sequence[RunRecord], algo: str, her: bool) -> plt.Figure | None:
    """OFENet's auxiliary loss per task (seed mean, min-max band, log scale): over the loss of predicting
    the batch's mean target where every run of the task logged it (1: OFENet predicts nothing beyond the
    mean, as rwp would on a constant reward), else as logged. None when no run trains an OFENet."""
    learners = [r for r in runs if r.aux_loss is not None and not has_diverged(r)]
    if not learners:
        return None
    envs = sorted({r.env for r in learners})
    fig, axes = plt.subplots(1, len(envs), figsize=(4.2 * len(envs), 4.0), squeeze=False)
    for ax, env in zip(axes[0], envs, strict=True):
        env_runs = [r for r in learners if r.env == env]
        relative_anywhere = False
        for aux in order_tasks(r.aux for r in env_runs):
            task_runs = [r for r in env_runs if r.aux == aux]
            relative = all(r.aux_target_var is not None for r in task_runs)
            curves = [_unexplained(r) if relative else r.aux_loss for r in task_runs]
            steps, mean, low, high = seed_band(curves)
            label = f"{LABELS.get(aux, aux)} ({len(curves)})" + ("" if relative else ", MSE as logged")
            ax.plot(steps, mean, color=color(aux), label=label)
            ax.fill_between(steps, low, high, color=color(aux), alpha=0.2, linewidth=0)
            relative_anywhere |= relative
        ax.set_yscale("log")
        ax.set_title(env)
        ax.set_xlabel("training steps")
        ax.set_ylabel("aux loss / loss of predicting the mean" if relative_anywhere else "aux loss (MSE)")
        if relative_anywhere:
            ax.axhline(1.0, color="#888888", linewidth=0.8, linestyle="--")
        ax.grid(alpha=0.3, which="both")
        legend_below(ax)
    suptitle(fig, f"{algo.upper()}{' + HER' if her else ''}: OFENet's auxiliary loss, seed mean, band = min-max; "
                "over the loss of predicting the batch's mean target (dashed: 1, nothing learned beyond the mean)")
    fig.tight_layout()
    return fig


def _unexplained(run: RunRecord) -> Curve:
    """aux/loss over aux/target_var at the steps both were logged (the same reports)."""
    loss, spread = run.aux_loss, run.aux_target_var
    common, i, j = np.intersect1d(loss.steps, spread.steps, return_indices=True)
    return Curve(common, loss.values[i] / np.maximum(spread.values[j], 1e-12))
