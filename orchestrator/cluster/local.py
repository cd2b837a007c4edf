"""``LocalCluster``: the compose services as process groups on 127.0.0.1 under one root (pids,
logs, data, secrets files), started in dependency order, stopped in reverse, one by one or all."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from orchestrator.cluster.processes import (
    is_running,
    make_traversable,
    postgres_bin,
    server_pids,
    stop_tree,
    tcp_open,
    wait_until_ready,
    which,
)
from orchestrator.cluster.services import (
    DEFAULT_ROOT,
    LOCAL_ENV_FILE,
    SERVICES,
    ClusterError,
    Ports,
    auth_ini,
    credentials,
    ensure_secrets,
    log,
    mlflow_auth_env,
    mlflow_command,
    postgres_uri,
    ray_head_command,
    ray_worker_command,
)
from orchestrator.rules.http import http_ok
from orchestrator.rules.state_files import read_state, write_state

STOP_SIGNALS = {"postgres": signal.SIGINT}  # PostgreSQL's fast shutdown (SIGTERM waits for clients)


@dataclass
class Service:
    name: str
    argv: list[str]
    ready: str  # how to tell it is up: "log:<text>" or "http:<url>" or "tcp:<port>"
    env: dict[str, str] | None = None
    unset: tuple[str, ...] = ()  # variables of the caller's environment the service must not see


CLUSTER_FORMAT = 1  # of cluster.json (a file written before it had a format is read as this one)


class LocalCluster:
    """The compose topology on 127.0.0.1: start, stop, restart or kill one service or all."""

    def __init__(self, root: str | os.PathLike = DEFAULT_ROOT, *, ports: Ports | None = None, head_cpus: int = 1,
                 worker_cpus: int = 1, local_env: str | os.PathLike | None = None):
        self.root = Path(root).resolve()
        self.state_file = self.root / "cluster.json"
        saved = read_state(self.state_file, CLUSTER_FORMAT, what="the local cluster's ports and secrets file",
                           remedy=f"remove it (auxrl cluster up writes it again), or give another --root than "
                                  f"{self.root}", legacy=True) or {}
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
            argv = [str(postgres_bin() / "postgres"), "-D", str(self.root / "pgdata"), "-p", str(self.ports.postgres),
                    "-c", "listen_addresses=127.0.0.1", "-c", "unix_socket_directories="]
            return Service(name, self._as_postgres_user(argv), f"tcp:{self.ports.postgres}")
        if name == "mlflow":
            argv = mlflow_command(
                backend_uri=postgres_uri(self.creds, "127.0.0.1", self.ports.postgres),
                artifacts=str(self.root / "mlartifacts"), host="127.0.0.1", port=self.ports.mlflow,
                allowed_hosts=f"localhost:{self.ports.mlflow},127.0.0.1:{self.ports.mlflow}")
            env = mlflow_auth_env(self.root / "basic_auth.ini", self.secrets["MLFLOW_TRACKING_USERNAME"],
                                  self.secrets["MLFLOW_TRACKING_PASSWORD"],
                                  self.secrets["MLFLOW_FLASK_SERVER_SECRET_KEY"])
            return Service(name, [which("mlflow"), *argv[1:]], f"http:{self.tracking_uri}/health", env=env)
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
        return Service(name, [which("ray"), *argv[1:-1], *local, argv[-1]], "log:Ray runtime started",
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
        write_state(self.state_file, {"ports": asdict(self.ports), "tracking_uri": self.tracking_uri,
                                      "address": self.address, "dashboard": self.dashboard_url,
                                      "local_env": str(self.local_env)}, CLUSTER_FORMAT)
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
        stop_tree(pid, first=server_pids(pid), sig=STOP_SIGNALS.get(name, signal.SIGTERM), grace=grace, kill=kill)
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
        checks = {"log": lambda: target in logfile.read_text(errors="replace")[offset:],
                  "http": lambda: http_ok(target), "tcp": lambda: tcp_open(int(target))}
        if wait_until_ready(proc, checks[kind], timeout):
            return
        if proc.poll() is not None:
            tail = logfile.read_text(errors="replace")[offset:].strip().splitlines()[-5:]
            raise ClusterError(f"{service.name} exited with status {proc.returncode}: "
                               f"{' | '.join(tail) or '(no output)'} (log: {logfile})")
        raise ClusterError(f"{service.name} not ready after {timeout:.0f} s (log: {logfile})")

    def _init_postgres(self) -> None:
        data = self.root / "pgdata"
        if (data / "PG_VERSION").exists():
            return
        pg_bin = postgres_bin()
        data.mkdir(parents=True, exist_ok=True)
        pwfile = self.root / "pgpass.tmp"
        pwfile.write_text(self.creds["POSTGRES_PASSWORD"] + "\n")
        if os.geteuid() == 0:
            shutil.chown(data, "postgres", "postgres")
            shutil.chown(pwfile, "postgres", "postgres")
            make_traversable(data.parent)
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

