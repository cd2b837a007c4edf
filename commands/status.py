"""``auxrl status``: a grid's live state read back from MLflow."""

from __future__ import annotations

import argparse


def cmd_status(args: argparse.Namespace) -> int:
    import time

    from dashboards.status import grid_status, render
    from orchestrator.tracking.readback import load_experiment

    while True:
        status = grid_status(load_experiment(args.grid, tracking_uri=args.tracking_uri, allow_empty=True,
                                             all_runs=args.all_runs))
        text = render(status)
        if args.watch is None:
            print(text)
            return 0
        stamp = time.strftime("%H:%M:%S")
        print(f"\033[H\033[J{text}\n(refreshed {stamp}, every {args.watch} s; Ctrl-C stops)", flush=True)
        if status.done:
            return 0
        try:
            time.sleep(args.watch)
        except KeyboardInterrupt:
            return 0
