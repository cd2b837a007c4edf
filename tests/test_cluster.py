"""Scaling out, on the local-cluster topology (the compose services as processes on loopback).

A real PostgreSQL, a real ``mlflow server`` on it, a Ray head and a Ray worker started with
``ray start``; the smoke grid submitted to them with ``--address`` and an ``http://`` tracking
URI; everything checked through MLflow's REST API. Mid-grid the MLflow server is killed and
started again (the driver must buffer and retry: no metric lost, none doubled) and the Ray worker
is killed mid-trial (the trial must resume from its checkpoint and the grid complete). Both
services authenticate (Ray's token, MLflow's basic-auth app): the driver uses what
``auxrl cluster env`` prints, and a wrong token or an anonymous client is refused.
"""

from __future__ import annotations

import os
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
import requests

from orchestrator.cluster.local import LocalCluster
from orchestrator.cluster.processes import descendants, is_running
from orchestrator.cluster.services import SERVICES, Ports
from tests.servers import free_port

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def cluster(request):
    failed_before = request.session.testsfailed
    installed = subprocess.run([str(ROOT / "scripts" / "install-postgres")], capture_output=True, text=True)
    if installed.returncode != 0:
        pytest.fail(f"PostgreSQL is needed for the cluster tests: {installed.stderr.strip()}")
    root = Path(tempfile.mkdtemp(prefix="auxrl-cluster-", dir="/tmp"))
    root.chmod(0o755)  # the postgres user (PostgreSQL refuses root) must reach its data dir
    ports = Ports(postgres=free_port(), mlflow=free_port(), ray=free_port(), dashboard=free_port())
    local = LocalCluster(root, ports=ports, head_cpus=1, worker_cpus=1, local_env=root / "cluster.local.env")
    try:
        local.up()
        yield local
    finally:
        pids = [p for name in SERVICES if (pid := local.pid(name)) for p in (pid, *descendants(pid))]
        local.down()
        left = [p for p in pids if is_running(p)]
        assert not left, f"processes left behind by down: {left}"
        assert all(v is None for v in local.status().values())
        if request.session.testsfailed == failed_before:  # keep the logs and data of a failure
            shutil.rmtree(root, ignore_errors=True)


class Rest:
    """The few MLflow REST API calls the checks need (no MLflow client: what a user's tools see)."""

    def __init__(self, uri: str, auth: tuple[str, str] | None):
        self.uri, self.auth = uri, auth

    def get(self, path: str, **params):
        response = requests.get(f"{self.uri}/api/2.0/mlflow/{path}", params=params, auth=self.auth, timeout=10)
        response.raise_for_status()
        return response.json()

    def experiment_id(self, name: str) -> str | None:
        response = requests.get(f"{self.uri}/api/2.0/mlflow/experiments/get-by-name",
                                params={"experiment_name": name}, auth=self.auth, timeout=10)
        return response.json()["experiment"]["experiment_id"] if response.ok else None

    def runs(self, experiment_id: str) -> list[dict]:
        response = requests.post(f"{self.uri}/api/2.0/mlflow/runs/search",
                                 json={"experiment_ids": [experiment_id], "max_results": 1000}, auth=self.auth,
                                 timeout=10)
        response.raise_for_status()
        return response.json().get("runs", [])

    def history(self, run_id: str, key: str) -> list[int]:
        return [m["step"] for m in self.get("metrics/get-history", run_id=run_id, metric_key=key).get("metrics", [])]

    def artifact(self, run: dict, path: str) -> str:
        base = run["info"]["artifact_uri"].removeprefix("mlflow-artifacts:")
        response = requests.get(f"{self.uri}/api/2.0/mlflow-artifacts/artifacts{base}/{path}", auth=self.auth,
                                timeout=10)
        response.raise_for_status()
        return response.text


def tags(run: dict) -> dict[str, str]:
    return {t["key"]: t["value"] for t in run["data"].get("tags", [])}


def metrics(run: dict) -> dict[str, float]:
    return {m["key"]: m["value"] for m in run["data"].get("metrics", [])}


def wait_for(what: str, check, timeout: float, driver: subprocess.Popen, log: Path):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = check()
        if value:
            return value
        if driver.poll() is not None:
            pytest.fail(f"driver exited ({driver.returncode}) before {what}:\n{log.read_text()[-3000:]}")
        time.sleep(1)
    pytest.fail(f"timed out waiting for {what}:\n{log.read_text()[-3000:]}")


def unless_slow(ask, *args):
    """``ask(*args)``, or None where the server does not answer in time: wait_for asks again (a server just
    started on a loaded machine can take longer than a request's read timeout)."""
    try:
        return ask(*args)
    except requests.RequestException:
        return None


def admin(cluster: LocalCluster) -> tuple[str, str]:
    return cluster.secrets["MLFLOW_TRACKING_USERNAME"], cluster.secrets["MLFLOW_TRACKING_PASSWORD"]


def driver_env(cluster: LocalCluster) -> dict[str, str]:
    """This process's environment plus what `auxrl cluster env` prints (RAY_ADDRESS, token, MLflow login)."""
    done = subprocess.run([sys.executable, "-m", "commands", "cluster", "env", "--root", str(cluster.root)],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    exports = dict(shlex.split(line.removeprefix("export "))[0].split("=", 1) for line in done.stdout.splitlines()
                   if line.startswith("export "))
    assert set(exports) >= {"RAY_ADDRESS", "RAY_AUTH_TOKEN_PATH", "MLFLOW_TRACKING_URI", "MLFLOW_TRACKING_USERNAME",
                            "MLFLOW_TRACKING_PASSWORD"}
    assert exports == cluster.driver_env()
    env = {k: v for k, v in os.environ.items() if not k.startswith(("RAY_", "MLFLOW_TRACKING"))}
    return {**env, **exports}


def trial_runs(rest: Rest, experiment_id: str) -> list[dict]:
    try:
        return [r for r in rest.runs(experiment_id) if tags(r).get("auxrl.kind") == "trial"]
    except requests.RequestException:  # the server is down right now (we restart it)
        return []


def test_smoke_grid_on_the_cluster_survives_a_tracking_restart_and_a_worker_loss(cluster, tmp_path):
    # The smoke grid with one seed: 4 trials, two at a time, so a second pair is still to run whenever the
    # restart and the kill land (the 8-trial grid took 10 of the suite's 51 minutes on a slow 2-core VM).
    spec = (ROOT / "experiments" / "smoke.yaml").read_text().replace("name: smoke", "name: cluster-smoke")
    assert "seed: [0, 1]" in spec
    spec = spec.replace("seed: [0, 1]", "seed: [0]")
    spec = spec.replace("execution: {", f"execution: {{storage_path: {tmp_path / 'ray'}, ")
    spec_path = tmp_path / "smoke.yaml"
    spec_path.write_text(spec)
    log = tmp_path / "driver.log"
    rest = Rest(cluster.tracking_uri, admin(cluster))
    with open(log, "w") as out:
        driver = subprocess.Popen(
            [sys.executable, "-m", "commands", "submit", str(spec_path), "--no-progress"],
            stdout=out, stderr=subprocess.STDOUT, cwd=tmp_path, env=driver_env(cluster))
    try:
        exp = wait_for("the experiment", lambda: unless_slow(rest.experiment_id, "cluster-smoke"), 120, driver, log)

        # 1. The tracking server goes away while trials report, and comes back.
        wait_for("a trial's first metrics", lambda: any(metrics(r) for r in trial_runs(rest, exp)), 240, driver, log)
        cluster.stop("mlflow", kill=True)
        time.sleep(10)  # trials keep reporting into the outage
        cluster.start("mlflow")

        # 2. The worker node dies while both nodes run a trial (1 CPU each) that has reported.
        def two_running():
            runs = trial_runs(rest, exp)
            busy = [r for r in runs if r["info"]["status"] == "RUNNING" and metrics(r)]
            return len(busy) >= 2
        wait_for("two trials mid-run", two_running, 240, driver, log)
        cluster.stop("ray-worker", kill=True)
        time.sleep(5)
        cluster.start("ray-worker")  # as compose's restart policy would

        driver.wait(timeout=900)
    finally:
        if driver.poll() is None:
            driver.kill()
    text = log.read_text()
    assert driver.returncode == 0, text[-3000:]
    assert "does not answer" in text and "answers again" in text, "the restart did not hit the driver mid-grid"

    runs = rest.runs(exp)
    parents = [r for r in runs if tags(r).get("auxrl.kind") == "grid"]
    kids = [r for r in runs if tags(r).get("auxrl.kind") == "trial"]
    assert len(parents) == 1 and len(kids) == 4, [r["info"]["run_name"] for r in runs]
    parent = parents[0]
    assert parent["info"]["status"] == "FINISHED"
    assert {tags(r)["mlflow.parentRunId"] for r in kids} == {parent["info"]["run_id"]}
    assert len({tags(r)["auxrl.trial_key"] for r in kids}) == 4
    retried = [r for r in kids if int(tags(r).get("auxrl.retries", "0")) >= 1]
    assert retried, "no trial was retried: the worker kill did not hit a running trial"
    for run in kids:
        assert run["info"]["status"] == "FINISHED", tags(run)
        run_id = run["info"]["run_id"]
        # Every point exactly once, through the outage and the retried trial.
        assert sorted(rest.history(run_id, "eval/return")) == [0, 1000, 2000, 3000], run["info"]["run_name"]
        assert sorted(rest.history(run_id, "train/critic_loss")) == [1000, 1500, 2000, 2500, 3000]
        assert "norm_max_return" in metrics(run) or "degenerate" in rest.artifact(parent, "summary.csv")
    assert "env: [Pendulum-v1]" in rest.artifact(parent, "spec.yaml")
    summary = rest.artifact(parent, "summary.csv").strip().splitlines()
    assert len(summary) == 1 + 4 and all(",FINISHED," in row for row in summary[1:])
    # The artifacts live in the server's artifact store, not on the client.
    assert list((cluster.root / "mlartifacts").rglob("summary.csv"))


def test_a_driver_with_a_wrong_token_or_no_login_is_refused_in_one_line(cluster, tmp_path):
    spec = tmp_path / "spec.yaml"
    spec.write_text("name: intruder\ngrid: {env: [Pendulum-v1], algo: [td3], aux: [none], seed: [0]}\n"
                    f"train: {{steps: 300}}\nexecution: {{storage_path: {tmp_path / 'ray'}}}\n")
    wrong = tmp_path / "wrong_token"
    wrong.write_text("0" * 64 + "\n")
    cmd = [sys.executable, "-m", "commands", "submit", str(spec), "--no-progress"]
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path, timeout=300,
                          env={**driver_env(cluster), "RAY_AUTH_TOKEN_PATH": str(wrong)})
    assert done.returncode == 2, done.stderr[-2000:]
    lines = done.stderr.strip().splitlines()
    assert lines[-1].startswith("auxrl submit: error: the Ray cluster at")
    assert "refused this driver's token" in lines[-1]
    assert "Traceback" not in done.stderr
    assert Rest(cluster.tracking_uri, admin(cluster)).experiment_id("intruder") is None  # nothing recorded

    anonymous = requests.post(f"{cluster.tracking_uri}/api/2.0/mlflow/runs/search", json={"experiment_ids": ["0"]},
                              timeout=10)
    assert anonymous.status_code == 401
    assert requests.get(f"{cluster.tracking_uri}/health", timeout=10).status_code == 200  # probes need no login
    env = {**driver_env(cluster), "MLFLOW_TRACKING_PASSWORD": "not-the-password"}
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path, timeout=300, env=env)
    assert done.returncode == 2 and "refused this client's login" in done.stderr, done.stderr[-2000:]
    assert "Traceback" not in done.stderr


def test_plugins_are_shipped_to_every_node_with_the_job(cluster, tmp_path):
    """A task and an agent from a plugin that exists only in the driver's folder: the grid's trials run on
    both nodes, each importing the plugin from the copy Ray shipped with the job (runtime_env py_modules)."""
    source = tmp_path / "lab" / "labplug"
    shutil.copytree(ROOT / "examples", source, ignore=shutil.ignore_patterns("__pycache__"))
    imports = tmp_path / "imports.log"
    init = source / "__init__.py"
    init.write_text(f"import os as _os\nwith open({str(imports)!r}, 'a') as _log:\n"
                    f"    _log.write(f'{{_os.getpid()}} {{__file__}}\\n')\n" + init.read_text())
    spec_path = tmp_path / "lab" / "plugged.yaml"
    spec_path.write_text(
        "name: cluster-plugged\nplugins: [labplug.kstep_forward]\n"
        "grid: {env: [Pendulum-v1], algo: [td3, ddpg], aux: [none, fsp3], seed: [0]}\n"
        "train: {steps: 300, eval_every: 150, eval_episodes: 1, warmup_steps: 100, pretrain_steps: 10, "
        "batch_size: 32}\n"
        f"execution: {{storage_path: {tmp_path / 'ray'}}}\n")
    # The driver finds the plugin on its PYTHONPATH, which Ray does not pass on to workers, and runs from a folder
    # without it (Ray puts the driver's folder on the workers' path, as if every node had the same files).
    env = driver_env(cluster)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(source.parent), env.get("PYTHONPATH")) if p)
    done = subprocess.run([sys.executable, "-m", "commands", "submit", str(spec_path), "--plugin", "labplug.ddpg",
                           "--no-progress"], capture_output=True, text=True, cwd=tmp_path, timeout=900, env=env)
    assert done.returncode == 0, (done.stdout + done.stderr)[-3000:]
    rest = Rest(cluster.tracking_uri, admin(cluster))
    kids = trial_runs(rest, rest.experiment_id("cluster-plugged"))
    assert len(kids) == 4 and {r["info"]["status"] for r in kids} == {"FINISHED"}
    assert {(tags(r)["algo"], tags(r)["aux"]) for r in kids} == \
        {("td3", "none"), ("td3", "fsp3"), ("ddpg", "none"), ("ddpg", "fsp3")}
    assert all(tags(r)["auxrl.plugins"].startswith("labplug.kstep_forward sha256:") for r in kids)
    assert {tags(r)["auxrl.plugins"].split(", ")[1] for r in kids} == {"labplug.ddpg 1.1"}
    driver = str(init)
    workers = [line.split(" ", 1)[1] for line in imports.read_text().splitlines() if not line.endswith(driver)]
    assert workers, "no trial process imported the plugin"
    assert all("runtime_resources" in path and "py_modules_files" in path for path in workers), workers


def test_submit_to_a_tracking_server_that_does_not_answer_fails_fast_in_one_line(tmp_path):
    spec = tmp_path / "spec.yaml"
    spec.write_text("name: nowhere\ngrid: {env: [Pendulum-v1], algo: [td3], aux: [none], seed: [0]}\n"
                    f"train: {{steps: 300}}\nexecution: {{storage_path: {tmp_path / 'ray'}}}\n")
    done = subprocess.run([sys.executable, "-m", "commands", "submit", str(spec), "--tracking-uri",
                           f"http://127.0.0.1:{free_port()}", "--no-progress"],
                          capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert done.returncode == 2
    assert "cannot reach the tracking store http://127.0.0.1:" in done.stderr
    assert "Traceback" not in done.stderr
    assert not (tmp_path / "ray").exists()  # nothing started


def test_cluster_command_errors_are_one_line(tmp_path):
    done = subprocess.run([sys.executable, "-m", "commands", "cluster", "restart", "--root", str(tmp_path)],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "needs a SERVICE" in done.stderr and "Traceback" not in done.stderr


def test_local_cluster_script_reports_status(tmp_path):
    done = subprocess.run([str(ROOT / "scripts" / "local-cluster"), "status", "--root", str(tmp_path)],
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    assert [line.split() for line in done.stdout.splitlines()] == [[name, "stopped"] for name in SERVICES]
