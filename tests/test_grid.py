"""``auxrl submit`` end to end: a real local Ray (or a two-node Ray cluster) and a real MLflow store."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import mlflow
import pytest
import ray
import yaml
from mlflow.tracking import MlflowClient

from orchestrator.driver import submit
from orchestrator.rules.spec import load_spec
from workers.auxiliary import color
from workers.config import TrialConfig
from workers.metrics import Curve, baseline_reference, normalized_max_return, se80

ROOT = Path(__file__).resolve().parents[1]
NETS = "td3: {hidden: [32, 32]}\nsac: {hidden: [32, 32]}\nofenet: {units: 4}\n"


def spec_text(name: str, *, envs="[Pendulum-v1]", algos="[td3, sac]", aux="[none, fsp]", seeds="[0, 1]",
              steps=300, eval_every=150, extra="") -> str:
    return (f"name: {name}\ngrid: {{env: {envs}, algo: {algos}, aux: {aux}, seed: {seeds}}}\n"
            f"train: {{steps: {steps}, eval_every: {eval_every}, eval_episodes: 1, warmup_steps: 100, "
            f"pretrain_steps: 10, log_every: 50, batch_size: 64}}\n{NETS}{extra}")


def write_spec(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "spec.yaml"
    path.write_text(text + f"execution: {{storage_path: {tmp_path / 'ray'}, max_failures: 1}}\n")
    return path


def children(client: MlflowClient, experiment: str):
    exp = client.get_experiment_by_name(experiment)
    runs = client.search_runs([exp.experiment_id])
    parents = [r for r in runs if r.data.tags.get("auxrl.kind") == "grid"]
    kids = [r for r in runs if r.data.tags.get("auxrl.kind") == "trial"]
    return parents, kids


def steps_of(client, run, key="eval/return") -> list[int]:
    return sorted(m.step for m in client.get_metric_history(run.info.run_id, key))


def curve_of(client, run) -> Curve:
    history = sorted(client.get_metric_history(run.info.run_id, "eval/return"), key=lambda m: m.step)
    return Curve.of([m.step for m in history], [m.value for m in history])


def test_tiny_grid_end_to_end(tmp_path, local_ray):
    path = write_spec(tmp_path, spec_text("tiny", extra="resources: {cpu: 1}\n"))
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    result = submit(load_spec(path), path.read_text(), tracking_uri=uri, progress=False)
    assert (result.finished, result.failed, result.interrupted) == (8, 0, False)

    client = MlflowClient(tracking_uri=uri)
    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True,
                          check=True).stdout.strip()
    parents, kids = children(client, "tiny")
    assert len(parents) == 1 and len(kids) == 8
    parent = parents[0]
    assert parent.info.status == "FINISHED"
    assert {r.data.tags["mlflow.parentRunId"] for r in kids} == {parent.info.run_id}
    assert len({r.data.tags["auxrl.trial_key"] for r in kids}) == 8
    artifacts = {a.path for a in client.list_artifacts(parent.info.run_id)}
    assert {"spec.yaml", "summary.csv"} <= artifacts
    summary = Path(client.download_artifacts(parent.info.run_id, "summary.csv", str(tmp_path))).read_text()
    assert len(summary.strip().splitlines()) == 1 + 8

    for run in kids:
        assert run.info.status == "FINISHED"
        tags = run.data.tags
        assert run.info.run_name == f"{tags['aux']} s{tags['seed']} {tags['algo']} Pendulum-v1"
        assert steps_of(client, run) == [0, 150, 300]  # no missing or duplicated evaluation
        assert steps_of(client, run, "train/critic_loss") == [100, 150, 200, 250, 300]
        assert run.data.params["steps"] == "300"
        assert run.data.params.get("ofenet.units") == ("4" if tags["aux"] == "fsp" else None)
        assert run.data.params.get("ofenet.batch") == ("shared" if tags["aux"] == "fsp" else None)
        assert tags["auxrl.commit"] == head  # the code that submitted it (issue 24, item 4)
        # Its evidence: the curve as the metric history holds it, and the config `auxrl run --config` takes.
        curve = mlflow.artifacts.load_text(f"{run.info.artifact_uri}/curve.csv").splitlines()
        assert curve[0] == "step,eval/return,eval/episode_length"
        assert [float(r.split(",")[1]) for r in curve[1:]] == list(curve_of(client, run).values)
        config_text = mlflow.artifacts.load_text(f"{run.info.artifact_uri}/config.yaml")
        assert f"# source run: {run.info.run_id}\n" in config_text  # filled in once the run existed
        config = yaml.safe_load(config_text)
        assert TrialConfig(**config).key == tags["auxrl.trial_key"] and config["steps"] == 300
        assert tags["mlflow.runColor"] == color(tags["aux"])
    assert parent.data.tags["auxrl.commit"] == head

    # The report's "Machine and code": every run's CPU, ISA and precision (its trial's params) and commit.
    from dashboards.report import build, close
    from orchestrator.tracking.readback import load_experiment
    from workers.cpu import cpu_isa, cpu_model

    report = build(load_experiment("tiny", tracking_uri=uri), reps=20)
    assert [(m["CPU"], m["bf16 ISA"], m["code commit"].split()[0], m["runs"]) for m in report.machines] == \
        [(cpu_model(), cpu_isa(), head, 8)]
    assert report.machines[0]["precision"] in ("fp32", "bf16")
    close(report)

    # The experiment's task view and its task means, one of each per env x algo group (orchestrator.tracking.views).
    held = client.get_experiment_by_name("tiny").tags
    assert {k for k in held if k.startswith("mlflow.sharedViewState.")} == {
        f"mlflow.sharedViewState.auxrl-tasks-Pendulum-v1-{algo}{means}" for algo in ("sac", "td3")
        for means in ("", "-means")}

    scored_groups = 0
    for algo in ("td3", "sac"):
        group = [r for r in kids if r.data.tags["algo"] == algo]
        ref = baseline_reference([curve_of(client, r) for r in group if r.data.tags["aux"] == "none"])
        if ref.degenerate:  # the baseline never improved by 5% of |R0|: nothing to normalise by
            assert all("norm_max_return" not in r.data.metrics for r in group)
            assert "(degenerate): not scored" in summary
            continue
        scored_groups += 1
        for run in group:
            curve = curve_of(client, run)
            expected_norm = normalized_max_return(curve, ref)
            expected_se80 = se80(curve, ref, 300)
            assert run.data.metrics["norm_max_return"] == pytest.approx(expected_norm)
            if expected_se80 is None:
                assert run.data.tags["se80_reached"] == "false" and "se80" not in run.data.metrics
            else:
                assert run.data.tags["se80_reached"] == "true"
                assert run.data.metrics["se80"] == pytest.approx(expected_se80)
                # An SE80 of 0 says why where MLflow's table shows it (tracking.views), and only then.
                assert ("se80_note" in run.data.tags) == (expected_se80 == 0.0), run.data.tags.get("se80_note")
    assert scored_groups >= 1


def test_group_without_baseline_is_reported_not_guessed(tmp_path, local_ray):
    path = write_spec(tmp_path, spec_text("nobase", algos="[td3]", aux="[fsp]", seeds="[0]"))
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    result = submit(load_spec(path), path.read_text(), tracking_uri=uri, progress=False)
    assert result.finished == 1
    client = MlflowClient(tracking_uri=uri)
    parents, kids = children(client, "nobase")
    assert "norm_max_return" not in kids[0].data.metrics and "se80_reached" not in kids[0].data.tags
    summary = Path(client.download_artifacts(parents[0].info.run_id, "summary.csv", str(tmp_path))).read_text()
    assert "no baseline (aux: none) in this group" in summary


def test_failing_trial_is_recorded_failed_while_the_rest_of_the_grid_goes_on(tmp_path, local_ray):
    envs = "[Pendulum-v1, 'tests.envs.faulty:BlowsUp-v0']"
    path = write_spec(tmp_path, spec_text("faulty", envs=envs, algos="[td3]", aux="[none]", seeds="[0]"))
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    result = submit(load_spec(path), path.read_text(), tracking_uri=uri, progress=False)
    assert (result.finished, result.failed) == (1, 1)
    client = MlflowClient(tracking_uri=uri)
    parents, kids = children(client, "faulty")
    by_env = {r.data.tags["env"]: r for r in kids}
    assert by_env["Pendulum-v1"].info.status == "FINISHED"
    failed = by_env["tests.envs.faulty:BlowsUp-v0"]
    assert failed.info.status == "FAILED"
    assert "simulated physics blow-up" in failed.data.tags["failure_reason"]
    assert failed.data.tags["auxrl.retries"] == "1"  # retried once (max_failures: 1), then given up
    assert parents[0].data.tags["auxrl.failed_trials"] == "1"


def test_interrupted_grid_resumes_to_exactly_one_run_per_trial(tmp_path):
    # Two trials, one at a time: the interrupt comes once the first has finished, before the second has.
    text = spec_text("resumable", algos="[td3]", seeds="[0]", steps=600, eval_every=150)
    path = tmp_path / "spec.yaml"
    path.write_text(text + f"execution: {{storage_path: {tmp_path / 'ray'}, max_concurrent: 1}}\n")
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    env = {**os.environ, "MLFLOW_TRACKING_URI": uri, "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "commands", "submit", str(path), "--no-progress"]
    proc = subprocess.Popen(cmd, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    client = MlflowClient(tracking_uri=uri)
    deadline = time.time() + 300
    while time.time() < deadline:  # interrupt once the first trial has finished
        exp = client.get_experiment_by_name("resumable") if (tmp_path / "mlflow.db").exists() else None
        runs = client.search_runs([exp.experiment_id]) if exp else []
        if any(r.data.tags.get("auxrl.kind") == "trial" and r.info.status == "FINISHED" for r in runs):
            break
        time.sleep(1)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "--resume" in err

    # The grid's trials are recorded in `uri`: a store that holds none of them is refused, not half-filled.
    elsewhere = f"sqlite:///{tmp_path}/elsewhere.db"
    moved = subprocess.run([*cmd, "--resume", "--tracking-uri", elsewhere], cwd=tmp_path, env=env,
                           capture_output=True, text=True, timeout=600)
    assert moved.returncode == 2, moved.stderr[-3000:]
    assert "holds no parent run of grid 'resumable'" in moved.stderr.strip().splitlines()[-1]
    assert "Traceback" not in moved.stderr

    again = subprocess.run([*cmd, "--resume"], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr
    assert "(finished earlier)" not in again.stdout

    # Once finished, --resume (what a second scripts/quickstart does) runs nothing and says so.
    done = subprocess.run([*cmd, "--resume"], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    assert "grid resumable (finished earlier): 2 trials finished, 0 failed" in done.stdout
    assert "auxrl report resumable" in done.stdout
    parents, kids = children(client, "resumable")
    assert len(parents) == 1
    assert sorted(r.data.tags["auxrl.trial_key"] for r in kids) == sorted(
        f"Pendulum-v1/td3/{aux}/seed0/her0" for aux in ("none", "fsp"))
    for run in kids:
        assert run.info.status == "FINISHED"
        assert steps_of(client, run) == [0, 150, 300, 450, 600]


def test_lost_node_trial_finishes_from_its_checkpoint(tmp_path):
    from ray.cluster_utils import Cluster

    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 0})
    worker = cluster.add_node(num_cpus=1)
    ray.init(address=cluster.address, runtime_env={"env_vars": {"PYTHONPATH": str(ROOT)}})
    try:
        text = spec_text("nodeloss", algos="[td3]", aux="[none]", seeds="[0]", steps=1200, eval_every=100)
        path = write_spec(tmp_path, text.replace("max_failures: 1", "max_failures: 3"))
        uri = f"sqlite:///{tmp_path}/mlflow.db"
        outcome = {}
        thread = threading.Thread(target=lambda: outcome.update(
            result=submit(load_spec(path), path.read_text(), tracking_uri=uri, progress=False)))
        thread.start()
        client = MlflowClient(tracking_uri=uri)
        deadline = time.time() + 300
        while time.time() < deadline:  # wait until the trial is part-way through
            exp = client.get_experiment_by_name("nodeloss") if (tmp_path / "mlflow.db").exists() else None
            kids = [r for r in client.search_runs([exp.experiment_id]) if r.data.tags.get("auxrl.kind") == "trial"] \
                if exp else []
            if kids and kids[0].data.metrics and max(steps_of(client, kids[0]) or [0]) >= 300:
                break
            time.sleep(0.5)
        cluster.remove_node(worker)
        cluster.add_node(num_cpus=1)
        thread.join(timeout=600)
        assert outcome["result"].finished == 1
        _, kids = children(client, "nodeloss")
        run = kids[0]
        assert run.info.status == "FINISHED"
        assert int(run.data.tags["auxrl.retries"]) >= 1
        assert steps_of(client, run) == list(range(0, 1201, 100))  # none missing, none twice
    finally:
        ray.shutdown()
        cluster.shutdown()
