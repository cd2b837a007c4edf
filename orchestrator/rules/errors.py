"""The one kind of error the command line reports as a single line (exit status 2, no traceback):
bad input, or a service that cannot be used as asked. Nothing has been started when it is raised."""


import re

from workers.config import cut

MAX_LINES = 30  # of one error message as printed (a spec with many problems lists the first ones)
_CREDENTIALS = re.compile(r"(\b[a-z][a-z0-9+.-]*://[^/:@\s]*):[^@\s/]*@", re.IGNORECASE)


class UserError(Exception):
    """Reported as ``auxrl COMMAND: error: MESSAGE``; the message names the input and what to do."""


class SubmitError(UserError):
    """A grid that cannot be submitted as asked (reported in one line, nothing started)."""


def redact(text: str) -> str:
    """``postgresql://user:secret@host/db`` -> ``postgresql://user:***@host/db``: a password in a URI is
    never printed or logged."""
    return _CREDENTIALS.sub(r"\1:***@", text)


_CONTROL = re.compile(r"[\x00-\x08\x0b-\x1f\x7f-\x9f\u202a-\u202e\u2066-\u2069]")


def inert(text: str) -> str:
    """Text from outside (a tag, a run's name, a plugin's error) made safe for a terminal: every control character
    but newline and tab (ESC, BEL, carriage return, the C1 set: title changes, screen clears, a line written over)
    and the bidirectional overrides (text shown in another order than it reads) shown as its escape (``\\x1b``,
    ``\\u202e``), everything else unchanged."""
    return _CONTROL.sub(lambda m: f"\\x{ord(m.group()):02x}" if ord(m.group()) < 256 else f"\\u{ord(m.group()):04x}",
                        text)


def bounded(message: str) -> str:
    """What the command line prints of an error: credentials redacted, each line cut to a few hundred
    characters and at most MAX_LINES lines (a value is never echoed whole)."""
    lines = [cut(line, 400) for line in inert(redact(message)).splitlines()] or [""]
    more = f"\n... and {len(lines) - MAX_LINES} more lines" if len(lines) > MAX_LINES else ""
    return "\n".join(lines[:MAX_LINES]) + more


def first_line(err: BaseException, limit: int = 300) -> str:
    """An exception as one short line: its type and the first line of its message, or, for a database error
    SQLAlchemy wraps (whose first line can be its advice on autoflush), the line that names the driver's error
    (``(sqlite3.OperationalError) database or disk is full``)."""
    lines = str(err).splitlines() or [""]
    cause = next((line.strip() for line in lines if line.lstrip().startswith(("(sqlite3.", "(psycopg"))), None)
    return f"{type(err).__name__}: {(cause or lines[0])[:limit]}"


def writable_dir_problem(path: str | None) -> str | None:
    """Why files cannot be written under directory ``path`` (created later if missing), else None.

    Checked by creating (and removing) a temporary file in the nearest directory that exists, so
    that nothing is left behind and a read-only mount, a file in the way or a missing permission
    shows before any work is done, not at the first checkpoint.
    """
    import tempfile
    from pathlib import Path

    if path is None:
        return None
    target = Path(path).expanduser().absolute()
    existing = target
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        return f"{existing} is not a directory"
    try:
        with tempfile.TemporaryFile(dir=existing):
            pass
    except OSError as err:
        return f"cannot write in {existing}: {err.strerror or err}"
    return None
