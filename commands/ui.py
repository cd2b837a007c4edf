"""``auxrl ui``: MLflow's UI on the store, with a link to each experiment's runs and task views."""

from __future__ import annotations

import argparse
import sys

from commands.common import stop_on_signals


def cmd_ui(args: argparse.Namespace) -> int:
    from orchestrator.browse import UI_WORKERS, check_address, experiment_links, start_ui, stop_ui
    from orchestrator.tracking.uri import is_server, resolve_tracking_uri

    uri = resolve_tracking_uri(args.tracking_uri)
    served = is_server(uri)
    base = uri.rstrip("/") if served else f"http://{args.host}:{args.port}"
    if not served:
        check_address(args.host, args.port)  # before anything is read or started
    links = experiment_links(uri, base)  # also creates a new SQLite store safely before the UI opens it
    if served:
        proc = None
    else:
        stop_on_signals()  # SIGTERM and SIGHUP end `auxrl ui` as Ctrl-C does: its MLflow UI stops with it
        try:
            proc = start_ui(uri, host=args.host, port=args.port)
        except KeyboardInterrupt:
            return 130
    print(f"MLflow UI on {base}" + (" (the tracking server's own)" if served else
                                     f" ({UI_WORKERS} worker; Ctrl-C stops it)"))
    if not links:
        print("  no experiments yet: run a grid (auxrl submit SPEC) or a trial (auxrl run ...)")
    for link in links:
        print(f"  {link.name:<24} {link.url}")
        for label, url in link.views:
            print(f"    tasks vs baseline, {label}: {url}")
    sys.stdout.flush()
    if proc is None:
        return 0
    try:
        return proc.wait()
    except KeyboardInterrupt:
        return 0
    finally:
        stop_ui(proc)
