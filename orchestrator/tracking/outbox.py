"""Tracking writes in order, through outages: the ``Outbox`` and its journal on disk.

A recorder queues each write (``Write``: an operation, the key of the run it addresses, plain
arguments) and the outbox sends them in order as soon as the store answers, retrying through a
server restart or a network blip. The retry policy (backoff, the /health probe, what counts as
an outage) lives here and nowhere else.
"""

from __future__ import annotations

import errno
import json
import logging
import os
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from mlflow.entities import Metric, Param, RunTag
from mlflow.tracking import MlflowClient

from orchestrator.rules.errors import first_line
from orchestrator.tracking.uri import TrackingError, health_problem, is_server
from workers.records import tag_filter

log = logging.getLogger("auxrl")
JOURNAL_FORMAT = 1  # of the journal's lines (Write.to_json); bump when Write changes


@dataclass
class Write:
    """One tracking write, addressed by the owner's key (a trial key; None: the parent run).

    Plain data only: ``args`` holds strings and numbers, with metrics as ``[key, value,
    timestamp_ms, step]`` and params and tags as ``[key, value]`` lists, so a journal written by
    one session is read by the next whatever the code in between.
    """

    op: str  # create | update_run | log_batch | set_terminated | delete_tag | log_text
    key: str | None
    args: dict[str, Any] = field(default_factory=dict)
    attempts: int = 0
    """Refusals so far (an outage is not one)."""
    retried: bool = False
    """Sent before, its answer lost or refused, or saved by an earlier session: it may have taken effect (a
    creation then looks for what it would create first)."""

    def to_json(self) -> str:
        return json.dumps(asdict(self), separators=(",", ":"))

    @classmethod
    def from_json(cls, line: str) -> Write:
        data = json.loads(line)
        return cls(op=data["op"], key=data["key"], args=data["args"], attempts=int(data.get("attempts", 0)),
                   retried=True)  # saved undelivered: an earlier session may have sent it


def metric(key: str, value: float, step: int, timestamp_ms: int | None = None) -> list:
    """A metric point as a write carries it."""
    return [key, float(value), int(time.time() * 1000) if timestamp_ms is None else timestamp_ms, int(step)]


def find_run(client: MlflowClient, experiment_id: str, tags: Mapping[str, str]):
    """The experiment's run that holds every one of ``tags``, or None."""
    found = client.search_runs([experiment_id], filter_string=tag_filter(tags), max_results=1)
    return found[0] if found else None


def made_before(client: MlflowClient, experiment_id: str, write: Write, tags: Mapping[str, str]):
    """The run a ``create`` write made on an earlier attempt whose answer was lost (the one holding ``tags``),
    or None. Only a retried write searches: a first attempt cannot have made one, and a search by tag reads
    every run of the experiment, which would make each creation slower as a grid grows."""
    return find_run(client, experiment_id, tags) if write.retried else None


def send_write(client: MlflowClient, run_id: str, write: Write) -> None:
    """Send one write that addresses an existing run."""
    args = write.args
    if write.op == "log_batch":
        client.log_batch(run_id, metrics=[Metric(k, v, t, s) for k, v, t, s in args.get("metrics", ())],
                         params=[Param(k, v) for k, v in args.get("params", ())],
                         tags=[RunTag(k, v) for k, v in args.get("tags", ())])
    elif write.op == "update_run":
        client.update_run(run_id, status=args["status"])
    elif write.op == "set_terminated":
        client.set_terminated(run_id, status=args["status"])
    elif write.op == "delete_tag":
        client.delete_tag(run_id, args["name"])
    elif write.op == "log_text":
        client.log_text(run_id, args["text"], args["artifact_file"])
    else:
        raise ValueError(f"unknown tracking write {write.op!r}")


def disk_full(err: BaseException) -> bool:
    """Whether a store refused a write because its disk is full (SQLite's "database or disk is full", an
    artifact's ENOSPC): nothing is wrong with the write, so it waits for space instead of being dropped."""
    return getattr(err, "errno", None) == errno.ENOSPC or "database or disk is full" in str(err) \
        or "No space left on device" in str(err)


class Outbox:
    """Tracking writes queued in order and sent by ``send`` as soon as the store answers.

    When the store does not answer (a tracking server restarting, a network blip) the writes
    stay queued and are retried with backoff, each retry after a quick probe of ``/health``;
    ``flush()`` never blocks on an outage unless asked to wait. A write the store answers but
    refuses is dropped, with a warning, after ``MAX_ATTEMPTS``. Owners make their writes safe to
    repeat (find-or-create for runs, on a ``retried`` write; metric points keep their queue-time
    timestamp, which the store de-duplicates), because a write whose answer was lost is sent again.

    With a ``journal`` path, writes that wait for the store are also on disk: at the start of
    an outage the queue is written there, and every write queued after it is appended, so a
    driver that dies during an outage loses nothing either (``load`` reads them back). The
    file is removed once the queue is empty. It holds JSON lines of plain data (``Write``), the
    first one a header with the journal's format, so a later version reads it or refuses it.
    """

    MAX_ATTEMPTS = 3
    MAX_BACKOFF = 5.0  # seconds between retries at most; a probe of /health is cheap

    def __init__(self, tracking_uri: str, send: Callable[[Write], None], journal: str | os.PathLike | None = None):
        self.tracking_uri, self._send = tracking_uri, send
        self.journal = None if journal is None else Path(journal)
        self._journal_file = None
        self._writes: deque[Write] = deque()
        self._retry_at = 0.0
        self._backoff = 1.0
        self._outage_since: float | None = None
        self.delivered = 0
        self.peak = 0
        """The longest the queue has been (writes waiting for the store at once)."""
        self.last_error: str | None = None  # the store's last refusal or outage, as one line
        self.dropped: list[str] = []
        """Each write the store refused MAX_ATTEMPTS times, as 'op: reason' (its owner says so: a run whose
        record is incomplete never ends as if it were whole)."""

    def __len__(self) -> int:
        return len(self._writes)

    def put(self, write: Write) -> None:
        self._writes.append(write)
        self.peak = max(self.peak, len(self._writes))
        if self._journal_file is not None:
            self._journal_file.write(write.to_json() + "\n")
            self._journal_file.flush()
        self.flush()

    def saved(self) -> list[Write]:
        """The writes an earlier session left in the journal (none without one)."""
        return self.load(self.journal) if self.journal is not None and self.journal.exists() else []

    def deliver_saved(self, writes: list[Write], wait: float) -> None:
        """Send an earlier session's writes before anything else, then drop its journal."""
        log.info("tracking: delivering %d writes saved by the previous session", len(writes))
        self._writes.extend(writes)
        if not self.flush(wait):
            raise TrackingError(f"tracking server {self.tracking_uri} still unreachable: {len(self)} saved "
                                f"writes kept in {self.journal}")
        self.journal.unlink(missing_ok=True)

    def flush(self, wait: float = 0.0) -> bool:
        """Send queued writes in order; True when none is left. Retries for up to ``wait`` s."""
        deadline = time.monotonic() + wait
        while self._writes:
            now = time.monotonic()
            if now < self._retry_at:
                if now >= deadline:
                    return False
                time.sleep(min(self._retry_at, deadline) - now)
                continue
            if self._outage_since is not None and not self._reachable():
                self._note_outage()
                continue
            write = self._writes[0]
            try:
                self._send(write)
            except Exception as err:
                self.last_error = first_line(err)
                write.retried = True
                if self._is_outage(err):
                    self._note_outage(err)
                    continue
                write.attempts += 1
                if write.attempts >= self.MAX_ATTEMPTS:
                    self._writes.popleft()
                    self.dropped.append(f"{write.op}: {first_line(err)}")
                    log.warning("tracking: dropped %s for %s after %d refusals: %s", write.op,
                                write.key or "the parent run", write.attempts, first_line(err))
                continue
            self._writes.popleft()
            self.delivered += 1
            if self._outage_since is not None:
                log.warning("tracking server %s answers again after %.0f s; delivering %d buffered writes",
                            self.tracking_uri, time.monotonic() - self._outage_since, len(self._writes) + 1)
                self._outage_since, self._backoff = None, 1.0
        self._close_journal(remove=True)
        return True

    def spill(self, path: str | os.PathLike | None = None) -> int:
        """Save the undelivered writes to ``path`` (default: the journal) for the next session."""
        path = Path(path) if path is not None else self.journal
        self._close_journal(remove=False)
        if self._writes and path is not None:
            self._write_all(path)
            self._close_journal(remove=False)
        return len(self._writes)

    @staticmethod
    def load(path: str | os.PathLike) -> list[Write]:
        """The writes saved at ``path``; a line cut short by a crash ends the list. A journal of
        another format (or an older pickled one) is a TrackingError naming the file."""
        lines = Path(path).read_text(errors="replace").splitlines()
        try:
            header = json.loads(lines[0]) if lines else {}
        except ValueError:
            header = {}
        if header.get("journal") != JOURNAL_FORMAT:
            raise TrackingError(f"{path} is a tracking journal of another auxrl version (format "
                                f"{header.get('journal', '?')}, this one reads {JOURNAL_FORMAT}): deliver it with "
                                f"that version's --resume, or remove it (its writes are then lost)")
        writes = []
        for line in lines[1:]:
            try:
                writes.append(Write.from_json(line))
            except (ValueError, KeyError, TypeError):
                break
        return writes

    def _write_all(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self._journal_file = open(path, "w")  # noqa: SIM115 (kept open: later writes are appended)
        self._journal_file.write(json.dumps({"journal": JOURNAL_FORMAT}) + "\n")
        for write in self._writes:
            self._journal_file.write(write.to_json() + "\n")
        self._journal_file.flush()

    def _close_journal(self, *, remove: bool) -> None:
        if self._journal_file is not None:
            self._journal_file.close()
            self._journal_file = None
            if remove and self.journal is not None:
                self.journal.unlink(missing_ok=True)

    def _note_outage(self, err: Exception | None = None) -> None:
        if self._outage_since is None:
            self._outage_since = time.monotonic()
            if err is not None and disk_full(err):
                log.warning("tracking store %s: its disk is full (%s); keeping the writes and retrying: free space "
                            "there and the record is finished, the work goes on", self.tracking_uri, first_line(err))
            else:
                log.warning("tracking server %s does not answer (%s); buffering writes and retrying, the work goes "
                            "on", self.tracking_uri, first_line(err) if err else "unreachable")
            if self.journal is not None:
                self._close_journal(remove=False)
                self._write_all(self.journal)
        self._retry_at = time.monotonic() + self._backoff
        self._backoff = min(self._backoff * 2, self.MAX_BACKOFF)

    def _reachable(self) -> bool:
        """One probe (no retries, at most HEALTH_WAIT_S) before resending into an outage."""
        return health_problem(self.tracking_uri) is None

    def _is_outage(self, err: Exception) -> bool:
        code = getattr(err, "error_code", None)
        if code in ("TEMPORARILY_UNAVAILABLE", "REQUEST_LIMIT_EXCEEDED") or disk_full(err):
            return True  # a full disk is an outage too: the write is kept until space is back, not dropped
        if is_server(self.tracking_uri):
            return not self._reachable()
        return "database is locked" in str(err)

