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
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import secrets
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from pathlib import Path

from orchestrator import http_ok
from orchestrator.errors import UserError

log = logging.getLogger("auxrl")

REPO = Path(__file__).resolve().parents[1]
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
STOP_SIGNALS = {"postgres": signal.SIGINT}  # PostgreSQL's fast shutdown (SIGTERM waits for clients)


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


# ---------------------------------------------------------------------------------------------
# Processes.


def _proc_table() -> dict[int, tuple[str, int]]:
    """pid -> (state, parent pid) of every process, from /proc."""
    table = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            with contextlib.suppress(OSError):
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
                table[int(entry.name)] = (fields[0], int(fields[1]))
    return table


def descendants(pid: int) -> list[int]:
    """Every descendant of pid (Ray starts its workers in sessions of their own)."""
    children: dict[int, list[int]] = {}
    for child, (_, parent) in _proc_table().items():
        children.setdefault(parent, []).append(child)
    out, todo = [], [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            out.append(child)
            todo.append(child)
    return out


def is_running(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"  # a zombie has exited


def _server_pids(pid: int) -> list[int]:
    """The process to signal for a clean stop: the service itself, not runuser wrapped around it."""
    try:
        wrapped = Path(f"/proc/{pid}/comm").read_text().strip() == "runuser"
    except OSError:
        return [pid]
    return [child for child, (_, parent) in _proc_table().items() if parent == pid] if wrapped else [pid]


def _signal_all(pids: list[int], sig: int) -> None:
    for pid in pids:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, sig)


def _which(name: str) -> str:
    """A console script of this environment (mlflow, ray) before any other on PATH."""
    local = Path(sys.executable).parent / name
    return str(local) if local.exists() else (shutil.which(name) or name)


def _postgres_bin() -> Path:
    """The directory of initdb/postgres, installing Debian's postgresql package when missing."""
    for candidate in (os.environ.get("AUXRL_PG_BIN"), *sorted(map(str, Path("/usr/lib/postgresql").glob("*/bin")),
                                                                 reverse=True)):
        if candidate and (Path(candidate) / "initdb").exists():
            return Path(candidate)
    found = shutil.which("initdb")
    if found:
        return Path(found).resolve().parent
    if os.geteuid() == 0 and shutil.which("apt-get"):
        log.info("PostgreSQL is not installed: installing Debian's postgresql package (a minute)")
        env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
        for cmd in (["apt-get", "update", "-qq"], ["apt-get", "install", "-y", "-qq", "postgresql"]):
            done = subprocess.run(cmd, env=env, capture_output=True, text=True)
            if done.returncode != 0:
                raise ClusterError(f"{' '.join(cmd)} failed: {done.stderr.strip()[-500:]}")
        return _postgres_bin()
    raise ClusterError("PostgreSQL (initdb, postgres) not found: install it (Debian/Ubuntu: apt-get install "
                       "postgresql; macOS: brew install postgresql) or set AUXRL_PG_BIN to its bin directory")


@dataclass
class Service:
    name: str
    argv: list[str]
    ready: str  # how to tell it is up: "log:<text>" or "http:<url>" or "tcp:<port>"
    env: dict[str, str] | None = None
    unset: tuple[str, ...] = ()  # variables of the caller's environment the service must not see


class LocalCluster:
    """The compose topology on 127.0.0.1: start, stop, restart or kill one service or all."""

    def __init__(self, root: str | os.PathLike = DEFAULT_ROOT, *, ports: Ports | None = None, head_cpus: int = 1,
                 worker_cpus: int = 1, local_env: str | os.PathLike | None = None):
        self.root = Path(root).resolve()
        self.state_file = self.root / "cluster.json"
        saved = json.loads(self.state_file.read_text()) if self.state_file.exists() else {}
        self.ports = ports or (Ports(**saved["ports"]) if "ports" in saved else Ports())
        # The secrets file the cluster was brought up with, so that `env --root` prints its secrets.
        self.local_env = Path(local_env or saved.get("local_env") or LOCAL_ENV_FILE).resolve()
        self.head_cpus, self.worker_cpus = head_cpus, worker_cpus
        self.creds = credentials(local_env=self.local_env)
        self._secrets: dict[str, str] | None = None

    # -- endpoints
    @property
    def tracking_uri(self) -> str:
        return f"http://127.0.0.1:{self.ports.mlflow}"

    @property
    def address(self) -> str:
        return f"127.0.0.1:{self.ports.ray}"

    @property
    def dashboard_url(self) -> str:
        return f"http://127.0.0.1:{self.ports.dashboard}"

    @property
    def secrets(self) -> dict[str, str]:
        """The cluster's secrets (generated into ``local_env`` on first use when absent)."""
        if self._secrets is None:
            self._secrets = ensure_secrets(self.local_env)
        return self._secrets

    @property
    def token_file(self) -> Path:
        return self.root / "ray_auth_token"

    def driver_env(self) -> dict[str, str]:
        """What a driver (``auxrl submit``, ``ray job submit``, a notebook) needs to use this cluster."""
        return {"RAY_ADDRESS": self.address, "RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN_PATH": str(self.token_file),
                "MLFLOW_TRACKING_URI": self.tracking_uri,
                "MLFLOW_TRACKING_USERNAME": self.secrets["MLFLOW_TRACKING_USERNAME"],
                "MLFLOW_TRACKING_PASSWORD": self.secrets["MLFLOW_TRACKING_PASSWORD"]}

    def _write_secret_files(self) -> None:
        """The Ray token as a file for RAY_AUTH_TOKEN_PATH, and the basic-auth app's config."""
        self.root.mkdir(parents=True, exist_ok=True)
        for path, text in ((self.token_file, self.secrets["RAY_AUTH_TOKEN"] + "\n"),
                           (self.root / "basic_auth.ini", auth_ini(f"sqlite:///{self.root / 'basic_auth.db'}"))):
            path.touch(mode=0o600)
            path.write_text(text)

    @property
    def ray_temp_dir(self) -> Path:
        # Its own temp dir keeps `ray.init()` elsewhere on this machine from finding this cluster
        # (it looks in /tmp/ray); short, because Ray puts unix sockets in it.
        return Path("/tmp") / f"auxrl-ray-{self.ports.ray}"

    # -- services
    def services(self) -> dict[str, Service]:
        return {name: self.service(name) for name in SERVICES}

    def service(self, name: str) -> Service:
        """The command that runs ``name`` here: the compose command with loopback hosts, ports and paths."""
        if name == "postgres":
            argv = [str(_postgres_bin() / "postgres"), "-D", str(self.root / "pgdata"), "-p", str(self.ports.postgres),
                    "-c", "listen_addresses=127.0.0.1", "-c", "unix_socket_directories="]
            return Service(name, self._as_postgres_user(argv), f"tcp:{self.ports.postgres}")
        if name == "mlflow":
            argv = mlflow_command(
                backend_uri=postgres_uri(self.creds, "127.0.0.1", self.ports.postgres),
                artifacts=str(self.root / "mlartifacts"), host="127.0.0.1", port=self.ports.mlflow,
                allowed_hosts=f"localhost:{self.ports.mlflow},127.0.0.1:{self.ports.mlflow}")
            env = {"MLFLOW_AUTH_CONFIG_PATH": str(self.root / "basic_auth.ini"),
                   "MLFLOW_AUTH_ADMIN_USERNAME": self.secrets["MLFLOW_TRACKING_USERNAME"],
                   "MLFLOW_AUTH_ADMIN_PASSWORD": self.secrets["MLFLOW_TRACKING_PASSWORD"],
                   "MLFLOW_FLASK_SERVER_SECRET_KEY": self.secrets["MLFLOW_FLASK_SERVER_SECRET_KEY"]}
            return Service(name, [_which("mlflow"), *argv[1:]], f"http:{self.tracking_uri}/health", env=env)
        if name == "ray-head":
            argv = ray_head_command(port=self.ports.ray, dashboard_host="127.0.0.1",
                                    dashboard_port=self.ports.dashboard, num_cpus=self.head_cpus)
            local = ["--node-ip-address", "127.0.0.1", "--temp-dir", str(self.ray_temp_dir)]
        elif name == "ray-worker":
            argv = ray_worker_command(address=self.address, num_cpus=self.worker_cpus)
            local = ["--node-ip-address", "127.0.0.1"]
        else:
            raise ClusterError(f"unknown service {name!r} (one of {', '.join(SERVICES)})")
        # --block stays last; the local-only flags go before it.
        # RAY_AUTH_TOKEN would win over the token file: every node reads the one file.
        return Service(name, [_which("ray"), *argv[1:-1], *local, argv[-1]], "log:Ray runtime started",
                       env={"RAY_USAGE_STATS_ENABLED": "0", "RAY_ADDRESS": "", "RAY_AUTH_MODE": "token",
                            "RAY_AUTH_TOKEN_PATH": str(self.token_file)}, unset=("RAY_AUTH_TOKEN",))

    def _as_postgres_user(self, argv: list[str]) -> list[str]:
        # PostgreSQL refuses to run as root; Debian's package creates the `postgres` user.
        return ["runuser", "-u", "postgres", "--", *argv] if os.geteuid() == 0 else argv

    def _pid_file(self, name: str) -> Path:
        return self.root / "pids" / f"{name}.pid"

    def _log_file(self, name: str) -> Path:
        return self.root / "logs" / f"{name}.log"

    def pid(self, name: str) -> int | None:
        path = self._pid_file(name)
        if not path.exists():
            return None
        pid = int(path.read_text())
        return pid if is_running(pid) else None

    def up(self) -> None:
        """Start every service that is not running, in dependency order."""
        self.root.mkdir(parents=True, exist_ok=True)
        self.state_file.write_text(json.dumps({"ports": asdict(self.ports), "tracking_uri": self.tracking_uri,
                                               "address": self.address, "dashboard": self.dashboard_url,
                                               "local_env": str(self.local_env)}, indent=2))
        for name in SERVICES:
            self.start(name)

    def down(self) -> None:
        """Stop every service, last started first; leaves the data (runs, artifacts) in root."""
        for name in reversed(SERVICES):
            self.stop(name)
        shutil.rmtree(self.ray_temp_dir, ignore_errors=True)

    def start(self, name: str, *, timeout: float = 180.0) -> int:
        if (pid := self.pid(name)) is not None:
            return pid
        if name == "postgres":
            self._init_postgres()
        self._write_secret_files()
        service = self.service(name)
        for sub in ("pids", "logs"):
            (self.root / sub).mkdir(parents=True, exist_ok=True)
        logfile = self._log_file(name)
        offset = logfile.stat().st_size if logfile.exists() else 0
        env = {k: v for k, v in os.environ.items() if k not in service.unset}
        with open(logfile, "ab") as out:
            proc = subprocess.Popen(service.argv, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                    start_new_session=True, env={**env, **(service.env or {})})
        self._pid_file(name).write_text(str(proc.pid))
        self._wait_ready(service, proc, logfile, offset, timeout)
        if name == "postgres":
            self._create_database()
        log.info("%-10s up (pid %d)", name, proc.pid)
        return proc.pid

    def stop(self, name: str, *, kill: bool = False, grace: float = 20.0) -> None:
        """Stop the service's whole process tree (SIGKILL at once with kill=True, as a crash would)."""
        pid = self.pid(name)
        if pid is None:
            self._pid_file(name).unlink(missing_ok=True)
            return
        tree = [pid, *descendants(pid)]
        if kill:
            _signal_all(tree, signal.SIGKILL)
        else:
            _signal_all(_server_pids(pid), STOP_SIGNALS.get(name, signal.SIGTERM))
            deadline = time.monotonic() + grace
            while time.monotonic() < deadline and is_running(pid):
                time.sleep(0.2)
            tree += [p for p in descendants(pid) if p not in tree]
            _signal_all(tree, signal.SIGKILL)  # whatever did not stop in time, and strays
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and any(is_running(p) for p in tree):
            time.sleep(0.1)
        self._pid_file(name).unlink(missing_ok=True)
        log.info("%-10s %s", name, "killed" if kill else "stopped")

    def restart(self, name: str) -> None:
        self.stop(name)
        self.start(name)

    def status(self) -> dict[str, int | None]:
        return {name: self.pid(name) for name in SERVICES}

    # -- readiness and PostgreSQL set-up
    def _wait_ready(self, service: Service, proc: subprocess.Popen, logfile: Path, offset: int,
                    timeout: float) -> None:
        kind, _, target = service.ready.partition(":")
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if proc.poll() is not None:
                tail = logfile.read_text(errors="replace")[offset:].strip().splitlines()[-5:]
                raise ClusterError(f"{service.name} exited with status {proc.returncode}: "
                                   f"{' | '.join(tail) or '(no output)'} (log: {logfile})")
            if kind == "log" and target in logfile.read_text(errors="replace")[offset:]:
                return
            if kind == "http" and http_ok(target):
                return
            if kind == "tcp" and _tcp_open(int(target)):
                return
            time.sleep(0.5)
        raise ClusterError(f"{service.name} not ready after {timeout:.0f} s (log: {logfile})")

    def _init_postgres(self) -> None:
        data = self.root / "pgdata"
        if (data / "PG_VERSION").exists():
            return
        pg_bin = _postgres_bin()
        data.mkdir(parents=True, exist_ok=True)
        pwfile = self.root / "pgpass.tmp"
        pwfile.write_text(self.creds["POSTGRES_PASSWORD"] + "\n")
        if os.geteuid() == 0:
            shutil.chown(data, "postgres", "postgres")
            shutil.chown(pwfile, "postgres", "postgres")
            _make_traversable(data.parent)
        try:
            done = subprocess.run(self._as_postgres_user([
                str(pg_bin / "initdb"), "-D", str(data), "-U", self.creds["POSTGRES_USER"], f"--pwfile={pwfile}",
                "--auth-host=scram-sha-256", "--auth-local=peer", "-E", "UTF8"]), capture_output=True, text=True)
        finally:
            pwfile.unlink(missing_ok=True)
        if done.returncode != 0:
            raise ClusterError(f"initdb failed: {done.stderr.strip()[-500:]}")

    def _create_database(self) -> None:
        import psycopg
        from psycopg import sql

        deadline = time.monotonic() + 30
        while True:
            try:
                conn = psycopg.connect(host="127.0.0.1", port=self.ports.postgres, user=self.creds["POSTGRES_USER"],
                                       password=self.creds["POSTGRES_PASSWORD"], dbname="postgres", autocommit=True)
                break
            except psycopg.OperationalError as err:  # listening, not yet accepting
                if time.monotonic() > deadline:
                    raise ClusterError(f"cannot connect to PostgreSQL: {err}") from None
                time.sleep(0.5)
        with conn.cursor() as cur:
            cur.execute("SELECT 1 FROM pg_database WHERE datname = %s", (self.creds["POSTGRES_DB"],))
            if cur.fetchone() is None:
                cur.execute(sql.SQL("CREATE DATABASE {}").format(sql.Identifier(self.creds["POSTGRES_DB"])))
        conn.close()


def _make_traversable(path: Path) -> None:
    """Let the postgres user reach its data dir (adds only the search bit, o+x, to ancestors)."""
    for parent in [path, *path.parents]:
        mode = parent.stat().st_mode
        if not mode & 0o001:
            log.info("adding o+x to %s so that the postgres user can reach its data directory", parent)
            parent.chmod(mode | 0o001)


def _tcp_open(port: int) -> bool:
    import socket

    with socket.socket() as sock:
        sock.settimeout(1)
        return sock.connect_ex(("127.0.0.1", port)) == 0
