"""The driver's Tune callback: every trial report to MLflow (via GridRecorder), the live progress
bar, and the one-line account of each failure. Tune pickles it into ``tuner.pkl`` as a small versioned
handle (format, grid, digest) that finds this session's live recorder (``live_grid``)."""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ray import tune
from tqdm.auto import tqdm

from orchestrator.checkpoints import replace_missing
from orchestrator.grid_state import GRID_FORMAT, IncompatibleGrid
from orchestrator.rules.trial_messages import TrialAssignment, TrialReport
from orchestrator.tracking.grid import GridRecorder
from workers.records import FAILURE_TAG, RETRIES_TAG, Status

log = logging.getLogger("auxrl")


@dataclass
class LiveGrid:
    """What this session's callback drives: the grid's recorder, its env steps in all, whether to draw the bar."""

    recorder: GridRecorder
    total_steps: int
    progress: bool


_LIVE: dict[tuple[str, str], LiveGrid] = {}  # (grid, digest) -> this session's recorder


@contextlib.contextmanager
def live_grid(grid: str, digest: str, live: LiveGrid) -> Iterator[LiveGrid]:
    """While the driver runs grid ``grid`` (spec digest ``digest``), the callbacks of that grid, made here or
    restored from ``tuner.pkl``, drive ``live``."""
    _LIVE[(grid, digest)] = live
    try:
        yield live
    finally:
        _LIVE.pop((grid, digest), None)


def live_grids() -> list[LiveGrid]:
    """The grids this process drives now (what a benchmark of the driver samples: their recorders' outboxes)."""
    return list(_LIVE.values())


class RecordingCallback(tune.Callback):
    """Sends every trial report to MLflow (via GridRecorder) and draws the live progress bar.

    Tune pickles it into tuner.pkl: it pickles as a handle (format, grid, digest) and, restored in
    a later session, drives that session's recorder (its tracking URI, its outbox).
    """

    def __init__(self, grid: str, digest: str):
        self.grid, self.digest = grid, digest
        self._steps: dict[str, int] = {}
        self._before: dict[str, int] = {}
        """Each trial's env steps when this session took it up: all of them for one finished in an earlier
        session, its checkpoint's for one resumed from it, 0 for one started afresh."""
        self._bar = None

    def __getstate__(self) -> dict:
        return {"format": GRID_FORMAT, "grid": self.grid, "digest": self.digest}

    def __setstate__(self, state: dict) -> None:
        found = state.get("format") if isinstance(state, dict) else None
        if found != GRID_FORMAT:
            raise IncompatibleGrid(f"callback state of format {found} (this auxrl reads {GRID_FORMAT})")
        self.__init__(state["grid"], state["digest"])

    @property
    def _live(self) -> LiveGrid:
        return _LIVE[(self.grid, self.digest)]

    @property
    def recorder(self) -> GridRecorder:
        return self._live.recorder

    @property
    def total_steps(self) -> int:
        return self._live.total_steps

    @staticmethod
    def key(trial) -> str:
        return TrialAssignment.key_of(trial.config)

    def setup(self, **info: Any) -> None:
        self._bar = tqdm(total=self.total_steps, desc="grid", unit="step", disable=not self._live.progress,
                         dynamic_ncols=True, mininterval=1.0, smoothing=0.1)
        for row in self.recorder.score():  # trials finished in an earlier session
            if row["status"] == Status.FINISHED:
                self._steps[row["key"]] = self._before[row["key"]] = self.recorder.trials[row["key"]].steps
        self._refresh()

    def progress(self) -> tuple[int, int]:
        """Env steps of the grid done, and of those, done before this session: the bar's rate and time left
        count only what this session trained (after --resume, the steps restored from checkpoints and the
        trials finished earlier made a grid of hours look like minutes)."""
        return min(sum(self._steps.values()), self.total_steps), sum(self._before.values())

    def _refresh(self) -> None:
        if self._bar is None:
            return
        self._bar.n, self._bar.initial = self.progress()  # tqdm's rate: (n - initial) / elapsed
        # The counts `auxrl status` prints, from the same record (Tune lists only the trials it has created).
        counts = self.recorder.counts()
        said = " ".join(f"{v} {k}" for k, v in counts.items() if v or k not in ("diverged", "stopped"))
        self._bar.set_postfix_str(said, refresh=False)
        self._bar.refresh()

    def on_step(self, iteration: int, trials: list, **info: Any) -> None:
        self.recorder.flush()  # retries buffered writes once due (returns at once during an outage)

    def on_trial_start(self, iteration: int, trials: list, trial, **info: Any) -> None:
        # Tune restores the trial right after this call: a checkpoint its saved state names that is gone
        # (a driver SIGKILLed between Tune's snapshots) is replaced by one that exists, not failed on.
        replace_missing(trial, self.key(trial))
        if self.recorder.status(self.key(trial)) == Status.FAILED:  # a failed trial retried by --resume
            self.recorder.untag(self.key(trial), FAILURE_TAG)
        self.recorder.start(self.key(trial))
        self._refresh()

    def on_trial_result(self, iteration: int, trials: list, trial, result: dict, **info: Any) -> None:
        key, report = self.key(trial), TrialReport.from_result(result)
        if (start := report.start) is not None:  # the first result of each start
            self.recorder.describe(key, start.run_params, start.run_tags)
            for note in start.notes:  # e.g. the checkpoint it skipped as unreadable
                log.warning("trial %s: %s", key, note)
            self._before.setdefault(key, start.resumed_from)  # a retry in this session keeps the first
        self.recorder.log_records(key, report.records)
        if (divergence := report.divergence) is not None:
            self.recorder.diverged(key, divergence)
            log.error("trial %s failed for good: %s (not retried: it would diverge again)", key, divergence.reason)
        self._steps[key] = report.env_step
        self._refresh()

    def on_trial_recover(self, iteration: int, trials: list, trial, **info: Any) -> None:
        self.recorder.tag(self.key(trial), RETRIES_TAG, str(trial.run_metadata.num_failures))
        log.warning("trial %s failed (%s); retrying from its last checkpoint", self.key(trial), _error_of(trial))

    def on_trial_complete(self, iteration: int, trials: list, trial, **info: Any) -> None:
        key = self.key(trial)
        if self.recorder.status(key) != Status.FAILED:  # a diverged trial returns normally; it is FAILED already
            self.recorder.finish(key, Status.FINISHED)
        self._steps[key] = self.recorder.trials[key].steps
        self.recorder.score(only_group_of=key)  # scores the group once its baseline is complete
        self._refresh()

    def on_trial_error(self, iteration: int, trials: list, trial, **info: Any) -> None:
        reason = _error_of(trial)
        self.recorder.finish(self.key(trial), Status.FAILED, reason)
        log.error("trial %s failed for good: %s", self.key(trial), reason)
        self._refresh()

    def on_experiment_end(self, trials: list, **info: Any) -> None:
        rows = self.recorder.score()
        self.recorder.write_summary(rows)
        if self._bar is not None:
            self._refresh()
            self._bar.close()


def _error_of(trial) -> str:
    """The last line of the trial's error (the exception), not the whole remote traceback."""
    try:
        text = Path(trial.error_file).read_text() if trial.error_file else ""
    except OSError:
        text = ""
    lines = [line.strip() for line in text.strip().splitlines() if line.strip()]
    return lines[-1] if lines else "unknown error (see the Tune trial logs)"
