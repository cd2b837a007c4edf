"""Whether a store still holds what was written to it: a SQLite file removed (or replaced) while SQLite wrote to it
takes every write with it in silence, so a run or grid asks at its end (``StoreWitness``)."""

from __future__ import annotations

from dataclasses import dataclass

from orchestrator.tracking.uri import sqlite_file


@dataclass(frozen=True)
class StoreWitness:
    """A SQLite store's file as it was when a record was opened in it, to tell at the end whether the record is
    still there: a file removed (or replaced) while SQLite wrote to it takes every write with it in silence."""

    uri: str
    identity: tuple[int, int] | None

    @classmethod
    def of(cls, uri: str) -> StoreWitness:
        path = sqlite_file(uri)
        stat = path.stat() if path is not None and path.exists() else None
        return cls(uri, (stat.st_dev, stat.st_ino) if stat else None)

    def gone(self) -> str | None:
        """Why the store no longer holds what was written to it (one line), or None."""
        path = sqlite_file(self.uri)
        if path is None or self.identity is None:
            return None
        if not path.exists():
            return f"the store's file {path} was removed while it was written: every record written there is gone"
        stat = path.stat()
        if (stat.st_dev, stat.st_ino) != self.identity:
            return (f"the store's file {path} was replaced while it was written: the records written to the old one "
                    "are gone")
        return None
