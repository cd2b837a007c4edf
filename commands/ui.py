"""``auxrl ui``: MLflow's UI on the store, with a link to each experiment's runs."""

from __future__ import annotations

import argparse


def cmd_ui(args: argparse.Namespace) -> int:
    from orchestrator.browse import UI_WORKERS, experiment_links, start_ui
    from orchestrator.tracking.store import resolve_tracking_uri

    uri = resolve_tracking_uri(args.tracking_uri)
    served = uri.startswith(("http://", "https://"))
    base = uri.rstrip("/") if served else f"http://{args.host}:{args.port}"
    links = experiment_links(uri, base)  # also creates a new SQLite store safely before the UI opens it
    proc = None if served else start_ui(uri, host=args.host, port=args.port)
    print(f"MLflow UI on {base}" + (" (the tracking server's own)" if served else
                                     f" ({UI_WORKERS} worker; Ctrl-C stops it)"))
    if not links:
        print("  no experiments yet: run a grid (auxrl submit SPEC) or a trial (auxrl run ...)")
    for link in links:
        print(f"  {link.name:<24} {link.url}")
    if proc is None:
        return 0
    try:
        return proc.wait()
    except KeyboardInterrupt:
        proc.terminate()
        proc.wait(timeout=10)
        return 0
