"""docker-compose.yml agrees with what scripts/local-cluster (and the cluster test) starts.

No Docker engine runs here, so the compose file is checked against the one place the service
commands are built (orchestrator.cluster): same services, same commands and flags, same ports,
ports published on localhost only, credentials from cluster.env, secrets (Ray's token, MLflow's
basic-auth admin) from the git-ignored cluster.local.env only, one shared storage volume.
"""

from __future__ import annotations

import re
import shlex
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

from orchestrator.cluster.local import LocalCluster
from orchestrator.cluster.services import (
    COMPOSE_PORTS,
    CREDENTIALS,
    SECRETS,
    SERVICES,
    Ports,
    auth_ini,
    ensure_secrets,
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


def shell_command(service: dict) -> tuple[dict[str, str], list[str]]:
    """The exports and the argv of a `sh -c "export ... && exec ..."` command, with compose's $$ escapes undone."""
    assert service["command"][:2] == ["sh", "-c"]
    script = service["command"][2].replace("$$", "$")
    exports: dict[str, str] = {}
    if script.startswith("export "):
        head, script = script.split(" && ", 1)
        exports = dict(item.split("=", 1) for item in shlex.split(head)[1:])
    argv = shlex.split(script)
    assert argv[0] == "exec"
    return exports, argv[1:]


def test_same_services(compose):
    assert set(compose["services"]) == set(SERVICES)


def test_mlflow_command_and_port(compose):
    service = compose["services"]["mlflow"]
    creds = {key: f"${{{key}}}" for key in CREDENTIALS}
    expected = mlflow_command(backend_uri=postgres_uri(creds, "postgres", COMPOSE_PORTS["postgres"]),
                              artifacts="/mlartifacts", host="0.0.0.0", port=COMPOSE_PORTS["mlflow"],
                              allowed_hosts="${MLFLOW_ALLOWED_HOSTS}")
    exports, argv = shell_command(service)
    assert argv == expected
    assert argv[argv.index("--app-name") + 1] == "basic-auth"
    # The basic-auth admin is the user drivers log in as (MLFLOW_TRACKING_* from cluster.local.env).
    assert exports == {"MLFLOW_AUTH_ADMIN_USERNAME": "${MLFLOW_TRACKING_USERNAME}",
                       "MLFLOW_AUTH_ADMIN_PASSWORD": "${MLFLOW_TRACKING_PASSWORD}"}
    config = service["environment"]["MLFLOW_AUTH_CONFIG_PATH"]
    assert f"./mlflow-auth.ini:{config}:ro" in service["volumes"]
    ini = (ROOT / "mlflow-auth.ini").read_text()
    assert ini.split("[mlflow]", 1)[1] == auth_ini("sqlite:////mlflow-auth/basic_auth.db").split("[mlflow]", 1)[1]
    assert "mlflow-auth:/mlflow-auth" in service["volumes"] and "mlflow-auth" in compose["volumes"]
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


def test_secrets_come_only_from_the_local_env_file(compose):
    """Ray's token and the MLflow admin are never committed: cluster.local.env (git-ignored) is required."""
    anchor = compose["x-auxrl"]["env_file"]
    assert {"path": "cluster.local.env", "required": True} in anchor
    for name in ("mlflow", "ray-head", "ray-worker"):
        assert [e["path"] for e in compose["services"][name]["env_file"]] == ["cluster.env", "cluster.local.env"]
    for name in ("ray-head", "ray-worker"):
        assert compose["services"][name]["environment"]["RAY_AUTH_MODE"] == "token"
    committed = (ROOT / "docker-compose.yml").read_text() + (ROOT / "cluster.env").read_text()
    for key in SECRETS:
        assert not re.search(rf"{key}\s*[:=]\s*\w", committed), key
    ignored = subprocess.run(["git", "check-ignore", "-q", "cluster.local.env"], cwd=ROOT)
    assert ignored.returncode == 0, "cluster.local.env is not git-ignored"


def test_missing_secrets_are_generated_once_and_kept(tmp_path):
    path = tmp_path / "cluster.local.env"
    path.write_text("MLFLOW_TRACKING_USERNAME=alice\n")
    first = ensure_secrets(path, env={})
    assert first["MLFLOW_TRACKING_USERNAME"] == "alice"  # the user's own value stays
    assert len(first["RAY_AUTH_TOKEN"]) == 64 and len(first["MLFLOW_TRACKING_PASSWORD"]) >= 24
    assert ensure_secrets(path, env={}) == first  # generated once, then read back
    assert ensure_secrets(path, env={"RAY_AUTH_TOKEN": "from-env"})["RAY_AUTH_TOKEN"] == "from-env"
    fresh = tmp_path / "new.env"
    ensure_secrets(fresh, env={})
    assert fresh.stat().st_mode & 0o077 == 0  # readable by its owner only


def test_local_cluster_starts_the_same_commands(tmp_path):
    """The local processes are the compose commands with loopback hosts and ports (plus local-only flags)."""
    ports = Ports(postgres=31001, mlflow=31002, ray=31003, dashboard=31004)
    local = LocalCluster(tmp_path / "cluster", ports=ports, local_env=tmp_path / "cluster.local.env")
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
    # Authentication as in compose: every Ray node reads one token; MLflow runs its basic-auth app.
    for name in ("ray-head", "ray-worker"):
        env = services[name].env
        assert env["RAY_AUTH_MODE"] == "token" and env["RAY_AUTH_TOKEN_PATH"] == str(local.token_file)
        assert "RAY_AUTH_TOKEN" in services[name].unset
    env = services["mlflow"].env
    assert env["MLFLOW_AUTH_ADMIN_PASSWORD"] == local.secrets["MLFLOW_TRACKING_PASSWORD"]
    assert env["MLFLOW_AUTH_CONFIG_PATH"] == str(local.root / "basic_auth.ini")
    driver = local.driver_env()
    assert driver["RAY_AUTH_TOKEN_PATH"] == str(local.token_file)
    assert driver["MLFLOW_TRACKING_USERNAME"] == local.secrets["MLFLOW_TRACKING_USERNAME"]


@pytest.mark.skipif(shutil.which("docker") is None, reason="no docker CLI")
def test_docker_compose_accepts_the_file():
    probe = subprocess.run(["docker", "compose", "version"], capture_output=True, text=True)
    if probe.returncode != 0:
        pytest.skip("docker CLI without the compose plugin")
    done = subprocess.run(["docker", "compose", "-f", str(ROOT / "docker-compose.yml"), "config", "-q"],
                          capture_output=True, text=True, cwd=ROOT)
    assert done.returncode == 0, done.stderr


def test_the_image_copies_every_package_pyproject_installs_before_installing_it():
    """The Dockerfile's `pip install -e .` installs what pyproject.toml's packages.find includes: each of those
    packages must be copied into the image before it (commands/ was not, so the image's `auxrl` failed on
    import). Static: it runs in every CI, where no Docker engine may start."""
    import re
    import tomllib

    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text())
    include = pyproject["tool"]["setuptools"]["packages"]["find"]["include"]
    packages = sorted({pattern.rstrip("*").rstrip(".") for pattern in include})
    dockerfile = (ROOT / "Dockerfile").read_text()
    install = dockerfile.index('pip install -e "')
    copied = set(re.findall(r"^COPY (\S+) \./\S*$", dockerfile[:install], flags=re.MULTILINE))
    assert packages == ["auxrl", "commands", "dashboards", "orchestrator", "workers"]  # what the check reads
    assert [p for p in packages if p not in copied] == [], f"not copied before the install: {copied}"
