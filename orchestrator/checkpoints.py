"""A grid trial's checkpoints in Tune's storage, and which one a trial resumes from when the one Tune
names is gone or unreadable.

Tune keeps ``KEEP_CHECKPOINTS`` directories ``checkpoint_NNNNNN`` per trial (orchestrator/rules/costs.py), so
beside a bad newest checkpoint there is usually an intact older one. Two places meet a bad one:

- the driver, when Tune's saved state names checkpoints that no longer exist (a driver SIGKILLed after
  Tune deleted them but before Tune saved its state again): Tune would refuse to restore the trial at
  every attempt, or fail (a traceback) when it deletes one later. ``replace_missing`` forgets the ones
  that are gone and points the trial at one that exists;
- the worker, when the checkpoint exists but does not load (a corrupt or deleted file):
  ``older_checkpoints`` are the ones it falls back to, newest first.

An older checkpoint is always safe to resume from: the records it reports again are at steps the
driver logged already, and the driver drops those. A newer one whose report the driver never got
would leave a gap in the run's curve, so newer ones are used only when no older one exists (Tune
deletes a checkpoint only once it registered newer ones, whose records the driver then logged).
"""

from __future__ import annotations

import logging
import re

from ray import tune

log = logging.getLogger("auxrl")
_NAME = re.compile(r"checkpoint_(\d{6})$")


def _parent(path: str) -> str:
    return path.rstrip("/").rsplit("/", 1)[0]


def index_of(path: str) -> int | None:
    """N of a ``.../checkpoint_NNNNNN`` directory (None for another name)."""
    found = _NAME.search(path.rstrip("/"))
    return int(found.group(1)) if found else None


def name_of(path: str) -> str:
    return path.rstrip("/").rsplit("/", 1)[-1]


def trial_checkpoints(checkpoint: tune.Checkpoint) -> list[tune.Checkpoint]:
    """Every checkpoint directory of ``checkpoint``'s trial that exists (``checkpoint`` itself included
    if it does), oldest first, on the same filesystem."""
    from pyarrow.fs import FileSelector, FileType

    fs = checkpoint.filesystem
    try:
        infos = fs.get_file_info(FileSelector(_parent(checkpoint.path), allow_not_found=True))
    except OSError:
        return []
    found = [(index_of(i.path), i.path) for i in infos if i.type == FileType.Directory]
    return [tune.Checkpoint(path, filesystem=fs) for index, path in sorted(f for f in found if f[0] is not None)]


def older_checkpoints(checkpoint: tune.Checkpoint) -> list[tune.Checkpoint]:
    """The trial's checkpoints older than ``checkpoint``, newest first."""
    index = index_of(checkpoint.path)
    if index is None:
        return []
    return [c for c in reversed(trial_checkpoints(checkpoint)) if index_of(c.path) < index]


def _exists(checkpoint: tune.Checkpoint) -> bool:
    from pyarrow.fs import FileType

    try:
        return checkpoint.filesystem.get_file_info(checkpoint.path).type == FileType.Directory
    except OSError:
        return False


def replace_missing(trial, key: str) -> None:
    """Before Tune restores ``trial`` (a Tune Trial): if the checkpoint its state names is gone, point it
    at the newest older one (else the oldest newer one) and say so in one line. With none left, the
    trial fails with Tune's reason (starting again from step 0 would mix two attempts in one run).
    Uses Tune's trial bookkeeping (Ray 2.61)."""
    manager = trial.run_metadata.checkpoint_manager
    # Kept checkpoints that are gone would make Tune fail (a traceback) when it deletes them later.
    manager._checkpoint_results = [r for r in manager._checkpoint_results if _exists(r.checkpoint)]
    result = trial.latest_checkpoint_result
    if result is None or result.checkpoint is None or _exists(result.checkpoint):
        return
    stale = result.checkpoint
    index = index_of(stale.path)
    others = trial_checkpoints(stale)
    older = [c for c in others if index is not None and index_of(c.path) < index]
    chosen = older[-1] if older else (others[0] if others else None)
    if chosen is None:
        log.error("trial %s: %s, which Tune's saved state names, is gone and no other checkpoint of the trial is "
                  "left: it fails", key, name_of(stale.path))
        return
    from ray.train._internal.session import _TrainingResult

    log.warning("trial %s: %s, which Tune's saved state names, is gone (the driver was killed between Tune's "
                "snapshots): resuming from %s", key, name_of(stale.path), name_of(chosen.path))
    manager._latest_checkpoint_result = _TrainingResult(checkpoint=chosen, metrics=result.metrics)
    if not any(r.checkpoint.path == chosen.path for r in manager._checkpoint_results):
        manager._checkpoint_results.append(manager._latest_checkpoint_result)
    trial.storage.current_checkpoint_index = index_of(chosen.path) + 1  # the next one Tune writes
