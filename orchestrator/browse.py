"""Browsing a tracking store: MLflow's UI started for a small machine, and links that land on runs.

``auxrl ui`` serves a SQLite store with ``mlflow ui`` (one worker: the default four take a gigabyte
and the cores a grid wants) and prints each experiment's runs page once the UI answers; a tracking
server already serves its own UI, so for an http(s) URI it only prints the links.
"""

from __future__ import annotations

import subprocess
from dataclasses import dataclass
from pathlib import Path

from orchestrator import http_ok
from orchestrator.errors import UserError
from orchestrator.tracking.store import client_for, store_error, unreachable

UI_WORKERS = 1
READY_TIMEOUT_S = 60.0


@dataclass(frozen=True)
class ExperimentLink:
    name: str
    experiment_id: str
    url: str


def runs_url(base: str, experiment_id: str) -> str:
    """The experiment's runs table. MLflow 3.18's UI opens every experiment on its GenAI overview
    (``#/experiments/ID/overview?workflowType=genai``), from the experiments list too, whatever the
    experiment's tags (``mlflow.experimentKind`` included: probed in headless Chromium); only the URL's
    ``workflowType=machine_learning`` lands on the runs, so auxrl prints this link everywhere."""
    return f"{base.rstrip('/')}/#/experiments/{experiment_id}/runs?workflowType=machine_learning"


def experiment_links(uri: str, base: str) -> list[ExperimentLink]:
    if error := unreachable(uri):
        raise error
    try:
        experiments = [e for e in client_for(uri).search_experiments() if e.name != "Default"]
    except UserError:
        raise
    except Exception as err:
        raise store_error(uri, err) from None
    return [ExperimentLink(e.name, e.experiment_id, runs_url(base, e.experiment_id)) for e in experiments]


def start_ui(uri: str, *, host: str = "127.0.0.1", port: int = 5000, workers: int = UI_WORKERS,
             log_path: str | None = None) -> subprocess.Popen:
    """``mlflow ui`` on ``uri``, started and answering (its /health), or a UserError with its last words.
    Its output goes to ``log_path``, else to this terminal (never to an undrained pipe)."""
    from orchestrator.cluster.processes import wait_until_ready, which

    base = f"http://{host}:{port}"
    if http_ok(f"{base}/health"):
        raise UserError(f"something already answers on {base}: pick another --port")
    argv = [which("mlflow"), "ui", "--backend-store-uri", uri, "--host", host, "--port", str(port),
            "--workers", str(workers)]
    log = open(log_path, "ab") if log_path else None  # noqa: SIM115 - the child owns it
    proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT if log else None)
    if wait_until_ready(proc, lambda: http_ok(f"{base}/health"), READY_TIMEOUT_S):
        return proc
    if proc.poll() is not None:
        said = Path(log_path).read_text(errors="replace").strip().splitlines()[-1:] if log_path else []
        raise UserError(f"MLflow's UI exited at start ({proc.returncode}): "
                        f"{said[0] if said else 'see its output above'}")
    proc.terminate()
    raise UserError(f"MLflow's UI did not answer on {base} within {READY_TIMEOUT_S:.0f} s")
