"""The MLflow client of a store (SQLite in WAL mode, the probe before a run), the shape of a trial's run (tags,
dotted params, its curve's CSV) and the store's errors said in one line. What a URI names is tracking.uri's."""

from __future__ import annotations

import fcntl
import functools
import os
import re
import subprocess
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from orchestrator.rules.errors import first_line
from orchestrator.tracking.uri import TrackingError, probing_http, sqlite_file, unreachable
from workers.auxiliary import color as task_color
from workers.config import TrialConfig
from workers.plugins import plugins_label
from workers.records import (
    COMMIT_TAG,
    DIRTY_TAG,
    KIND_TAG,
    PLUGINS_TAG,
    RETURN_METRIC,
    RUN_COLOR_TAG,
    SCORE_TAG,
    Kind,
)

if TYPE_CHECKING:
    from mlflow.tracking import MlflowClient

DEFAULT_EXPERIMENT = "auxrl"
MAX_BATCH = 1000  # MLflow's limit of metrics per log_batch request
MAX_PARAMS_PER_BATCH = 100  # MLflow's limit of params per log_batch request
CURVE_FILE = "curve.csv"  # artifact of each trial run: its evaluation curve
CONFIG_FILE = "config.yaml"  # artifact of each trial run: the config `auxrl run --config` reproduces it from


_READY_STORES: set[str] = set()


WAL_SIZE_LIMIT = 2**20  # bytes of a store's write-ahead log: folded into the store (a checkpoint) and cut back there


@functools.cache
def _sqlite_in_wal_mode() -> None:
    """Every SQLite connection this process opens (MLflow's, through SQLAlchemy) writes ahead to a log
    (``journal_mode=WAL``) and syncs it at checkpoints only (``synchronous=NORMAL``): a commit then costs
    0.02 ms instead of an fsync (17 ms on this VM's disk), where a trial's run is ~14 commits made in Tune's
    loop, and readers (``auxrl status``, ``report``, ``mlflow ui``) no longer wait on the writer or it on
    them. Safe against a crash of any process; a power cut may lose the last commits, never the file. The
    log is ``mlflow.db-wal`` beside the file (about ``WAL_SIZE_LIMIT``, 1 MiB), folded into it at each
    MiB written and when the last connection closes (copy a store while nothing has it open). A database
    on a network filesystem cannot be in WAL mode: keep SQLite stores on local disk (a cluster's tracking
    is an MLflow server)."""
    import sqlite3

    from sqlalchemy import event
    from sqlalchemy.engine import Engine

    def on_connect(dbapi_connection, _record) -> None:
        if isinstance(dbapi_connection, sqlite3.Connection):
            cursor = dbapi_connection.cursor()
            cursor.execute("PRAGMA journal_mode=WAL")
            cursor.execute("PRAGMA synchronous=NORMAL")
            cursor.execute(f"PRAGMA wal_autocheckpoint={WAL_SIZE_LIMIT // 4096}")  # pages (4 KiB)
            cursor.execute(f"PRAGMA journal_size_limit={WAL_SIZE_LIMIT}")
            cursor.close()

    event.listen(Engine, "connect", on_connect)


def client_for(uri: str) -> MlflowClient:
    """A client of ``uri`` (resolved); a SQLite store is created and migrated first, once, under a
    lock on its directory.

    Two processes that open a brand-new SQLite store at the same moment (two ``auxrl run`` in two
    terminals, a ``submit`` and a ``report``) would otherwise both run MLflow's schema migrations
    and one of them dies ("duplicate column name", alembic errors, half-made tables).
    """
    from mlflow.tracking import MlflowClient  # here: a reader of a database store never imports mlflow (3.5 s)

    path = sqlite_file(uri)
    if path is None:
        return MlflowClient(tracking_uri=uri)
    _sqlite_in_wal_mode()
    if uri in _READY_STORES:
        return MlflowClient(tracking_uri=uri)
    directory = path.parent
    directory.mkdir(parents=True, exist_ok=True)
    fd = os.open(directory, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        client = MlflowClient(tracking_uri=uri)
        client.search_experiments(max_results=1)  # the store (schema, migrations) is made on first use
    finally:
        os.close(fd)  # releases the lock
    _READY_STORES.add(uri)
    return client


SQLITE_HEADER = b"SQLite format 3\x00"
LOCK_WAIT_S = 5.0


def sqlite_problem(uri: str) -> TrackingError | None:
    """Why a SQLite store cannot take a writer, in one line, before MLflow tries (its SQLAlchemy errors are
    pages long, and root ignores file modes): a folder that is missing or read-only, a file that is not a
    SQLite database or fails its integrity check, or a write lock another process holds for LOCK_WAIT_S."""
    path = sqlite_file(uri)
    where = f"the tracking store {uri}"
    if path.is_dir():
        return TrackingError(f"{where}: {path} is a directory; a SQLite store is a file (e.g. sqlite:///mlflow.db)")
    folder = path.parent
    if not folder.is_dir():
        return TrackingError(f"{where}: no folder {folder} to hold it; create it, or give another --tracking-uri")
    if os.statvfs(folder).f_flag & os.ST_RDONLY:
        return TrackingError(f"{where}: {folder} is on a read-only filesystem; a grid or trial writes its runs "
                             "there: copy the store to a writable place, or give another --tracking-uri")
    if not os.access(folder, os.W_OK) or (path.exists() and not os.access(path, os.W_OK)):
        return TrackingError(f"{where}: not writable by this user ({path if path.exists() else folder})")
    if not path.exists() or path.stat().st_size == 0:
        return None  # MLflow creates it
    with open(path, "rb") as f:
        if f.read(len(SQLITE_HEADER)) != SQLITE_HEADER:
            return TrackingError(f"{where}: {path} is not a SQLite database (corrupt, or another kind of file); "
                                 "move it aside, or give another --tracking-uri")
    import sqlite3

    try:
        con = sqlite3.connect(f"file:{path}?mode=rw", uri=True, timeout=LOCK_WAIT_S, isolation_level=None)
    except sqlite3.Error as err:
        return TrackingError(f"{where}: cannot be opened ({err})")
    try:
        check = con.execute("PRAGMA quick_check").fetchone()
        if not check or check[0] != "ok":
            return TrackingError(f"{where}: {path} is corrupt (SQLite's quick_check: {first_line(check, 120)}); "
                                 "restore it from a copy, or give another --tracking-uri")
        con.execute("BEGIN IMMEDIATE")  # the write lock a writer will need
        con.execute("ROLLBACK")
    except sqlite3.OperationalError as err:
        if "locked" in str(err):
            return TrackingError(f"{where}: locked by another writer for {LOCK_WAIT_S:.0f} s (another auxrl, mlflow "
                                 "ui or sqlite3 session holds its write lock): wait for it, or give another "
                                 "--tracking-uri")
        return TrackingError(f"{where}: {first_line(err, 160)}")
    except sqlite3.DatabaseError as err:
        return TrackingError(f"{where}: {path} is corrupt ({first_line(err, 120)}); restore it from a copy, or "
                             "give another --tracking-uri")
    finally:
        con.close()
    return None


def check_store(uri: str) -> None:
    """One read from the store, so that a store that cannot be used fails now, in one line (a server
    that does not answer at all within seconds, before MLflow's retries; a SQLite file that cannot take a
    writer, ``sqlite_problem``)."""
    if error := unreachable(uri):
        raise error
    if sqlite_file(uri) is not None and (problem := sqlite_problem(uri)):
        raise problem
    try:
        with probing_http():
            client_for(uri).search_experiments(max_results=1)
    except Exception as err:
        raise store_error(uri, err) from None


LOGIN_REFUSED, NOT_PERMITTED = "UNAUTHENTICATED", "PERMISSION_DENIED"


def refusal(err: Exception) -> str | None:
    """Why a tracking server refused this client, in MLflow's error code: LOGIN_REFUSED (no login, or a wrong
    one) or NOT_PERMITTED (a login the request is not allowed for: one that may only read, writing); None
    for any other error."""
    code = getattr(err, "error_code", None)
    return code if code in (LOGIN_REFUSED, NOT_PERMITTED) else None


def store_error(uri: str, err: Exception) -> TrackingError:
    """What went wrong with the store, said as such: unreachable, refused login, a login not allowed what
    was asked, or an error it answered."""
    code = refusal(err)
    if code == LOGIN_REFUSED:
        return TrackingError(f"the tracking server {uri} refused this client's login ({code}): set "
                             f"MLFLOW_TRACKING_USERNAME and MLFLOW_TRACKING_PASSWORD (for the local cluster: "
                             f"eval \"$(scripts/local-cluster env)\")")
    if code == NOT_PERMITTED:
        user = os.environ.get("MLFLOW_TRACKING_USERNAME")
        return TrackingError(f"the tracking server {uri} does not allow this login ({user or 'no user'}) what was "
                             f"asked ({first_line(err, 120)}): a login that may only read cannot record "
                             f"runs; ask the server's admin for EDIT on the experiment, or log in as another user")
    if error := unreachable(uri):
        return error
    return TrackingError(f"the tracking store {uri} answered with an error: {first_line(err)}")


def flatten(data: Mapping[str, Any], prefix: str = "") -> dict[str, str]:
    """{'ofenet': {'layers': 8}} -> {'ofenet.layers': '8'}; booleans as tags spell them (true/false), so
    that ``params.her = 'false'`` and ``tags.her = 'false'`` find the same runs."""
    out: dict[str, str] = {}
    for key, value in data.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(flatten(value, f"{name}."))
        else:
            out[name] = _param(value)
    return out


def _param(value: Any) -> str:
    """A param's text: true/false, and whole floats without '.0' (``sac.log_std_min=-20``)."""
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, float) and value.is_integer() and abs(value) < 1e15:
        return str(int(value))
    return str(value)


def trial_tags(cfg: TrialConfig) -> dict[str, str]:
    """A trial run's tags: its grid axes, what it is scored by, and (``mlflow.runColor``, MLflow's own tag
    for a run's colour in its UI) its task's colour in the report's figures."""
    return {
        **cfg.cell.tags(cfg.seed),
        "env_resolved": cfg.resolved_env, KIND_TAG: Kind.TRIAL, "preset": cfg.preset or "none",
        SCORE_TAG: cfg.score_name, RUN_COLOR_TAG: task_color(cfg.aux), **code_commit(),
        **({PLUGINS_TAG: plugins_label(cfg.plugins)} if cfg.plugins else {}),
    }


AUXRL_ROOT = Path(__file__).resolve().parents[2]


@functools.cache
def code_commit(root: Path = AUXRL_ROOT) -> dict[str, str]:
    """The commit tags of the code submitting runs: ``auxrl.commit`` (and ``auxrl.commit_dirty`` when tracked
    files were changed), taken once per process from the git checkout auxrl runs from (or the checkout
    ``root``, e.g. a worktree a grid ran from); {} when it runs from none (an installed package, an image
    without .git). A repository that merely contains an installed auxrl (a virtual environment inside some
    checkout) is not auxrl's: its top level must be ``root``."""
    root = Path(root).resolve()

    def git(*args: str) -> str:
        return subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, timeout=10,
                              check=True).stdout.strip()

    try:
        if Path(git("rev-parse", "--show-toplevel")).resolve() != root:
            return {}
        sha, changed = git("rev-parse", "HEAD"), git("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.SubprocessError):
        return {}
    if not re.fullmatch(r"[0-9a-f]{40}", sha):
        return {}
    return {COMMIT_TAG: sha, **({DIRTY_TAG: "true"} if changed else {})}



def curve_csv(curves: Mapping[str, Iterable[tuple[int, float]]]) -> str:
    """A trial's evaluation curve as CSV (artifact ``curve.csv``): a row per evaluated env step, a column per
    evaluation metric (``eval/return`` first), empty where a metric has no point at that step."""
    names = sorted(curves, key=lambda n: (n != RETURN_METRIC, n))
    by_step: dict[int, dict[str, float]] = {}
    for name in names:
        for step, value in curves[name]:
            by_step.setdefault(int(step), {})[name] = float(value)
    lines = [",".join(["step", *names])]
    lines += [",".join([str(step), *(repr(row[n]) if n in row else "" for n in names)])
              for step, row in sorted(by_step.items())]
    return "\n".join(lines) + "\n"


def artifact_location(tracking_uri: str, name: str) -> str | None:
    """Where a new experiment of a SQLite store keeps its artifacts: beside the database file
    (``<its folder>/mlruns/<name>-<8 hex>``), so a store reads the same from any working directory and its
    artifacts move with it (MLflow's default, ``./mlruns`` of the process's working directory, is neither,
    and fails where that directory is not writable: a container's). None elsewhere: a server decides."""
    path = sqlite_file(tracking_uri)
    if path is None:
        return None
    from uuid import uuid4

    from orchestrator.rules.spec import directory_name

    folder = path.resolve().parent / "mlruns"
    return (folder / f"{directory_name(name)}-{uuid4().hex[:8]}").as_uri()


def get_or_create_experiment(client: MlflowClient, name: str) -> str:
    """The experiment's id, created if missing (and restored if deleted; artifacts where
    ``artifact_location`` says); safe when several processes create it at once (the loser of the race
    reads the winner's)."""
    import mlflow

    experiment = client.get_experiment_by_name(name)
    if experiment is None:
        try:
            return client.create_experiment(name, artifact_location=artifact_location(client.tracking_uri, name))
        except mlflow.exceptions.MlflowException:
            experiment = client.get_experiment_by_name(name)
            if experiment is None:
                raise
    if experiment.lifecycle_stage == "deleted":
        client.restore_experiment(experiment.experiment_id)
    return experiment.experiment_id


def artifact_text(client, run_id: str, path: str) -> str | None:
    """A run's text artifact at ``path``, or None where it holds none."""
    import tempfile

    try:
        with tempfile.TemporaryDirectory() as tmp:
            return Path(client.download_artifacts(run_id, path, tmp)).read_text()
    except Exception:  # the run holds no such artifact
        return None


def log_params(client: MlflowClient, run_id: str, params: Iterable[tuple[str, str]]) -> None:
    from mlflow.entities import Param

    items = [Param(k, v) for k, v in params]
    for i in range(0, len(items), MAX_PARAMS_PER_BATCH):
        client.log_batch(run_id, params=items[i:i + MAX_PARAMS_PER_BATCH])


# MLflow's own HTTP retries and timeout (seconds) per kind of caller. A driver keeps them short: a call into
# a down server blocks Tune's loop for as long as they last (7 retries by default, about 2 minutes), and its
# Outbox retries instead. A reader (report, status) fails in seconds: nothing is lost by asking again.
