"""``auxrl cluster``: the local Ray + MLflow + PostgreSQL cluster."""

from __future__ import annotations

import argparse
import sys

from commands.common import UsageError
from orchestrator.cluster.services import SERVICES


def cmd_cluster(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from orchestrator.cluster.local import LocalCluster
    from orchestrator.cluster.services import ClusterError

    if args.action in ("start", "stop", "restart", "kill") and not args.service:
        raise UsageError(f"cluster {args.action} needs a SERVICE ({', '.join(SERVICES)})")
    given = {k: getattr(args, f"{k}_port") for k in ("postgres", "mlflow", "ray", "dashboard")}
    cluster = LocalCluster(args.root, head_cpus=args.head_cpus, worker_cpus=args.worker_cpus)
    if any(v is not None for v in given.values()):
        cluster.ports = replace(cluster.ports, **{k: v for k, v in given.items() if v is not None})
    try:
        if args.action == "up":
            cluster.up()
            print(f"MLflow UI and API  {cluster.tracking_uri} (user {cluster.secrets['MLFLOW_TRACKING_USERNAME']}, "
                  f"password in {cluster.local_env})\nRay dashboard      {cluster.dashboard_url}\n"
                  f"Ray address        {cluster.address} (token in {cluster.token_file})\n"
                  f"submit with:       eval \"$(scripts/local-cluster env --root {args.root})\"; auxrl submit SPEC\n"
                  f"stop with:         scripts/local-cluster down --root {args.root}")
        elif args.action == "down":
            cluster.down()
        elif args.action == "secrets":
            names = ", ".join(cluster.secrets)  # generates the missing ones
            print(f"the cluster's secrets ({names}) are in {cluster.local_env}")
        elif args.action == "env":
            import shlex

            status = cluster.status()
            stopped = [name for name, pid in status.items() if pid is None]
            if len(stopped) == len(status):  # on stderr too: `eval "$(...)"` shows nothing of stdout
                down = f"the local cluster at {args.root} is down: these exports point at nothing until " \
                       f"`scripts/local-cluster up --root {args.root}`"
                print(f"auxrl cluster env: note: {down}", file=sys.stderr)
                print(f"# note: {down}")
            elif stopped:
                print(f"# note: not running: {', '.join(stopped)} (start with: scripts/local-cluster up)")
            for key, value in cluster.driver_env().items():
                print(f"export {key}={shlex.quote(value)}")
        elif args.action == "status":
            for name, pid in cluster.status().items():
                print(f"{name:<11} {'running (pid ' + str(pid) + ')' if pid else 'stopped'}")
        elif args.action == "start":
            cluster.start(args.service)
        elif args.action == "restart":
            cluster.restart(args.service)
        else:
            cluster.stop(args.service, kill=args.action == "kill")
    except ClusterError as err:
        raise UsageError(str(err)) from None
    return 0
