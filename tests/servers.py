"""Real services the tests start: a free local port, and an ``mlflow server`` process on a SQLite store."""

from __future__ import annotations

import os
import secrets
import signal
import socket
import subprocess
from pathlib import Path

from orchestrator.cluster.processes import stop_tree, wait_until_ready, which
from orchestrator.cluster.services import auth_ini, mlflow_auth_env, mlflow_command
from orchestrator.rules.http import http_ok


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


class MlflowServer:
    """``mlflow server`` on a SQLite file under ``root``, started, stopped and killed as a real process.

    Plain (no login), or with ``basic_auth``: the cluster's own command and auth config (``mlflow_command``,
    ``auth_ini``, ``mlflow_auth_env``), whose admin login is ``admin``; logged-in users may read every
    experiment. It keeps its port across restarts."""

    def __init__(self, root: Path, *, basic_auth: bool = False):
        self.root, self.port, self.proc = root, free_port(), None
        self.uri, self.log = f"http://127.0.0.1:{self.port}", root / "mlflow-server.log"
        self.admin = ("auxrl-admin", secrets.token_urlsafe(16)) if basic_auth else None
        backend, artifacts = f"sqlite:///{root / 'mlflow.db'}", str(root / "artifacts")
        self.env = {k: v for k, v in os.environ.items() if not k.startswith("MLFLOW_TRACKING_")}
        if basic_auth:
            ini = root / "basic_auth.ini"
            ini.write_text(auth_ini(f"sqlite:///{root / 'auth.db'}"))
            self.argv = mlflow_command(backend_uri=backend, artifacts=artifacts, host="127.0.0.1", port=self.port,
                                       allowed_hosts=f"127.0.0.1:{self.port},localhost:{self.port}")[1:]
            self.env |= mlflow_auth_env(ini, *self.admin, secret_key=secrets.token_hex(16))
        else:
            self.argv = ["server", "--backend-store-uri", backend, "--artifacts-destination", artifacts,
                         "--host", "127.0.0.1", "--port", str(self.port), "--workers", "1"]

    def start(self, timeout: float = 180) -> None:
        with open(self.log, "ab") as out:
            self.proc = subprocess.Popen([which("mlflow"), *self.argv], stdout=out, stderr=subprocess.STDOUT,
                                         stdin=subprocess.DEVNULL, start_new_session=True, env=self.env)
        if not wait_until_ready(self.proc, lambda: http_ok(f"{self.uri}/health"), timeout):
            self.stop()
            raise RuntimeError(f"mlflow server not ready after {timeout:g} s:\n{self.log.read_text()[-2000:]}")

    def kill(self) -> None:
        """Gone at once, as a crashed server is (SIGKILL to its process group)."""
        os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait()

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            stop_tree(self.proc.pid)

    def __enter__(self) -> MlflowServer:
        self.start()
        return self

    def __exit__(self, *_) -> None:
        self.stop()
