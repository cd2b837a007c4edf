"""``auxrl status``: a grid's live state read back from MLflow."""

from __future__ import annotations

import argparse

from commands.common import write_control

CLEAR = "\033[H\033[J"  # cursor home, clear the screen: auxrl's own, written as it is (commands.common.InertStream)


def cmd_status(args: argparse.Namespace) -> int:
    import time

    from dashboards.status import grid_status, render
    from orchestrator.tracking.readback import load_experiment
    from orchestrator.tracking.uri import TrackingError

    while True:
        try:
            record = load_experiment(args.grid, tracking_uri=args.tracking_uri, allow_empty=True,
                                     all_runs=args.all_runs)
        except TrackingError as err:
            # --watch on a grid still starting: its experiment (or the store itself) is created by its driver
            if args.watch is None or not ("unknown experiment" in str(err) or "no MLflow store" in str(err)):
                raise
            write_control(CLEAR)
            print(f"waiting for grid {args.grid!r}: {err}\n(checking every {args.watch} s; Ctrl-C "
                  "stops)", flush=True)
            try:
                time.sleep(args.watch)
            except KeyboardInterrupt:
                return 0
            continue
        status = grid_status(record)
        text = render(status)
        if args.watch is None:
            print(text)
            return 0
        stamp = time.strftime("%H:%M:%S")
        write_control(CLEAR)
        print(f"{text}\n(refreshed {stamp}, every {args.watch} s; Ctrl-C stops)", flush=True)
        if status.done:
            return 0
        try:
            time.sleep(args.watch)
        except KeyboardInterrupt:
            return 0
