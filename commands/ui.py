"""``auxrl ui``: MLflow's UI on the store, with a link to each experiment's runs and task views."""

from __future__ import annotations

import argparse
import re
import sys
import tempfile
import threading
import time
from pathlib import Path

from commands.common import stop_on_signals

# A line of MLflow's UI worth the terminal: its warnings and errors (its access log and start-up lines stay in the
# log file, so that the links above do not scroll away).
PROBLEM = re.compile(r"\b(WARNING|ERROR|CRITICAL)\b|Traceback|Exception")


def ui_log_path(host: str, port: int) -> Path:
    """Where the MLflow UI started on ``host:port`` logs: the system's temporary folder, one file per address."""
    return Path(tempfile.gettempdir()) / f"auxrl-ui-{re.sub(r'[^A-Za-z0-9.-]', '_', host)}-{port}.log"


def echo_problems(log: Path, proc, poll: float = 0.5) -> None:
    """Print to stderr the log's warning and error lines (and the traceback lines after one) as they come, until
    the UI ends."""
    with open(log, errors="replace") as f:
        f.seek(0, 2)
        in_traceback = False
        while proc.poll() is None:
            line = f.readline()
            if not line:
                time.sleep(poll)
                continue
            if PROBLEM.search(line) or (in_traceback and line.startswith((" ", "\t"))):
                in_traceback = in_traceback or "Traceback" in line
                print(f"mlflow ui: {line.rstrip()}", file=sys.stderr, flush=True)
            else:
                in_traceback = False


def cmd_ui(args: argparse.Namespace) -> int:
    from orchestrator.browse import UI_WORKERS, check_address, experiment_links, start_ui, stop_ui
    from orchestrator.tracking.uri import is_server, resolve_tracking_uri

    uri = resolve_tracking_uri(args.tracking_uri)
    served = is_server(uri)
    base = uri.rstrip("/") if served else f"http://{args.host}:{args.port}"
    if not served:
        check_address(args.host, args.port)  # before anything is read or started
    links = experiment_links(uri, base)  # also creates a new SQLite store safely before the UI opens it
    log = None if served else ui_log_path(args.host, args.port)
    if served:
        proc = None
    else:
        stop_on_signals()  # SIGTERM and SIGHUP end `auxrl ui` as Ctrl-C does: its MLflow UI stops with it
        try:
            proc = start_ui(uri, host=args.host, port=args.port, log_path=str(log))
        except KeyboardInterrupt:
            return 130
    print(f"MLflow UI on {base}" + (" (the tracking server's own)" if served else
                                     f" ({UI_WORKERS} worker; Ctrl-C stops it; its log, every request: {log})"))
    if not links:
        print("  no experiments yet: run a grid (auxrl submit SPEC) or a trial (auxrl run ...)")
    for link in links:
        print(f"  {link.name:<24} {link.url}")
        for label, url in link.views:  # a study's view is labelled "study NAME" (orchestrator.tracking.views)
            print(f"    {label if label.startswith('study ') else f'tasks vs baseline, {label}'}: {url}")
    sys.stdout.flush()
    if proc is None:
        return 0
    threading.Thread(target=echo_problems, args=(log, proc), daemon=True).start()
    try:
        return proc.wait()
    except KeyboardInterrupt:
        return 0
    finally:
        stop_ui(proc)
