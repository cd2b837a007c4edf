"""Browsing a tracking store: MLflow's UI started for a small machine, and links that land on runs.

``auxrl ui`` serves a SQLite store with ``mlflow ui`` (one worker: the default four take a gigabyte
and the cores a grid wants) and prints each experiment's runs page and task views (tracking.views) once
the UI answers; a tracking server already serves its own UI, so for an http(s) URI it only prints the
links. ``auxrl ui`` stops its ``mlflow ui`` (and that one's workers) on Ctrl-C, SIGTERM and SIGHUP.
"""

from __future__ import annotations

import os
import subprocess
from dataclasses import dataclass
from pathlib import Path

from orchestrator.rules.errors import UserError
from orchestrator.rules.http import http_ok
from orchestrator.rules.scoring import group_of
from orchestrator.tracking.counting import recount_experiment
from orchestrator.tracking.store import NOT_PERMITTED, client_for, refusal, store_error
from orchestrator.tracking.uri import unreachable
from orchestrator.tracking.views import (
    VIEW_TAG_PREFIX,
    StudyView,
    TaskView,
    runs_url,
    view_url,
    write_study_views,
    write_task_views,
)
from workers.config import SCORES
from workers.records import STUDY_TAG, CellKey, Kind, cell_problem, kind_filter

UI_WORKERS = 1
READY_TIMEOUT_S = 60.0


@dataclass(frozen=True)
class ExperimentLink:
    name: str
    experiment_id: str
    url: str
    views: tuple[tuple[str, str], ...] = ()
    """(group label, link) of each task view: the group's runs grouped by task, charted per task."""


def task_views(client, experiment_id: str) -> list[TaskView]:
    """The task views of the experiment's trial runs: their env x algo x her groups, each with its score metric."""
    runs = client.search_runs([experiment_id], kind_filter(Kind.TRIAL), max_results=50_000)
    cells = [(CellKey.from_tags(t)[0], t) for t in (r.data.tags for r in runs) if cell_problem(t) is None]
    views = (TaskView(group_of(cell.env, cell.algo, cell.her), SCORES.get(t.get("score", "return"), SCORES["return"]))
             for cell, t in cells)
    return list(dict.fromkeys(views))


def study_views(client, experiment_id: str) -> list[StudyView]:
    """The study views of the experiment's Optuna studies (``auxrl tune``'s study runs)."""
    runs = client.search_runs([experiment_id], kind_filter(Kind.STUDY), max_results=10_000)
    return sorted({StudyView(t[STUDY_TAG], SCORES.get(t.get("score", "return"), SCORES["return"]))
                   for t in (r.data.tags for r in runs) if t.get(STUDY_TAG)}, key=lambda v: v.study)


def experiment_links(uri: str, base: str) -> list[ExperimentLink]:
    """Each experiment's runs page and, where it holds trial runs, its task views (written or refreshed
    here, so that runs recorded by ``auxrl run`` or an older auxrl get them too)."""
    if error := unreachable(uri):
        raise error
    try:
        client = client_for(uri)
        experiments = [e for e in client.search_experiments() if e.name != "Default"]
        links = []
        for e in experiments:
            url = runs_url(base, e.experiment_id)
            views, studies = task_views(client, e.experiment_id), study_views(client, e.experiment_id)
            try:
                recount_experiment(client, e.experiment_id)  # runs of `auxrl run` or of an older auxrl
                views = write_task_views(client, e.experiment_id, views)
                studies = write_study_views(client, e.experiment_id, studies)
            except Exception as err:  # a login that may read only: the views the grid's driver wrote still open
                if refusal(err) != NOT_PERMITTED:
                    raise
                views = sorted((v for v in views if VIEW_TAG_PREFIX + v.view_id in e.tags), key=lambda v: v.group)
                studies = [v for v in studies if VIEW_TAG_PREFIX + v.view_id in e.tags]
            links.append(ExperimentLink(e.name, e.experiment_id, url,
                                        tuple((v.label, view_url(url, v)) for v in [*views, *studies])))
    except UserError:
        raise
    except Exception as err:
        raise store_error(uri, err) from None
    return links


def check_address(host: str, port: int) -> None:
    """Refuse, at once and in one line, an address the UI cannot listen on: a port out of range or taken, a
    host that is not an address of this machine (before anything starts, so nothing is left behind)."""
    import errno
    import socket

    if not 1 <= port <= 65535:
        raise UserError(f"--port {port}: a port is 1 to 65535")
    try:
        family, kind, proto, _, address = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)[0]
    except (socket.gaierror, UnicodeError):
        raise UserError(f"--host {host!r}: not a name or address this machine resolves (e.g. 127.0.0.1)") from None
    with socket.socket(family, kind, proto) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind(address)
        except OSError as err:
            if err.errno == errno.EADDRINUSE:
                raise UserError(f"--port {port}: taken on {host} (another server listens there): pick another "
                                "--port") from None
            if err.errno == errno.EADDRNOTAVAIL:
                raise UserError(f"--host {host}: not an address of this machine (e.g. 127.0.0.1)") from None
            raise UserError(f"cannot listen on {host}:{port}: {err.strerror}") from None


def start_ui(uri: str, *, host: str = "127.0.0.1", port: int = 5000, workers: int = UI_WORKERS,
             log_path: str | None = None) -> subprocess.Popen:
    """``mlflow ui`` on ``uri``, started and answering (its /health), or a UserError with its last words.
    Its output goes to ``log_path``, else to this terminal (never to an undrained pipe). It runs in a
    session of its own, so that ``stop_ui`` stops it with its workers whatever signal ends this process;
    an interruption while it starts stops it too."""
    from orchestrator.cluster.processes import wait_until_ready, which

    base = f"http://{host}:{port}"
    if http_ok(f"{base}/health"):
        raise UserError(f"something already answers on {base}: pick another --port")
    check_address(host, port)
    argv = [which("mlflow"), "ui", "--backend-store-uri", uri, "--host", host, "--port", str(port),
            "--workers", str(workers)]
    log = open(log_path, "wb") if log_path else None  # noqa: SIM115 - the child owns it; one log per start
    # MLflow 3.18's job runner (GenAI jobs: nothing auxrl's runs use) starts 8 huey consumers, about 2 GB of
    # the UI's footprint here; off unless the user turned it on (tests/test_browse.py measures it).
    env = {"MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false", **os.environ}
    proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT if log else None, stdin=subprocess.DEVNULL,
                            start_new_session=True, env=env)
    try:
        ready = wait_until_ready(proc, lambda: http_ok(f"{base}/health"), READY_TIMEOUT_S)
    except BaseException:  # Ctrl-C, or SIGTERM / SIGHUP turned into one by the command
        stop_ui(proc)
        raise
    if ready:
        return proc
    if proc.poll() is not None:
        said = Path(log_path).read_text(errors="replace").strip().splitlines()[-1:] if log_path else []
        raise UserError(f"MLflow's UI exited at start ({proc.returncode}): "
                        f"{said[0] if said else 'see its output above'}")
    stop_ui(proc)
    raise UserError(f"MLflow's UI did not answer on {base} within {READY_TIMEOUT_S:.0f} s")


def stop_ui(proc: subprocess.Popen, grace: float = 10.0) -> None:
    """Stop ``mlflow ui`` and the workers it started (SIGTERM, then SIGKILL after ``grace`` s)."""
    from orchestrator.cluster.processes import stop_tree

    if proc.poll() is None:
        stop_tree(proc.pid, grace=grace)
    proc.wait(timeout=10)
