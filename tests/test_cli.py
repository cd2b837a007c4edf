"""``auxrl run`` end to end against a real MLflow store (SQLite under tmp_path)."""

import argparse
import subprocess
import sys

import pytest
import yaml
from mlflow.tracking import MlflowClient

from commands import main as cli
from orchestrator.tracking.store import flatten
from orchestrator.tracking.uri import resolve_tracking_uri

SMALL = ["--env", "Pendulum-v1", "--algo", "sac", "--aux", "fsdp", "--seed", "3", "--steps", "300",
         "--eval-every", "150", "--eval-episodes", "1", "--warmup-steps", "100", "--pretrain-steps", "10",
         "--log-every", "100", "--layers", "2", "--units", "4", "--no-progress"]


def auxrl(*args, cwd, env=None):
    return subprocess.run([sys.executable, "-m", "commands", *args], cwd=cwd, capture_output=True,
                          text=True, env=env, timeout=600)


def only_run(uri, experiment="auxrl"):
    client = MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name(experiment)
    runs = client.search_runs([exp.experiment_id])
    assert len(runs) == 1
    return client, runs[0]


def test_run_records_one_mlflow_run_with_tags_params_and_metric_histories(tmp_path):
    uri = f"sqlite:///{tmp_path}/store.db"
    result = auxrl("run", *SMALL, "--tracking-uri", uri, "--experiment", "cli-test", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert "fsdp s3 sac Pendulum-v1" in result.stdout
    client, run = only_run(uri, "cli-test")
    assert run.info.run_name == "fsdp s3 sac Pendulum-v1"
    assert run.info.status == "FINISHED"
    for key, value in {"env": "Pendulum-v1", "algo": "sac", "aux": "fsdp", "seed": "3", "her": "false"}.items():
        assert run.data.tags[key] == value
        assert run.data.params[key] in (value, value.capitalize())
    params = run.data.params
    assert params["ofenet.layers"] == "2" and params["ofenet.units"] == "4"
    assert params["sac.tau"] == "0.005" and params["warmup_steps"] == "100"
    assert "td3.tau" not in params  # only the agent that ran
    history = client.get_metric_history(run.info.run_id, "eval/return")
    assert sorted(m.step for m in history) == [0, 150, 300]
    assert [m.step for m in client.get_metric_history(run.info.run_id, "aux/loss")] == [100, 200, 300]
    for key in ("train/critic_loss", "train/alpha", "time/steps_per_sec", "aux/pretrain_loss"):
        assert client.get_metric_history(run.info.run_id, key), key


def test_default_store_is_mlflow_db_in_the_working_directory_and_env_var_overrides_it(tmp_path):
    import os

    env = {k: v for k, v in os.environ.items() if k != "MLFLOW_TRACKING_URI"}
    assert auxrl("run", *SMALL, "--steps", "150", cwd=tmp_path, env=env).returncode == 0
    assert (tmp_path / "mlflow.db").exists()
    only_run(f"sqlite:///{tmp_path}/mlflow.db")

    other = tmp_path / "other.db"
    env["MLFLOW_TRACKING_URI"] = f"sqlite:///{other}"
    assert auxrl("run", *SMALL, "--steps", "150", cwd=tmp_path, env=env).returncode == 0
    only_run(f"sqlite:///{other}")


def test_metrics_are_sent_in_batches_not_one_request_per_key(tmp_path, monkeypatch):
    calls = {"log_batch": 0, "log_metric": 0}
    real_batch = MlflowClient.log_batch

    def counting_batch(self, *args, **kwargs):
        calls["log_batch"] += 1
        return real_batch(self, *args, **kwargs)

    monkeypatch.setattr(MlflowClient, "log_batch", counting_batch)
    monkeypatch.setattr(MlflowClient, "log_metric", lambda *a, **k: calls.__setitem__("log_metric", 1))
    uri = f"sqlite:///{tmp_path}/store.db"
    assert cli.main(["run", *SMALL, "--log-every", "50", "--tracking-uri", uri]) == 0
    client, run = only_run(uri)
    n_metrics = sum(len(client.get_metric_history(run.info.run_id, k)) for k in run.data.metrics)
    assert calls["log_metric"] == 0
    assert n_metrics > 30 and calls["log_batch"] < n_metrics / 3


def test_failed_trial_ends_failed_with_its_reason(tmp_path, monkeypatch):
    from workers.trial import Trial

    def explode(self, step, metrics):
        raise FloatingPointError("critic diverged")

    real_run = Trial.run
    monkeypatch.setattr(Trial, "run", lambda self, sink, **kw: real_run(self, lambda s, m: explode(self, s, m), **kw))
    uri = f"sqlite:///{tmp_path}/store.db"
    assert cli.main(["run", *SMALL, "--tracking-uri", uri]) == 1
    _, run = only_run(uri)
    assert run.info.status == "FAILED"
    assert run.data.tags["failure_reason"] == "FloatingPointError: critic diverged"


def test_checkpoint_and_resume_from_the_command_line(tmp_path):
    uri = f"sqlite:///{tmp_path}/store.db"
    ckpt = tmp_path / "ckpt"
    assert auxrl("run", *SMALL, "--tracking-uri", uri, "--checkpoint-dir", str(ckpt), cwd=tmp_path).returncode == 0
    assert (ckpt / "checkpoint.pt").exists()
    again = auxrl("run", *SMALL, "--steps", "450", "--tracking-uri", uri, "--checkpoint-dir", str(ckpt),
                  "--resume", cwd=tmp_path)
    assert again.returncode == 0, again.stderr
    assert "resumed" in again.stderr


def artifact(client, run, path):
    import mlflow

    return mlflow.artifacts.load_text(f"{run.info.artifact_uri}/{path}")


def test_a_run_holds_its_curve_and_the_config_that_reproduces_it_with_auxrl_run_config(tmp_path):
    """Each trial's evidence is on its run: curve.csv (every evaluation metric per evaluated step, as the run's
    metric history holds it) and config.yaml, which `auxrl run --config` turns into the same trial and curve."""
    uri = f"sqlite:///{tmp_path}/store.db"
    assert auxrl("run", *SMALL, "--tracking-uri", uri, "--experiment", "first", cwd=tmp_path).returncode == 0
    client, run = only_run(uri, "first")
    lines = artifact(client, run, "curve.csv").splitlines()
    assert lines[0] == "step,eval/return,eval/episode_length"
    history = sorted((m.step, m.value) for m in client.get_metric_history(run.info.run_id, "eval/return"))
    assert [(int(r.split(",")[0]), float(r.split(",")[1])) for r in lines[1:]] == history
    config = tmp_path / "config.yaml"
    config.write_text(artifact(client, run, "config.yaml"))
    text = config.read_text()
    assert text.startswith("# trial Pendulum-v1/sac/fsdp/seed3/her0: auxrl run --config")
    assert f"# source run: {run.info.run_id}\n" in text
    recorded = yaml.safe_load(text)  # resolved values, only the blocks the trial uses
    assert (recorded["warmup_steps"], recorded["ofenet"]["layers"], recorded["score"]) == (100, 2, "return")
    assert "td3" not in recorded and "her_config" not in recorded and "device" not in recorded
    again = auxrl("run", "--config", str(config), "--no-progress", "--tracking-uri", uri, "--experiment", "again",
                  cwd=tmp_path)
    assert again.returncode == 0, again.stderr
    _, rerun = only_run(uri, "again")
    assert rerun.data.params == run.data.params
    assert rerun.data.tags["reproduced_from"] == run.info.run_id
    assert sorted((m.step, m.value) for m in client.get_metric_history(rerun.info.run_id, "eval/return")) == history
    longer = auxrl("run", "--config", str(config), "--steps", "450", "--no-progress", "--tracking-uri", uri,
                   "--experiment", "longer", cwd=tmp_path)  # a flag given beside the file wins
    assert longer.returncode == 0, longer.stderr
    assert only_run(uri, "longer")[1].data.params["steps"] == "450"


@pytest.mark.parametrize(("text", "message"), [
    ("env: Pendulum-v1\nalgo: td3\n", "the following arguments are required: --aux, --seed, --steps"),
    ("env: Pendulum-v1\nalgo: td3\naux: fsp\nseed: 0\nsteps: 300\nwidth: 3\n", "unknown field 'width'"),
    ("env: Pendulum-v1\nalgo: td3\naux: fsp\nseed: 0\nsteps: -1\n", "--config"),
    ("- env\n", "a trial config is a YAML mapping"),
])
def test_a_bad_config_file_is_one_line(tmp_path, text, message):
    (tmp_path / "c.yaml").write_text(text)
    result = auxrl("run", "--config", str(tmp_path / "c.yaml"), cwd=tmp_path)
    assert result.returncode == 2 and message in result.stderr and "Traceback" not in result.stderr
    assert not (tmp_path / "mlflow.db").exists()


@pytest.mark.parametrize(("args", "message"), [
    (["--aux", "sr"], "aux: auxiliary task 'sr' is refused"),
    (["--aux", "inv"], "critic's gradient"),
    (["--aux", "foo"], "unknown auxiliary task"),
    (["--env", "NoSuchEnv-v0"], "unknown environment 'NoSuchEnv-v0'"),
    (["--env", "CartPole-v1"], "continuous (Box)"),
    (["--steps", "0"], "--steps: expected a positive integer"),
    (["--seed", "x"], "--seed: expected a non-negative integer"),
    (["--algo", "ppo"], "invalid choice"),
    (["--device", "tpu"], "device must be auto, cpu, cuda or cuda:N"),
    (["--resume"], "--resume needs --checkpoint-dir"),
    (["--resume", "--checkpoint-dir", "nowhere"], "no checkpoint at nowhere"),
])
def test_bad_input_exits_nonzero_with_one_line_and_no_traceback(tmp_path, args, message):
    result = auxrl("run", *SMALL, *args, cwd=tmp_path)
    assert result.returncode == 2
    assert message in result.stderr
    assert "Traceback" not in result.stderr
    assert not (tmp_path / "mlflow.db").exists()  # nothing was recorded


def test_help_is_complete(tmp_path):
    top = auxrl("--help", cwd=tmp_path).stdout
    assert "run" in top and "envs" in top
    text = auxrl("run", "--help", cwd=tmp_path).stdout
    for flag in ("--env", "--algo", "--aux", "--seed", "--steps", "--eval-every", "--eval-episodes", "--warmup-steps",
                 "--layers", "--units", "--tracking-uri", "--experiment", "--device", "--threads",
                 "--checkpoint-dir", "--resume"):
        assert flag in text, flag


def test_every_subcommand_help_shows_each_default_once_and_no_none(capsys):
    import re

    parser = cli.build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    assert set(sub.choices) >= {"run", "submit", "report", "tune", "cluster", "ui", "status", "envs"}
    for name, subparser in sub.choices.items():
        text = subparser.format_help()
        assert "(default: None)" not in text, name
        # One option's help (up to the next option) never states its default twice.
        for option in re.split(r"\n  (?=-)", text):
            assert option.count("(default") <= 1, (name, option)
    run_help = sub.choices["run"].format_help()
    # required (here or in --config): no default
    assert "--steps STEPS         total environment steps, warm-up included (required\n" in run_help
    assert "(default: 1,000 Pendulum, else 10,000)" not in run_help


def test_envs_lists_the_paper_envs_then_usable_ids_by_family(capsys):
    assert cli.main(["envs"]) == 0
    out = capsys.readouterr().out
    assert "HalfCheetah-v5       HalfCheetah-v2       8 x 30" in out
    assert "FetchSlideDense-v4   FetchSlideDense-v1   8 x 30     10000  all        success_any" in out
    assert "\n  mujoco:\n" in out and "Walker2d-v5" in out
    usable = out.split("Refused:")[0]
    assert "CartPole-v1" not in usable and "discrete actions" in out.split("Refused:")[1]
    assert max(len(line) for line in out.splitlines()) <= 100


def test_an_unreachable_tracking_server_is_one_line_within_5_seconds(tmp_path):
    import socket
    import time

    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    # The process's own start, measured beside it (imports: ~3 s on an idle 2-core VM, far more on a loaded
    # one): the refusal may take that plus at most 5 s of waiting, never MLflow's minutes of retries.
    start = time.monotonic()
    subprocess.run([sys.executable, "-c", "import commands.run, orchestrator.tracking.store, workers.trial, mlflow"],
                   cwd=tmp_path, check=True)
    own_start = time.monotonic() - start
    start = time.monotonic()
    result = auxrl("run", *SMALL, "--tracking-uri", f"http://127.0.0.1:{port}", cwd=tmp_path)
    elapsed = time.monotonic() - start
    assert result.returncode == 2 and "Traceback" not in result.stderr
    line = result.stderr.strip().splitlines()[-1]
    assert f"cannot reach the tracking store http://127.0.0.1:{port}: connection refused" in line
    assert "auxrl cluster up" in line and "--tracking-uri" in line
    assert elapsed < 1.5 * own_start + 5, (elapsed, own_start)


def test_tracking_helpers():
    assert flatten({"a": 1, "b": {"c": 2, "d": {"e": "x"}}}) == {"a": "1", "b.c": "2", "b.d.e": "x"}
    assert resolve_tracking_uri("sqlite:///rel.db").startswith("sqlite:////")
    assert resolve_tracking_uri("http://127.0.0.1:5000") == "http://127.0.0.1:5000"
