"""What every recorder (a grid's, ``auxrl run``'s, a study's) does the same way: the store it writes to, found
when first needed, and the ``Outbox`` every write goes through, so that an outage, a refusal or a full disk is
met alike everywhere; what the store refused for good, its last error, and the writes saved for a later session."""

from __future__ import annotations

import os
from typing import Any

from mlflow.tracking import MlflowClient

from orchestrator.tracking.outbox import Outbox, Write
from orchestrator.tracking.store import client_for, get_or_create_experiment


class OutboxRecorder:
    """A recorder's plumbing. A subclass says how one write reaches the store (``_send``: a creation, or a write
    to a run it knows); everything else it queues (``_queue``) and the outbox delivers, retries or saves."""

    def __init__(self, tracking_uri: str, experiment: str, *, spill_path: str | os.PathLike | None = None,
                 at_once: bool = False):
        """``at_once``: ask the store for the experiment now, so that a store that refuses is said before any work
        (a run's, a study's); a grid's driver asks when its parent run opens."""
        self.tracking_uri, self.experiment = tracking_uri, experiment
        self.spill_path = None if spill_path is None else str(spill_path)
        self._client: MlflowClient | None = None
        self._experiment_id: str | None = None
        self._outbox = Outbox(self.tracking_uri, self._send, journal=self.spill_path)
        if at_once:
            self._experiment_id = get_or_create_experiment(self.client, self.experiment)

    @property
    def client(self) -> MlflowClient:
        if self._client is None:
            self._client = client_for(self.tracking_uri)
        return self._client

    @property
    def experiment_id(self) -> str:
        if self._experiment_id is None:
            self._experiment_id = get_or_create_experiment(self.client, self.experiment)
        return self._experiment_id

    def _send(self, write: Write) -> None:
        """Deliver one write to the store (the outbox calls it, and retries it after an outage)."""
        raise NotImplementedError

    def _queue(self, op: str, key: str | None, **args: Any) -> None:
        self._outbox.put(Write(op, key, args))

    def flush(self, wait: float = 0.0) -> bool:
        """Send what is queued; during an outage return at once (or keep trying for ``wait`` s). True once all
        of it reached the store."""
        return self._outbox.flush(wait)

    @property
    def pending(self) -> int:
        """Writes queued and not yet delivered."""
        return len(self._outbox)

    @property
    def outbox(self) -> Outbox:
        """Its queue of writes (``peak``: the longest it has been; ``delivered``: writes the store took)."""
        return self._outbox

    @property
    def lost(self) -> list[str]:
        """The writes the store refused for good ('op: reason'): the record is incomplete."""
        return list(self._outbox.dropped)

    @property
    def last_error(self) -> str | None:
        """The store's last refusal or outage (one line), if any."""
        return self._outbox.last_error

    def spill(self) -> int:
        """Save undelivered writes to ``spill_path`` (for the next --resume); returns how many."""
        return self._outbox.spill()
