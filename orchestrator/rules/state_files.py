"""The state files auxrl keeps beside its work (``auxrl-grid.json`` beside Tune's files, ``auxrl-run.json``
beside a run's checkpoint, a local cluster's ``cluster.json``): one behaviour for all. A file is written
atomically (a temporary file, then renamed over it: a crash leaves the old one or the new one, never half),
holds a JSON object with its ``format``, and is read back as that object, or ``None`` where there is none. One
that cannot be read, is not an object, or is of another format is a ``StateFileError`` naming the file and what
to do, in one line."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

from orchestrator.rules.errors import UserError


class StateFileError(UserError):
    """A state file that cannot be used; the message names it, why, and what to do."""


def write_state(path: str | os.PathLike, data: dict[str, Any], fmt: int) -> None:
    """``data`` with ``format: fmt`` at ``path``, atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)  # one per writer
    try:
        with os.fdopen(fd, "w") as f:
            f.write(json.dumps({**data, "format": fmt}, indent=2) + "\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def read_state(path: str | os.PathLike, fmt: int, *, what: str, remedy: str, legacy: bool = False
               ) -> dict[str, Any] | None:
    """The object at ``path`` (``None`` where there is no file); a StateFileError where it cannot be read, is
    not a JSON object, or is of another format than ``fmt`` (``legacy``: a file without one is taken as
    ``fmt``, written before it had one). ``what`` names the file's job, ``remedy`` what the user can do."""
    path = Path(path)
    if not path.exists():
        return None
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError, UnicodeDecodeError) as err:
        raise StateFileError(f"{path} ({what}) cannot be read ({type(err).__name__}: cut short or edited?): "
                             f"{remedy}") from None
    if not isinstance(data, dict):
        raise StateFileError(f"{path} ({what}) does not hold a JSON object: {remedy}")
    found = data.get("format", fmt if legacy else None)
    if found != fmt:
        raise StateFileError(f"{path} ({what}) is of format {found}, this auxrl reads {fmt} (written by another "
                             f"auxrl version): {remedy}")
    return data


def load_state(path: str | os.PathLike, cls: type, fmt: int, *, what: str, remedy: str):
    """``cls(**object)`` of the state file at ``path`` (``read_state``'s rules); None where there is none; a
    StateFileError where its keys are not ``cls``'s."""
    data = read_state(path, fmt, what=what, remedy=remedy)
    if data is None:
        return None
    try:
        return cls(**data)
    except TypeError:
        raise StateFileError(f"{path} ({what}) does not hold one: {remedy}") from None
