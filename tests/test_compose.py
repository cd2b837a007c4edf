"""docker-compose.yml agrees with what scripts/local-cluster (and the cluster test) starts.

No Docker engine runs here, so the compose file is checked against the one place the service
commands are built (orchestrator.cluster): same services, same commands and flags, same ports,
ports published on localhost only, credentials from cluster.env, one shared storage volume.
"""

from __future__ import annotations

import re
import shlex
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

from orchestrator.cluster import (
    COMPOSE_PORTS,
    CREDENTIALS,
    SERVICES,
    LocalCluster,
    Ports,
    mlflow_command,
    postgres_uri,
    ray_head_command,
    ray_worker_command,
    read_env_file,
)

ROOT = Path(__file__).resolve().parents[1]
BIND = "${AUXRL_BIND_ADDRESS:-127.0.0.1}"


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load((ROOT / "docker-compose.yml").read_text())


def shell_command(service: dict) -> list[str]:
    """The argv a `sh -c "exec ..."` command runs, with compose's $$ escapes undone."""
    assert service["command"][:2] == ["sh", "-c"]
    argv = shlex.split(service["command"][2].replace("$$", "$"))
    assert argv[0] == "exec"
    return argv[1:]


def test_same_services(compose):
    assert set(compose["services"]) == set(SERVICES)


def test_mlflow_command_and_port(compose):
    service = compose["services"]["mlflow"]
    creds = {key: f"${{{key}}}" for key in CREDENTIALS}
    expected = mlflow_command(backend_uri=postgres_uri(creds, "postgres", COMPOSE_PORTS["postgres"]),
                              artifacts="/mlartifacts", host="0.0.0.0", port=COMPOSE_PORTS["mlflow"],
                              allowed_hosts="${MLFLOW_ALLOWED_HOSTS}")
    assert shell_command(service) == expected
    assert service["ports"] == [f"{BIND}:{COMPOSE_PORTS['mlflow']}:{COMPOSE_PORTS['mlflow']}"]
    assert {"mlartifacts:/mlartifacts"} <= set(service["volumes"])
    allowed = service["environment"]["MLFLOW_ALLOWED_HOSTS"].split(",")
    assert "mlflow:5000" in allowed  # what the Ray nodes send as Host: without it MLflow answers 403


def test_ray_commands_and_ports(compose):
    head, worker = compose["services"]["ray-head"], compose["services"]["ray-worker"]
    assert head["command"] == ray_head_command(port=COMPOSE_PORTS["ray"], dashboard_host="0.0.0.0",
                                               dashboard_port=COMPOSE_PORTS["dashboard"],
                                               num_cpus="${RAY_HEAD_CPUS:-1}")
    assert worker["command"] == ray_worker_command(address=f"ray-head:{COMPOSE_PORTS['ray']}",
                                                   num_cpus="${RAY_WORKER_CPUS:-2}")
    assert sorted(head["ports"]) == sorted(f"{BIND}:{COMPOSE_PORTS[p]}:{COMPOSE_PORTS[p]}"
                                           for p in ("ray", "dashboard"))
    # Scalable with --scale ray-worker=N: no fixed name, no published port.
    assert "container_name" not in worker and "ports" not in worker
    # Tune's storage_path on one volume, at the same path, on every node.
    for node in (head, worker):
        assert "shared:/shared" in node["volumes"]
        assert node["environment"]["AUXRL_STORAGE_PATH"].startswith("/shared/")
        assert node["environment"]["MLFLOW_TRACKING_URI"] == f"http://mlflow:{COMPOSE_PORTS['mlflow']}"


def test_only_localhost_is_published_and_postgres_not_at_all(compose):
    for name, service in compose["services"].items():
        for mapping in service.get("ports", []):
            assert mapping.startswith(f"{BIND}:"), f"{name} publishes {mapping} beyond localhost"
    assert "ports" not in compose["services"]["postgres"]


def test_credentials_come_from_the_env_file(compose):
    values = read_env_file(ROOT / "cluster.env")
    assert set(CREDENTIALS) <= set(values)
    assert "dev-only" in values["POSTGRES_PASSWORD"]
    assert "DEV-ONLY" in (ROOT / "cluster.env").read_text()
    for name in ("postgres", "mlflow", "ray-head", "ray-worker"):
        files = [entry["path"] for entry in compose["services"][name]["env_file"]]
        assert files[0] == "cluster.env", name
    text = (ROOT / "docker-compose.yml").read_text()
    for key in CREDENTIALS:  # no credential is written into the compose file itself
        assert not re.search(rf"{key}\s*[:=]\s*\w", text), key


def test_local_cluster_starts_the_same_commands():
    """The local processes are the compose commands with loopback hosts and ports (plus local-only flags)."""
    ports = Ports(postgres=31001, mlflow=31002, ray=31003, dashboard=31004)
    local = LocalCluster("/tmp/auxrl-compose-check", ports=ports)
    services = local.services()
    assert list(services) == list(SERVICES)
    mlflow = services["mlflow"].argv
    assert Path(mlflow[0]).name == "mlflow"
    assert mlflow[1:] == mlflow_command(
        backend_uri=postgres_uri(local.creds, "127.0.0.1", ports.postgres), artifacts=str(local.root / "mlartifacts"),
        host="127.0.0.1", port=ports.mlflow, allowed_hosts=f"localhost:{ports.mlflow},127.0.0.1:{ports.mlflow}")[1:]

    def without_local_flags(argv: list[str]) -> list[str]:
        out, skip = [], False
        for arg in argv:
            if skip:
                skip = False
            elif arg in ("--node-ip-address", "--temp-dir"):
                skip = True
            else:
                out.append(arg)
        return out

    head = without_local_flags(services["ray-head"].argv)
    assert head[1:] == ray_head_command(port=ports.ray, dashboard_host="127.0.0.1", dashboard_port=ports.dashboard,
                                        num_cpus=1)[1:]
    worker = without_local_flags(services["ray-worker"].argv)
    assert worker[1:] == ray_worker_command(address=f"127.0.0.1:{ports.ray}", num_cpus=1)[1:]
    postgres = services["postgres"].argv
    assert "listen_addresses=127.0.0.1" in postgres and str(ports.postgres) in postgres


@pytest.mark.skipif(shutil.which("docker") is None, reason="no docker CLI")
def test_docker_compose_accepts_the_file():
    probe = subprocess.run(["docker", "compose", "version"], capture_output=True, text=True)
    if probe.returncode != 0:
        pytest.skip("docker CLI without the compose plugin")
    done = subprocess.run(["docker", "compose", "-f", str(ROOT / "docker-compose.yml"), "config", "-q"],
                          capture_output=True, text=True, cwd=ROOT)
    assert done.returncode == 0, done.stderr
