"""``auxrl cluster`` / ``scripts/local-cluster``: the docker-compose topology as processes on loopback.

PostgreSQL -> ``mlflow server`` (backend on PostgreSQL, artifacts served by the server) ->
``ray start --head`` -> ``ray start --address`` worker(s), each a process group of its own under
``root`` (pids, logs, data), so that ``down`` stops every process it started and nothing else.
The service commands are built here once; ``docker-compose.yml`` runs the same ones (a test
checks that they agree). Credentials come from ``cluster.env`` (dev-only defaults), overridden by
``cluster.local.env`` and the environment.

Both services that take commands are authenticated: Ray with token authentication (every node
and driver shares ``RAY_AUTH_TOKEN``), MLflow with its basic-auth app (an admin user whose
credentials drivers send as ``MLFLOW_TRACKING_USERNAME`` / ``MLFLOW_TRACKING_PASSWORD``). These
secrets are never committed: ``ensure_secrets`` generates the missing ones into the git-ignored
``cluster.local.env`` on the first ``up`` (docker compose reads the same file).

Modules: ``services`` (what runs: commands, ports, credentials, secrets), ``processes`` (the
process table and signals), ``local`` (``LocalCluster``: starting and stopping them here).
"""
