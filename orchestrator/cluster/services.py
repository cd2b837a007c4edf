"""What the cluster runs, shared with docker-compose.yml (tests/test_compose.py compares them):
the service names and ports, each service's command, and where its credentials and secrets come
from (cluster.env < cluster.local.env < the environment)."""

from __future__ import annotations

import logging
import os
import secrets
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from orchestrator.rules.errors import UserError

log = logging.getLogger("auxrl")

REPO = Path(__file__).resolve().parents[2]
ENV_FILE = REPO / "cluster.env"
LOCAL_ENV_FILE = REPO / "cluster.local.env"  # the user's own values (git-ignored)
DEFAULT_ROOT = ".cluster"
CREDENTIALS = ("POSTGRES_USER", "POSTGRES_PASSWORD", "POSTGRES_DB")
# Secrets of the cluster, generated when absent (never committed): what each one is made of.
SECRETS = {
    "MLFLOW_TRACKING_USERNAME": lambda: "auxrl-admin",
    "MLFLOW_TRACKING_PASSWORD": lambda: secrets.token_urlsafe(24),
    "MLFLOW_FLASK_SERVER_SECRET_KEY": lambda: secrets.token_hex(32),  # the basic-auth app's CSRF key
    "RAY_AUTH_TOKEN": lambda: secrets.token_hex(32),
}
# Inside the compose network: the ports the services listen on in their containers.
COMPOSE_PORTS = {"postgres": 5432, "mlflow": 5000, "ray": 6379, "dashboard": 8265}
SERVICES = ("postgres", "mlflow", "ray-head", "ray-worker")  # start order; stopped in reverse


class ClusterError(UserError):
    """A service that cannot be started or stopped (reported in one line)."""


@dataclass(frozen=True)
class Ports:
    """Loopback ports of the local cluster: outside Ray's worker-port range (10002-19999)."""

    postgres: int = 25432
    mlflow: int = 25000
    ray: int = 26379
    dashboard: int = 28265


# ---------------------------------------------------------------------------------------------
# The service commands, shared with docker-compose.yml (tests/test_compose.py compares them).


def mlflow_command(*, backend_uri: str, artifacts: str, host: str, port: int, allowed_hosts: str) -> list[str]:
    # --app-name basic-auth: every API call needs the admin's (or a user's) credentials; /health stays open.
    return ["mlflow", "server", "--app-name", "basic-auth", "--backend-store-uri", backend_uri,
            "--artifacts-destination", artifacts, "--serve-artifacts", "--host", host, "--port", str(port),
            "--workers", "2", "--allowed-hosts", allowed_hosts]


def auth_ini(database_uri: str) -> str:
    """The MLflow basic-auth app's config: its user store at ``database_uri``; the admin user is
    created on the first start from MLFLOW_AUTH_ADMIN_USERNAME / MLFLOW_AUTH_ADMIN_PASSWORD.
    Logged-in users may read every experiment (a research team's shared store)."""
    return ("[mlflow]\n"
            "default_permission = READ\n"
            f"database_uri = {database_uri}\n"
            "authorization_function = mlflow.server.auth:authenticate_request_basic_auth\n")


def mlflow_auth_env(config_path: str | os.PathLike, username: str, password: str, secret_key: str) -> dict[str, str]:
    """The environment of the basic-auth MLflow server: its config (``auth_ini``), the admin it creates on
    the first start, and the CSRF key of its Flask app."""
    return {"MLFLOW_AUTH_CONFIG_PATH": str(config_path), "MLFLOW_AUTH_ADMIN_USERNAME": username,
            "MLFLOW_AUTH_ADMIN_PASSWORD": password, "MLFLOW_FLASK_SERVER_SECRET_KEY": secret_key}


def ray_head_command(*, port: int, dashboard_host: str, dashboard_port: int, num_cpus: int | str) -> list[str]:
    return ["ray", "start", "--head", "--port", str(port), "--dashboard-host", dashboard_host,
            "--dashboard-port", str(dashboard_port), "--num-cpus", str(num_cpus), "--disable-usage-stats", "--block"]


def ray_worker_command(*, address: str, num_cpus: int | str) -> list[str]:
    return ["ray", "start", "--address", address, "--num-cpus", str(num_cpus), "--disable-usage-stats", "--block"]


def postgres_uri(creds: Mapping[str, str], host: str, port: int) -> str:
    return (f"postgresql://{creds['POSTGRES_USER']}:{creds['POSTGRES_PASSWORD']}@{host}:{port}/"
            f"{creds['POSTGRES_DB']}")


def read_env_file(path: Path = ENV_FILE) -> dict[str, str]:
    """KEY=VALUE lines (comments and blanks skipped), as docker compose reads an env_file."""
    values: dict[str, str] = {}
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith("#") or "=" not in line:
            continue
        key, value = line.split("=", 1)
        values[key.strip()] = value.strip().strip("'\"")
    return values


def credentials(env: Mapping[str, str] | None = None, local_env: Path = LOCAL_ENV_FILE) -> dict[str, str]:
    """cluster.env's dev-only defaults < cluster.local.env < the environment (as compose reads them)."""
    env = os.environ if env is None else env
    defaults = read_env_file(ENV_FILE)
    if local_env.exists():
        defaults.update(read_env_file(local_env))
    return {key: env.get(key) or defaults[key] for key in CREDENTIALS}


def ensure_secrets(local_env: Path = LOCAL_ENV_FILE, env: Mapping[str, str] | None = None) -> dict[str, str]:
    """The cluster's secrets: the environment < cluster.local.env; each one missing from both is
    generated and appended to ``local_env`` (created readable by its owner only)."""
    env = os.environ if env is None else env
    known = read_env_file(local_env) if local_env.exists() else {}
    missing = [key for key in SECRETS if not (env.get(key) or known.get(key))]
    if missing:
        new = not local_env.exists()
        with open(local_env, "a") as out:
            if new:
                local_env.chmod(0o600)
                out.write("# Secrets of this machine's auxrl cluster (git-ignored; read by docker compose and\n"
                          "# scripts/local-cluster). Generated where absent; edit them before the first `up`.\n")
            for key in missing:
                known[key] = SECRETS[key]()
                out.write(f"{key}={known[key]}\n")
        log.info("generated %s in %s", ", ".join(missing), local_env)
    return {key: env.get(key) or known[key] for key in SECRETS}

