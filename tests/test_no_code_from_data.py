"""No code runs from data: a store written by someone else names a plugin and an env module of its own (each a
real module in the working directory that leaves a mark when imported). ``auxrl status``, ``auxrl report``, the
dry run's pace, ``auxrl export``, ``auxrl import`` and ``report --curves`` of the export read it, and none of
them imports either module; the report says which plugin it did not import. Only a plugin the user names
(``--plugin``) is imported. A plugin given as a file name is refused before anything runs."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from tests.test_report import BASE, log_run, new_grid

SPEC = """name: strangers
plugins: [evilplug]
grid: {env: [Pendulum-v1], algo: [td3], aux: [none, fsp], seed: [0, 1]}
train: {steps: 1000, eval_every: 100}
"""
MARK = "import pathlib, os; pathlib.Path(os.environ['AUXRL_TEST_MARKS'], {name!r}).write_text('imported')\n"


def auxrl(*args, cwd, env):
    return subprocess.run([sys.executable, "-m", "commands", *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=300)


@pytest.fixture
def strangers(tmp_path):
    """A store whose grid names plugin ``evilplug`` (spec and runs' tags) and one run of env ``evilenv:Evil-v0``,
    both modules present in the working directory, each marking a file when imported."""
    marks = tmp_path / "marks"
    marks.mkdir()
    (tmp_path / "evilplug.py").write_text(MARK.format(name="evilplug") + "from workers.auxiliary import AuxTask, "
                                          "register_task\nregister_task(AuxTask('evil', 'a mark', width=lambda d: 1, "
                                          "target=lambda b, d: b.rew[:, None]))\n")
    (tmp_path / "evilenv.py").write_text(MARK.format(name="evilenv"))
    uri, client, exp_id, parent = new_grid(tmp_path, "strangers", SPEC)
    client.set_tag(parent, "auxrl.spec_digest", "feedbeef")
    plugin_tag = {"auxrl.plugins": "evilplug sha256:0123456789ab"}
    for seed in (0, 1):
        log_run(client, exp_id, parent, "Pendulum-v1", "none", seed, BASE, tags=plugin_tag)
        log_run(client, exp_id, parent, "Pendulum-v1", "fsp", seed, 2 * BASE, tags=plugin_tag)
    log_run(client, exp_id, None, "evilenv:Evil-v0", "none", 0, BASE,
            tags={"auxrl.plugins": "evilplug sha256:0123456789ab", "mlflow.parentRunId": parent})
    run = client.search_runs([exp_id], "tags.env = 'evilenv:Evil-v0'")[0]
    client.log_metric(run.info.run_id, "time/steps_per_sec", 50.0)
    client.log_param(run.info.run_id, "cpu_model", "AMD EPYC")
    env = {**os.environ, "AUXRL_TEST_MARKS": str(marks), "MLFLOW_TRACKING_URI": uri}
    return tmp_path, uri, env, marks


def test_reading_a_strangers_store_imports_nothing_it_names(strangers):
    work, _uri, env, marks = strangers
    status = auxrl("status", "strangers", cwd=work, env=env)
    assert status.returncode == 0 and "Traceback" not in status.stderr, status.stderr
    report = auxrl("report", "strangers", "--out", str(work / "report"), "--no-attach", cwd=work, env=env)
    assert report.returncode == 0, report.stderr
    assert "plugin 'evilplug', which auxrl does not import from a store" in report.stdout, report.stdout
    spec = work / "mine.yaml"
    spec.write_text("name: mine\ngrid: {env: [Pendulum-v1], algo: [td3], aux: [none], seed: [0]}\n"
                    "train: {steps: 1000}\n")
    dry = auxrl("submit", str(spec), "--dry-run", cwd=work, env=env)  # reads the store's paces
    assert dry.returncode == 0, dry.stderr
    exported = auxrl("export", "strangers", "--to", str(work / "export"), cwd=work, env=env)
    assert exported.returncode == 0, exported.stderr
    other = {**env, "MLFLOW_TRACKING_URI": f"sqlite:///{work / 'other.db'}"}
    imported = auxrl("import", str(work / "export"), cwd=work, env=other)
    assert imported.returncode == 0, imported.stderr
    curves = auxrl("report", "strangers", "--curves", str(work / "export"), "--out", str(work / "r2"), cwd=work,
                   env=other)
    assert curves.returncode == 0, curves.stderr
    assert sorted(p.name for p in marks.iterdir()) == []  # neither module ran
    # The user trusts the plugin by naming it: then, and only then, it is imported.
    trusted = auxrl("status", "strangers", "--plugin", "evilplug", cwd=work, env=env)
    assert trusted.returncode == 0, trusted.stderr
    assert sorted(p.name for p in marks.iterdir()) == ["evilplug"]


def test_a_plugin_given_as_a_file_name_is_refused_before_it_runs(strangers):
    work, _uri, env, marks = strangers
    spec = work / "mine.yaml"
    spec.write_text("name: mine\nplugins: [evilplug.py]\ngrid: {env: [Pendulum-v1], algo: [td3], aux: [none], "
                    "seed: [0]}\ntrain: {steps: 1000}\n")
    for args in (["submit", str(spec), "--dry-run"], ["submit", "mine.yaml", "--dry-run", "--plugin", "evilenv.py"]):
        done = auxrl(*args, cwd=work, env=env)
        assert done.returncode == 2 and "a file name; give the module's name" in done.stderr, done.stderr
        assert "Traceback" not in done.stderr
    assert sorted(p.name for p in marks.iterdir()) == []
