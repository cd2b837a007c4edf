"""The tracking URI's rules: what a URI names (a SQLite file, a server, a database: ``resolve_tracking_uri``,
``sqlite_file``, ``is_server``) and whether it answers (``health_problem``, ``unreachable``, MLflow's HTTP
retries), said once; the client of a store is ``tracking.store``'s."""

from __future__ import annotations

import contextlib
import os
import socket
from pathlib import Path
from urllib.parse import quote, unquote, urlsplit

from orchestrator.rules.errors import UserError, redact
from orchestrator.rules.http import http_problem

DEFAULT_TRACKING_URI = "sqlite:///mlflow.db"
SQLITE = "sqlite:///"
SAFE = "/:@+,=~"  # what a SQLite URI's path keeps unescaped (a space or a % is escaped)
class TrackingError(UserError):
    """The tracking store cannot give what was asked (bad URI, unreachable server, refused login)."""


def resolve_tracking_uri(uri: str | None = None) -> str:
    """``--tracking-uri`` wins over ``MLFLOW_TRACKING_URI``, which wins over ./mlflow.db.

    A bare ``*.db`` path is taken as SQLite; another bare path or a ``file:`` URI (MLflow's file
    store, which MLflow 3 keeps in maintenance mode and refuses to create) is refused in one line.
    """
    uri = uri or os.environ.get("MLFLOW_TRACKING_URI") or DEFAULT_TRACKING_URI
    if "://" not in uri or uri.startswith("file:"):
        if "://" not in uri and uri.endswith(".db"):
            return SQLITE + quote(str(Path(uri).expanduser().resolve()), safe=SAFE)
        raise TrackingError(f"tracking URI {uri!r}: a directory is MLflow's file store, which MLflow 3 no longer "
                            f"creates; write sqlite:///PATH.db for a SQLite file (a bare PATH.db works too) or "
                            f"http://HOST:PORT for a tracking server")
    if is_server(uri) and urlsplit(uri).password is not None:
        raise TrackingError(f"tracking URI {redact(uri)}: a password in the URI would be printed, logged and kept in "
                            "Tune's state; give the server's address alone and the login as MLFLOW_TRACKING_USERNAME "
                            "and MLFLOW_TRACKING_PASSWORD (what MLflow's client sends)")
    if uri.lower().startswith("sqlite:"):
        path = sqlite_file(uri)
        if path is None or str(path) in ("", ":memory:") or str(path).startswith("file:") or "mode=memory" in uri:
            raise TrackingError(f"tracking URI {uri[:200]!r}: an in-memory (or URI-form) SQLite store keeps nothing "
                                "once the process ends, and every trial's process would see its own: give a file, "
                                "sqlite:///PATH.db")
        # One spelling of one file: absolute (workers in other directories agree), %-escapes decoded as SQLAlchemy
        # decodes them, so every reader, writer and message names the file MLflow opens.
        uri = SQLITE + quote(str(path.expanduser().resolve()), safe=SAFE)
    return uri




def sqlite_file(uri: str) -> Path | None:
    """The file a SQLite store's URI names, as SQLAlchemy (and so MLflow) opens it: after ``sqlite:///``, up to a
    ``?``, %-escapes decoded. None for any other store (a server, PostgreSQL) and for ``sqlite://`` (in memory).
    The one rule for "is this a SQLite store, and where is its file"."""
    if not uri.lower().startswith("sqlite:///"):
        return None
    return Path(unquote(uri[len(SQLITE):].split("?", 1)[0]))


DB_PORTS = {"postgresql": 5432, "mysql": 3306, "mssql": 1433}


def _db_problem(uri: str, timeout: float = 3.0) -> str | None:
    """Why a database store's host does not take a connection within seconds (None: it does). MLflow
    would otherwise retry for minutes, printing the URI (password included) at every attempt."""
    parts = urlsplit(uri)
    try:
        with socket.create_connection((parts.hostname or "localhost", parts.port or DB_PORTS[_scheme(uri)]),
                                      timeout=timeout):
            return None
    except OSError as err:
        return err.strerror or type(err).__name__
    except ValueError as err:  # a port that is not a number
        return str(err)


def _scheme(uri: str) -> str:
    return uri.split("://", 1)[0].split("+", 1)[0].lower()


def is_server(uri: str) -> bool:
    """Whether ``uri`` is a tracking server (it answers /health and serves MLflow's UI), not a file or database."""
    return urlsplit(uri).scheme in ("http", "https")  # lower-cased, as MLflow reads a URI's scheme


# A live server on a loaded 2-core machine took over 3 s to answer /health (CI, 2026-12-23). A server that
# is not there refuses at once, so only a hung one makes anyone wait this long.
HEALTH_WAIT_S = 10.0


def health_problem(uri: str) -> str | None:
    """Why the tracking server at ``uri`` does not answer its /health within HEALTH_WAIT_S, or None (also for
    a store that is not a server: there is nothing to probe)."""
    if not is_server(uri):
        return None
    return http_problem(f"{uri.rstrip('/')}/health", timeout=HEALTH_WAIT_S)


def unreachable(uri: str) -> TrackingError | None:
    """For a tracking server (or a database store) that does not answer within seconds: the one-line error."""
    if _scheme(uri) in DB_PORTS:
        if (reason := _db_problem(uri)) is None:
            return None
        return TrackingError(f"cannot reach the tracking database {redact(uri)}: {reason}; start it or check "
                             "--tracking-uri / $MLFLOW_TRACKING_URI")
    if (reason := health_problem(uri)) is None:
        return None
    return TrackingError(f"cannot reach the tracking store {uri}: {reason}; start it (auxrl cluster up) or check "
                         "--tracking-uri / $MLFLOW_TRACKING_URI")


@contextlib.contextmanager
def probing_http():
    """One probe of a server, not retried: MLflow's retries (minutes of backoff on a server that answers 500 to
    everything) come before a word; a server that answers at all answers a probe. The settings after it stay."""
    key = "MLFLOW_HTTP_REQUEST_MAX_RETRIES"
    before = os.environ.get(key)
    os.environ[key] = "0"
    try:
        yield
    finally:
        if before is None:
            os.environ.pop(key, None)
        else:
            os.environ[key] = before


HTTP_SETTINGS = {"driver": (2, 30), "reader": (0, 10)}


def limit_http_retries(caller: str = "driver") -> None:
    """The one place MLflow's HTTP retry settings are made (a user's own environment values win)."""
    retries, timeout = HTTP_SETTINGS[caller]
    os.environ.setdefault("MLFLOW_HTTP_REQUEST_MAX_RETRIES", str(retries))
    os.environ.setdefault("MLFLOW_HTTP_REQUEST_TIMEOUT", str(timeout))
