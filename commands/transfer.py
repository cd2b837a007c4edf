"""``auxrl export`` and ``auxrl import``: a grid's record as plain files (orchestrator.tracking.portable), carried
between stores that share nothing."""

from __future__ import annotations

import argparse

from orchestrator.rules.errors import redact


def cmd_export(args: argparse.Namespace) -> int:
    from orchestrator.rules.shards import Shard
    from orchestrator.tracking.portable import export_grid
    from orchestrator.tracking.uri import limit_http_retries, resolve_tracking_uri

    shard = Shard.parse(args.shard).label if args.shard is not None else None
    uri = resolve_tracking_uri(args.tracking_uri)
    limit_http_retries("reader")
    done = export_grid(args.grid, args.to, tracking_uri=uri, shard=shard)
    parts = ", ".join(done.shards)
    print(f"exported grid {done.grid} ({parts}) from {redact(uri)} to {done.folder}: {done.parents} grid runs, "
          f"{done.trials} trial runs, {done.points:,} metric points, {done.bytes / 2**20:.2f} MiB")
    print(f"import it into any store with:  auxrl import {done.folder} [--tracking-uri URI]")
    return 0


def cmd_import(args: argparse.Namespace) -> int:
    from orchestrator.tracking.imports import import_exports
    from orchestrator.tracking.uri import resolve_tracking_uri

    uri = resolve_tracking_uri(args.tracking_uri)
    grids = []
    for done in import_exports(args.folders, tracking_uri=uri):
        again = (f", {done.replaced} made again (half-made by a cut-short import, or runs that went on since the "
                 "copy here was exported)") if done.replaced else ""
        print(f"{done.folder}: grid {done.grid}: {done.added} runs added, {done.already} already in the store{again}")
        grids.append(done.grid)
    flag = f" --tracking-uri {redact(uri)}" if args.tracking_uri else ""
    for grid in dict.fromkeys(grids):
        print(f"its state:  auxrl status {grid}{flag}\nits report: auxrl report {grid}{flag}")
    return 0
