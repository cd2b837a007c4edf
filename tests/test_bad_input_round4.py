"""Bad input, round 4 (issue 35): spec text a user actually writes (UTF-16 from PowerShell, tabs, misspelt
keys, YAML booleans), every number through one rule (workers/strict.py: finite, never a boolean, widths
positive) in a spec, a flag and a trial's config.yaml, a wrong flag in one line, and ``auxrl run``'s memory
check before it allocates. Each is refused in one line naming the field, before anything starts."""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from commands import main as cli

AXES = "grid: {env: [Pendulum-v1], algo: [td3, sac], aux: [fsp], seed: [0]}\n"
TRAIN = "train: {steps: 2000, eval_every: 1000}\n"
SPEC = "name: r4\n" + AXES + TRAIN

SPECS = {
    "UTF-16 with a byte-order mark (PowerShell's >)": (SPEC.encode("utf-16"), "UTF-16 text (what PowerShell's `>`"),
    "UTF-16 without one": (SPEC.encode("utf-16-le"), "save it as UTF-8"),
    "a tab indents a line": ("name: r4\n" + AXES + "train:\n\tsteps: 2000\n",
                             "line 4 is indented with a tab; YAML indents with spaces only"),
    "a misspelt key": ("name: r4\n" + AXES + "train: {steps: 2000, eval_evry: 1000}\n",
                       "train.eval_evry (line 3): unknown key; did you mean 'eval_every'? (valid keys here: steps, "
                       "eval_every,"),
    "a misspelt block": (SPEC + "ofenet: {unit: 5}\n", "ofenet.unit (line 4): unknown key; did you mean 'units'?"),
    "a misspelt top-level key": (SPEC + "resorces: {cpu: 1}\n", "did you mean 'resources'?"),
    "steps: true": ("name: r4\n" + AXES + "train: {steps: true}\n", "train.steps (line 3): a boolean is not a number"),
    "eval_every: yes": ("name: r4\n" + AXES + "train: {steps: 2000, eval_every: yes}\n", "a boolean is not a number"),
    "td3.hidden: [256, 0]": (SPEC + "td3: {hidden: [256, 0]}\n",
                             "td3.hidden[1] (line 4): Input should be greater than 0"),
    "sac.hidden: [true]": (SPEC + "sac: {hidden: [true]}\n", "sac.hidden (line 4): a boolean is not a number"),
    "a NaN learning rate": (SPEC + "td3: {lr: .nan}\n", "td3.lr (line 4): Input should be a finite number"),
    "an infinite log-std bound": (SPEC + "sac: {log_std_max: .inf}\n", "sac.log_std_max (line 4): Input should be a "
                                                                         "finite number"),
    "log-std bounds the wrong way round": (SPEC + "sac: {log_std_min: 3, log_std_max: 1}\n",
                                           "log_std_min (3.0) must be below log_std_max (1.0)"),
    "an infinite initial temperature": (SPEC + "sac: {init_alpha: 1.0e+308}\n", "sac.init_alpha (line 4): Input should "
                                                                                  "be less than or equal to 1000"),
    "resources.cpu: .inf": (SPEC + "resources: {cpu: .inf}\n", "resources.cpu (line 4): Input should be a finite"),
    "resources.memory: .nan": (SPEC + "resources: {memory: .nan}\n", "resources.memory (line 4): Input should be a "
                                                                       "finite"),
    "OFENet's bn_momentum: .nan": (SPEC + "ofenet: {bn_momentum: .nan}\n", "ofenet.bn_momentum (line 4)"),
    "a NaN in an override": (SPEC + "overrides: {Pendulum-v1: {sac: {tau: .nan}}}\n",
                             "overrides.Pendulum-v1.sac.tau (line 4): Input should be a finite number"),
    "a NaN in a tuning range": (SPEC + "tune: {space: {ofenet.units: {low: .nan, high: 64}}}\n", "tune.space"),
}


@pytest.mark.parametrize("case", list(SPECS))
def test_spec_text_and_numbers_are_refused_in_one_line_naming_the_field(case, tmp_path, monkeypatch, capsys):
    content, expected = SPECS[case]
    path = tmp_path / "spec.yaml"
    path.write_bytes(content if isinstance(content, bytes) else content.encode())
    monkeypatch.chdir(tmp_path)
    start = time.perf_counter()
    code = cli.main(["submit", str(path), "--dry-run"])
    err = capsys.readouterr().err
    assert code == 2, err
    assert expected in err, err
    assert "Traceback" not in err and "OverflowError" not in err
    assert time.perf_counter() - start < 30
    assert sorted(p.name for p in tmp_path.iterdir()) == ["spec.yaml"], "something was written"


def test_a_utf8_file_with_a_byte_order_mark_is_read(tmp_path, capsys):
    path = tmp_path / "spec.yaml"
    path.write_bytes(b"\xef\xbb\xbf" + SPEC.encode())  # Notepad's UTF-8
    assert cli.main(["submit", str(path), "--dry-run"]) == 0, capsys.readouterr().err


FLAGS = {
    "--td3-lr nan": (["--td3-lr", "nan"], "td3.lr: Input should be a finite number"),
    "--sac-init-alpha inf": (["--algo", "sac", "--sac-init-alpha", "inf"], "sac.init_alpha: Input should be a finite"),
    "--sac-log-std-min -inf": (["--algo", "sac", "--sac-log-std-min=-inf"], "sac.log_std_min"),
    "--ofenet-lr nan": (["--ofenet-lr", "nan"], "ofenet.lr: Input should be a finite number"),
    "--steps abc": (["--steps", "abc"], "argument --steps: expected a positive integer, got 'abc' (see `auxrl run "
                                        "--help`)"),
    "--precision fp64": (["--precision", "fp64"], "(see `auxrl run --help`)"),
    "a buffer larger than the machine": (["--steps", "2000000000", "--buffer-size", "2000000000"],
                                         "of RAM (its replay buffer of 2,000,000,000 transitions and its networks) and "
                                         "this machine has"),
}


@pytest.mark.parametrize("case", list(FLAGS))
def test_a_wrong_flag_of_auxrl_run_is_one_line_before_anything_is_allocated(case, tmp_path, capsys):
    extra, expected = FLAGS[case]
    args = ["run", "--env", "Pendulum-v1", "--algo", "td3", "--aux", "fsp", "--seed", "0", "--steps", "500",
            "--tracking-uri", f"sqlite:///{tmp_path}/mlflow.db"]
    for flag in ("--algo", "--steps"):  # a case's own value of a flag wins
        if flag in extra and flag in args:
            i = args.index(flag)
            del args[i:i + 2]
    try:
        code = cli.main([*args, *extra])
    except SystemExit as exit:  # argparse's own refusals end the process, as they do for the console script
        code = exit.code
    err = capsys.readouterr().err
    assert code == 2, err
    assert expected in err, err
    lines = [line for line in err.splitlines() if not line.startswith("auxrl run: warning:")]
    assert len(lines) == 1, err  # one line, no usage dump
    assert not (tmp_path / "mlflow.db").exists(), "a store was created"


def test_a_config_yaml_with_a_nan_is_refused_like_the_flag(tmp_path, capsys):
    config = tmp_path / "config.yaml"
    config.write_text("env: Pendulum-v1\nalgo: td3\naux: fsp\nseed: 0\nsteps: 500\ntd3: {tau: .nan}\n")
    code = cli.main(["run", "--config", str(config), "--tracking-uri", f"sqlite:///{tmp_path}/mlflow.db"])
    err = capsys.readouterr().err
    assert code == 2 and "td3.tau: Input should be a finite number" in err, err


@pytest.mark.parametrize("name", ["../escape", "/Shared/x", "..", "a/../../b"])
def test_an_experiment_named_like_a_path_is_reported_inside_reports(name, tmp_path, monkeypatch, capsys):
    from mlflow.tracking import MlflowClient

    from tests.test_one_result import _synthetic

    uri = f"sqlite:///{tmp_path}/mlflow.db"
    _synthetic(MlflowClient(tracking_uri=uri), name, "d1", 1.5)
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    before = set(tmp_path.iterdir())
    assert cli.main(["report", name, "--tracking-uri", uri, "--no-attach"]) == 0, capsys.readouterr().err
    assert set(tmp_path.iterdir()) == before  # nothing beside the work folder
    (written,) = (work / "reports").iterdir()
    assert (written / "index.html").is_file() and written.name not in (".", "..")


@contextlib.contextmanager
def small_disk(path: Path, size: str) -> Iterator[Path]:
    """A tmpfs of ``size`` mounted at ``path`` (a disk that fills, or one to remount read-only), unmounted
    after; the test is skipped where mounting needs a root this process is not."""
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("a small disk needs root to mount a tmpfs here (root also ignores file modes)")
    path.mkdir(exist_ok=True)
    if subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)]).returncode != 0:
        pytest.skip("cannot mount a tmpfs here")
    try:
        yield path
    finally:
        subprocess.run(["umount", "--lazy", str(path)])  # lazy: a store or file this process still holds open


SMALL = "name: st\ngrid: {env: [Pendulum-v1], algo: [td3], aux: [none], seed: [0]}\n" \
        "train: {steps: 300, eval_every: 150, warmup_steps: 100, eval_episodes: 1}\n"


def _submit_refused(tmp_path, capsys, uri: str) -> str:
    (tmp_path / "spec.yaml").write_text(SMALL)
    start = time.perf_counter()
    code = cli.main(["submit", str(tmp_path / "spec.yaml"), "--tracking-uri", uri, "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2, err
    assert time.perf_counter() - start < 30
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert not (tmp_path / "ray_results").exists(), "Ray started"
    return err


def test_a_corrupt_store_is_named_in_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "garbage.db").write_bytes(bytes(range(256)) * 20)
    assert "is not a SQLite database (corrupt" in _submit_refused(tmp_path, capsys, "sqlite:///garbage.db")
    (tmp_path / "torn.db").write_bytes(b"SQLite format 3\x00" + b"\x01" * 5000)  # a header and nothing else
    assert "is corrupt" in _submit_refused(tmp_path, capsys, "sqlite:///torn.db")


def test_a_store_locked_by_another_writer_is_named_in_one_line(tmp_path, capsys, monkeypatch):
    import sqlite3

    monkeypatch.chdir(tmp_path)
    holder = sqlite3.connect(tmp_path / "locked.db", isolation_level=None)
    holder.execute("CREATE TABLE t (x)")
    holder.execute("BEGIN EXCLUSIVE")  # what a long write of another process holds
    try:
        assert "locked by another writer for 5 s" in _submit_refused(tmp_path, capsys, "sqlite:///locked.db")
    finally:
        holder.execute("ROLLBACK")
        holder.close()


def test_a_store_on_a_read_only_filesystem_or_without_its_folder_is_named_in_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert "no folder" in _submit_refused(tmp_path, capsys, f"sqlite:///{tmp_path}/missing/mlflow.db")
    with small_disk(tmp_path / "ro", "8m") as ro:
        (ro / "mlflow.db").write_bytes(b"")
        subprocess.run(["mount", "-o", "remount,ro", str(ro)], check=True)
        assert "is on a read-only filesystem" in _submit_refused(tmp_path, capsys, f"sqlite:///{ro}/mlflow.db")


def test_a_report_with_nothing_to_draw_says_so_in_one_line(tmp_path, capsys, monkeypatch):
    from mlflow.tracking import MlflowClient

    uri = f"sqlite:///{tmp_path}/mlflow.db"
    client = MlflowClient(tracking_uri=uri)
    exp = client.create_experiment("empty")
    run = client.create_run(exp, tags={"auxrl.kind": "trial", "env": "Pendulum-v1", "algo": "td3", "aux": "none",
                                       "seed": "0", "her": "false"})
    client.set_terminated(run.info.run_id, "FAILED")
    monkeypatch.chdir(tmp_path)
    assert cli.main(["report", "empty", "--tracking-uri", uri, "--no-attach"]) == 2
    err = capsys.readouterr().err
    assert "nothing in 'empty' can be drawn or scored: none of its 1 runs (1 failed)" in err, err
    assert not (tmp_path / "reports").exists()


@pytest.mark.parametrize("flags, expected", [
    (["--port", "99999"], "--port 99999: a port is 1 to 65535"),
    (["--host", "999.1.1.1"], "not a name or address this machine resolves"),
    (["--host", "10.255.255.254"], "not an address of this machine"),
    ("taken", "taken on 127.0.0.1 (another server listens there)"),
])
def test_auxrl_ui_on_an_address_it_cannot_listen_on_says_so_at_once_and_starts_nothing(flags, expected, tmp_path,
                                                                                     capsys):
    import socket

    listener = None
    if flags == "taken":
        listener = socket.socket()
        listener.bind(("127.0.0.1", 0))
        listener.listen()
        flags = ["--port", str(listener.getsockname()[1])]
    before = set(_mlflow_processes())
    try:
        start = time.perf_counter()
        assert cli.main(["ui", "--tracking-uri", f"sqlite:///{tmp_path}/mlflow.db", *flags]) == 2
        assert time.perf_counter() - start < 5
    finally:
        if listener:
            listener.close()
    err = capsys.readouterr().err
    assert expected in err and len(err.strip().splitlines()) == 1, err
    started = set(_mlflow_processes()) - before
    assert not started, started


def _mlflow_processes() -> list[int]:
    """Pids of the processes whose command line names mlflow (from /proc)."""
    from pathlib import Path

    pids = []
    for entry in Path("/proc").iterdir():
        try:
            if entry.name.isdigit() and b"mlflow" in (entry / "cmdline").read_bytes():
                pids.append(int(entry.name))
        except OSError:  # it ended meanwhile
            continue
    return pids


def test_a_store_on_a_disk_that_fills_ends_auxrl_run_with_a_failure_naming_it(tmp_path, capsys):
    """The worst kind of loss is one that looks like success: exit 0 and a result line while the run's points
    were not all recorded. A 2.5 MB tmpfs holds the store's tables (1 MB), its write-ahead log (1 MB) and a few
    hundred points, not the run's 7,000 (3 MB of store)."""
    with small_disk(tmp_path / "disk", "2500k") as disk:
        code = cli.main(["run", "--env", "Pendulum-v1", "--algo", "td3", "--aux", "fsp", "--seed", "0", "--steps",
                         "1500", "--warmup-steps", "200", "--eval-every", "300", "--eval-episodes", "1", "--log-every",
                         "1", "--no-progress", "--tracking-uri", f"sqlite:///{disk}/mlflow.db"])
    err = capsys.readouterr().err
    assert code == 1, err
    assert "its record is incomplete" in err and "database or disk is full" in err, err
    assert "Traceback" not in err


@pytest.mark.parametrize("body, raised", [("raise RuntimeError('this module is broken')", "RuntimeError: this module "
                                                                                         "is broken"),
                                          ("import sys\nsys.exit(3)", "SystemExit: 3"),
                                          ("x = {}['missing']", "KeyError: 'missing'")])
def test_an_env_module_that_raises_on_import_is_one_line_naming_it(body, raised, tmp_path, monkeypatch, capsys):
    (tmp_path / "brokenenv.py").write_text(body + "\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    path = tmp_path / "spec.yaml"
    path.write_text("name: em\ngrid: {env: ['brokenenv:Foo-v0'], algo: [td3], aux: [none], seed: [0]}\n" + TRAIN)
    assert cli.main(["submit", str(path), "--dry-run"]) == 2
    err = capsys.readouterr().err
    assert f"importing module 'brokenenv' raised {raised}" in err and "brokenenv.py:" in err, err
    assert "Traceback" not in err


def test_a_password_in_a_tracking_servers_uri_is_refused_and_never_printed(tmp_path, capsys):
    code = cli.main(["status", "x", "--tracking-uri", "http://bob:s3cret@127.0.0.1:5999"])
    err = capsys.readouterr().err
    assert code == 2 and "s3cret" not in err, err
    assert "http://bob:***@127.0.0.1:5999: a password in the URI" in err and "MLFLOW_TRACKING_PASSWORD" in err
