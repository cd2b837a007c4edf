"""``auxrl status GRID``: a grid's live state read back from MLflow, without the driver's terminal.

Per env x algo x her x task cell: trials finished / running / failed / stopped / diverged / pending (pending:
the spec's trials with no run yet, or a run not started; stopped: a run interrupted (KILLED: the driver stopped,
a SIGTERM, a Slurm time limit), which ``--resume`` continues from its last checkpoint, so neither a result nor a
failure; diverged: an ended run that went NaN or inf, by its ``auxrl.diverged_at`` tag or, for runs recorded
before that, its curve; counted there only, not as finished or failed), env steps done of the cell's total, the
best finite evaluation so far of the runs that did not diverge, SE80 where the one scorer can score it, and an
ETA. It reads MLflow only, so it works wherever the store is reachable: a grid started by ``ray job submit`` on a
cluster included.

The ETA counts training steps at training rates only: a run's own ``time/steps_per_sec`` (the trial logs it
from the end of its warm-up, whose random steps run far faster; a running run's is the median of its last
readback.RECENT_RATES, so that one slow or fast interval does not swing it), and for trials that have none yet the rates
of orchestrator/rules/costs.py scaled by this grid's pace (the median of measured / benchmarked rate over the runs
that logged one), divided by the trials running now (or the spec's max_concurrent while trials are left to
fill it). Until some run has logged a training rate there is no ETA, and it says so.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from dashboards.analysis import has_diverged, run_best, score_cells, task_rank
from dashboards.headline import Line, headline, sentences
from orchestrator.rules.costs import pace as grid_pace
from orchestrator.rules.costs import steps_per_sec
from orchestrator.tracking.readback import RECENT_RATES, ExperimentRecord, RunRecord
from workers.config import TrialConfig
from workers.records import ACTIVE, Status


@dataclass(frozen=True)
class CellStatus:
    env: str
    algo: str
    her: bool
    aux: str
    finished: int
    running: int
    failed: int
    """Ended FAILED (an error), not diverged."""
    stopped: int
    """Ended KILLED: interrupted, and resumable (``auxrl submit SPEC --resume``)."""
    diverged: int
    pending: int
    steps_done: int
    steps_total: int
    best: float | None
    """Best finite evaluation of its runs that did not diverge; None: none yet."""
    se80: str
    seconds_left: float | None
    """CPU-seconds of training left in the cell (training steps left / training rate); None: no rate known."""
    norm: str = "-"
    """Normalised max return: mean of the scored seeds and how many, or why there is none."""

    @property
    def label(self) -> str:
        return f"{self.env} {self.algo}{'+her' if self.her else ''} {self.aux}"


@dataclass(frozen=True)
class GridStatus:
    grid: str
    cells: list[CellStatus]
    parallel: int
    """Trials at once for the ETA: those running now, or the spec's execution.max_concurrent where it caps
    the grid and trials are left to fill it."""
    notes: list[str]
    measured: int = 0
    """Runs that logged a training rate (what the ETA stands on)."""
    pace: float | None = None
    """Median of measured / benchmarked training rate: how this grid runs against orchestrator/rules/costs.py."""
    running: int = 0
    """Trials running now."""
    headline: list[Line] = field(default_factory=list)
    """Each task against its group's baseline (dashboards.headline), said under a finished grid."""

    @property
    def done(self) -> bool:
        return all(c.running == 0 and c.pending == 0 for c in self.cells)

    @property
    def eta_seconds(self) -> float | None:
        """Seconds until the grid ends at the concurrency of now; None: no trial running, or no rate known."""
        if any(c.seconds_left is None for c in self.cells) or not self.parallel:
            return None
        return sum(c.seconds_left for c in self.cells) / self.parallel


def _training_left(total: int, done: int, warmup: int) -> int:
    """Training steps a trial has left: its steps beyond the warm-up not yet done (warm-up steps are random
    actions, run in a blink next to training, and are not counted)."""
    return max(0, total - max(done, warmup))


# Why a cell has no SE80, in the column's width (the whole reason is a note under the table).
UNSCORED = (("degenerate", "degenerate"), ("no baseline", "no baseline"), ("not finished yet", "baseline runs"),
            ("no finished baseline", "no baseline run"))


def unscored_label(note: str) -> str:
    return next((label for key, label in UNSCORED if key in note), "not scored")


def _norm_text(values: Sequence[float | None], note: str) -> str:
    if note:
        return unscored_label(note)
    scored = [v for v in values if v is not None]
    return f"{np.mean(scored):.2f} (n={len(scored)})" if scored else "-"


def _se80_text(values: Sequence[float | None], note: str, scored: int) -> str:
    if note:
        return unscored_label(note)
    if not scored:
        return "-"
    reached = [v for v in values if v is not None]
    if not reached:
        return f"never (0/{scored})"
    return f"{np.mean(reached):.2f} ({len(reached)}/{scored})"


def grid_status(record: ExperimentRecord) -> GridStatus:
    trials = record.trials()
    notes = [] if trials is not None else ["no grid spec on a parent run: pending trials and totals unknown"]
    notes += record.left_out
    by_cell: dict[tuple, list[RunRecord]] = {}
    for run in record.runs:
        by_cell.setdefault(run.cell, []).append(run)
    planned: dict[tuple, list[TrialConfig]] = {}
    for cfg in trials or []:
        planned.setdefault(cfg.cell, []).append(cfg)
    benchmarked = {key: steps_per_sec(plan[0])[0] for key, plan in planned.items()}
    # every run of the grid, on whichever machines it ran: the ETA is for this grid, read from anywhere
    ratios = [r.steps_per_sec / benchmarked[r.cell] for r in record.runs
              if r.steps_per_sec and r.cell in benchmarked and not has_diverged(r)]
    pace = grid_pace(ratios)
    scored_cells = score_cells(record.runs, record.expected)
    scores = {c.key: c for c in scored_cells}
    for group in dict.fromkeys(c.group for c in scored_cells):  # each unscored group's reason, once
        reason = next(c.unscored_reason for c in scored_cells if c.group == group)
        if reason and "not finished yet" not in reason:
            notes.append(f"{group.label}: SE80 {unscored_label(reason)}: {reason}")
    keys = sorted(set(by_cell) | set(planned), key=lambda k: (k[0], k[1], k[2], task_rank(k[3])))
    cells = []
    for key in keys:
        runs, plan = by_cell.get(key, []), planned.get(key, [])
        running = [r for r in runs if r.status in ACTIVE]
        missing = max(0, len(plan) - len(runs))
        unstarted = plan[len(runs):]  # planned trials with no run yet
        total = sum(r.total_steps for r in runs) + sum(c.steps for c in unstarted)
        done = sum(r.steps_done for r in runs)  # a FINISHED run's steps_done is its total (readback)
        expected_rate = benchmarked[key] * pace if key in benchmarked and pace else None
        seconds: float | None = 0.0
        for left, rate in [(_training_left(r.total_steps, r.steps_done, r.warmup), r.steps_per_sec or expected_rate)
                           for r in running] + [(_training_left(c.steps, 0, c.warmup), expected_rate)
                                                for c in unstarted]:
            if left and not rate:
                seconds = None
                break
            seconds += left / rate if left else 0.0
        diverged = {r.run_id for r in runs if r.status not in ACTIVE and has_diverged(r)}
        best = max((b for r in runs if (b := run_best(r)) is not None), default=None)
        cell = scores.get(key)
        scored = sum(v is not None for v in cell.norm) if cell else 0
        cells.append(CellStatus(
            env=key[0], algo=key[1], her=key[2], aux=key[3],
            finished=sum(r.status == Status.FINISHED and r.run_id not in diverged for r in runs), running=len(running),
            failed=sum(r.status == Status.FAILED and r.run_id not in diverged for r in runs),
            stopped=sum(r.status == Status.KILLED and r.run_id not in diverged for r in runs),
            diverged=len(diverged), pending=missing, steps_done=done, steps_total=total, best=best,
            se80=_se80_text(cell.se80, cell.unscored_reason, scored) if cell else "-",
            norm=_norm_text(cell.norm, cell.unscored_reason) if cell else "-",
            seconds_left=seconds,
        ))
    parallel = running = sum(c.running for c in cells)
    if record.max_concurrent:  # between two trials a slot is briefly free (or all are): the spec's cap holds
        parallel = max(running, min(record.max_concurrent, running + sum(c.pending for c in cells)))
    return GridStatus(record.experiment, cells, parallel, notes, measured=len(ratios), pace=pace, running=running,
                      headline=headline(scored_cells, reps=1000))


def _duration(seconds: float) -> str:
    if seconds < 30:
        return "under a minute"
    minutes = round(seconds / 60)
    return f"{minutes // 60} h {minutes % 60:02d} min" if minutes >= 60 else f"{minutes} min"


def render(status: GridStatus) -> str:
    header = (f"{'cell':<36} {'done':>4} {'run':>4} {'fail':>4} {'stop':>4} {'div':>4} {'pend':>4} {'env steps':>21} "
              f"{'best eval':>10} {'norm max':>15} {'SE80 (reached)':>15}")
    legend = ("best eval: the best evaluation of the cell's score (return; on goal envs success, a fraction of "
              "episodes); norm max: normalised max return, the best evaluation on the scale where the untrained "
              "baseline is 0 and the baseline's best 1, mean of the scored seeds (n); SE80: the fraction of its "
              "training steps a seed took to get 80% of the way from the untrained baseline to the baseline's best "
              "(lower is better), mean of the seeds that got there (reached/scored)")
    lines = [f"grid {status.grid}", header, "-" * len(header)]
    for c in status.cells:
        share = f"{c.steps_done:,}/{c.steps_total:,}"
        best = "-" if c.best is None else f"{c.best:,.1f}" if abs(c.best) >= 100 else f"{c.best:.3g}"
        lines.append(f"{c.label:<36} {c.finished:>4} {c.running:>4} {c.failed:>4} {c.stopped:>4} {c.diverged:>4} "
                     f"{c.pending:>4} "
                     f"{share:>21} {best:>10} {c.norm:>15} {c.se80:>15}")
    done = sum(c.steps_done for c in status.cells)
    total = sum(c.steps_total for c in status.cells)
    counts = {k: sum(getattr(c, k) for c in status.cells)
              for k in ("finished", "running", "failed", "stopped", "diverged", "pending")}
    summary = ", ".join(f"{v} {k}" for k, v in counts.items())
    lines.append("-" * len(header))
    lines.append(f"{summary}; {done:,} of {total:,} env steps ({done / max(total, 1):.0%})")
    eta = status.eta_seconds
    if status.done:
        # What `auxrl submit SPEC --resume` then does (orchestrator.driver.submit): it runs the failed trials
        # again from their last checkpoints, and never the diverged ones (they would diverge again).
        ended = [f"{counts['failed']} failed: auxrl submit SPEC --resume retries them from their last checkpoints"] \
            if counts["failed"] else []
        ended += [f"{counts['diverged']} diverged, not retried: auxrl report names where"] if counts["diverged"] else []
        if counts["stopped"]:  # interrupted, not ended: the grid is not done, only not running
            lines.append(f"stopped, resumable: {counts['stopped']} trial{'' if counts['stopped'] == 1 else 's'} "
                         "interrupted; auxrl submit SPEC --resume continues them from their last checkpoints"
                         + (f" ({'; '.join(ended)})" if ended else ""))
        else:
            lines.append("nothing left to run" + (f" ({'; '.join(ended)})" if ended else ""))
            if status.headline:  # the answer, as the report opens with it
                lines += ["the answer (auxrl report draws it):", *sentences(status.headline)]
    elif not status.parallel:
        lines.append("ETA: unknown (no trial is running now)")
    elif eta is None:
        lines.append("ETA: not yet: no run has logged a training rate (time/steps_per_sec, logged from the end of "
                     "a trial's warm-up)")
    else:
        at_once = f"{status.parallel} trials at once" + (
            f" (execution.max_concurrent; {status.running} running now)" if status.parallel > status.running else "")
        # No pace: every trial left has its own rate, or (a run that logged its last step, not yet ended) none left.
        others = (f"trials without one at orchestrator/rules/costs.py's rates x {status.pace:.2f}, this grid's pace"
                  if status.pace is not None else "no trial left without one")
        logged = f"{status.measured} run{'' if status.measured == 1 else 's'} logged"
        when = _duration(eta)
        when = when if when.startswith("under") else f"about {when}"
        lines.append(f"ETA: {when} at {at_once}: training steps left at the "
                     f"training rates {logged} (a running one's: the median of its last "
                     f"{RECENT_RATES}; {others})")
    lines.append(legend)
    lines += [f"note: {n}" for n in status.notes]
    return "\n".join(lines)
