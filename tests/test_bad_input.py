"""Bad input, round 3 (issue 21): every case is refused in one line that names the field or path and
says what to do, before anything starts (no Ray, no MLflow run, no file written), and echoes no value
whole and no credential."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

from commands import main as cli
from orchestrator.rules.spec import MAX_TRIALS

ROOT = Path(__file__).resolve().parents[1]
AXES = "grid: {env: [Pendulum-v1], algo: [td3], aux: [none], seed: [0]}\n"
TRAIN = "train: {steps: 2000, eval_every: 1000}\n"


def bomb(levels: int = 9) -> str:
    """A YAML alias bomb inside env_kwargs: 9 lines that expand to 9^9 strings."""
    lines = ["      a0: &a0 [x, x, x, x, x, x, x, x, x]"]
    lines += [f"      a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * 9)}]" for i in range(1, levels)]
    return "name: bomb\n" + AXES + TRAIN + "overrides:\n  Pendulum-v1:\n    env_kwargs:\n" + "\n".join(lines) + "\n"


CASES = {
    "binary file": (bytes(range(256)) * 8, "not a text file"),
    "NUL bytes": (b"name: x\x00\n", "not a text file"),
    "name ..": ("name: ..\n" + AXES + TRAIN, "name (line 1): '..': a name is 1 to 100 letters"),
    "name with a slash": ("name: a/b\n" + AXES + TRAIN, "name (line 1): 'a/b'"),
    "name of 300 characters": (f"name: {'n' * 300}\n" + AXES + TRAIN, "a name is 1 to 100"),
    "seed 2**70": ("name: s\ngrid: {env: [Pendulum-v1], algo: [td3], aux: [none], seed: [1180591620717411303424]}\n"
                   + TRAIN, "grid.seed (line 2): seeds must be between 0 and 2^32 - 1"),
    "alias bomb": (bomb(), "expands to more than 100,000 values"),
    "a key twice": ("name: t\n" + AXES + TRAIN + "train: {steps: 3000}\n",
                    "train (line 4): given twice (first at line 3)"),
    "a nested key twice": ("name: t\n" + AXES + "train: {steps: 2000, steps: 3000}\n",
                           "train.steps (line 3): given twice"),
    "warm-up above steps": ("name: w\n" + AXES + "train: {steps: 2000, eval_every: 1000, warmup_steps: 3000}\n",
                            "warmup_steps 3,000 is more than steps 2,000: the whole trial would be random"),
    "1e5 steps": ("name: x\n" + AXES + "train: {steps: 1e5}\n",
                  "train.steps (line 3): Input should be a valid integer, unable to parse string as an integer: "
                  "YAML reads '1e5' as a string (its exponents need a dot and a sign: 1.0e+5); write 100000"),
    "a huge grid": ("name: h\ngrid: {env: [Pendulum-v1], algo: [td3, sac], aux: [none, rwp, fsp, fsdp], seed: ["
                    + ", ".join(map(str, range(2000))) + "]}\n" + TRAIN,
                    f"grid: 16,000 trials; at most {MAX_TRIALS:,} in one grid: split it"),
    "a long unknown env id": ("name: x\ngrid: {env: [" + "E" * 5000 + "], algo: [td3], aux: [none], seed: [0]}\n"
                              + TRAIN, "grid.env"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_bad_input_is_refused_in_one_line_before_anything_starts(case, tmp_path, monkeypatch, capsys):
    content, expected = CASES[case]
    path = tmp_path / "spec.yaml"
    path.write_bytes(content if isinstance(content, bytes) else content.encode())
    monkeypatch.chdir(tmp_path)
    start = time.perf_counter()
    code = cli.main(["submit", str(path), "--dry-run"])
    elapsed = time.perf_counter() - start
    err = capsys.readouterr().err
    assert code == 2, err
    assert expected in err, err
    assert "Traceback" not in err
    assert max(len(line) for line in err.splitlines()) < 700, "an error echoes a value whole"
    assert elapsed < 30, f"{case}: {elapsed:.0f} s to refuse"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["spec.yaml"], "something was written"


def test_a_directory_given_as_the_spec(tmp_path, capsys):
    assert cli.main(["submit", str(tmp_path), "--dry-run"]) == 2
    assert "a directory, not a spec file" in capsys.readouterr().err


def test_a_spec_file_of_megabytes_is_refused_before_it_is_parsed(tmp_path, capsys):
    path = tmp_path / "spec.yaml"
    path.write_text("name: big\n" + "# padding\n" * 200_000)
    start = time.perf_counter()
    assert cli.main(["submit", str(path), "--dry-run"]) == 2
    assert "bytes; a spec is at most" in capsys.readouterr().err
    assert time.perf_counter() - start < 5


def test_dry_run_of_a_grid_of_thousands_of_trials_answers_in_seconds(tmp_path, capsys):
    """The memory estimate is made once per distinct cell, not per trial."""
    seeds = ", ".join(map(str, range(1200)))
    path = tmp_path / "spec.yaml"
    path.write_text(f"name: many\ngrid: {{env: [Pendulum-v1], algo: [td3, sac], aux: [none, rwp, fsp, fsdp], "
                    f"seed: [{seeds}]}}\n{TRAIN}")
    start = time.perf_counter()
    assert cli.main(["submit", str(path), "--dry-run"]) == 0
    assert "9600 trials" in capsys.readouterr().out
    assert time.perf_counter() - start < 60


def submit_subprocess(work: Path, spec: str, *extra: str) -> subprocess.CompletedProcess:
    """``auxrl submit`` in directory ``work`` (holding only the spec) with an empty HOME beside it."""
    work.mkdir()
    (work / "spec.yaml").write_text(spec)
    (home := work.parent / "home").mkdir()
    env = {"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin", "HOME": str(home)}
    return subprocess.run([sys.executable, "-m", "commands", "submit", "spec.yaml", *extra], cwd=work,
                          capture_output=True, text=True, timeout=300, env=env)


@pytest.mark.parametrize(("resources", "expected"), [
    ("{cpu: 1000}", "resources.cpu: each trial asks 1000 CPUs; this machine has"),
    ("{gpu: 1}", "resources.gpu: each trial asks 1 GPUs; this machine has 0"),
    ("{memory: 100000}", "resources.memory: trial Pendulum-v1/td3/none/seed0/her0 needs 100000.00 GiB of RAM; this "
                         "machine has"),
])
def test_resources_no_node_has_are_refused_before_ray_or_mlflow_start(tmp_path, resources, expected):
    result = submit_subprocess(tmp_path / "work", "name: r\n" + AXES + TRAIN + f"resources: {resources}\n")
    assert result.returncode == 2, result.stderr
    assert expected in result.stderr and "Traceback" not in result.stderr
    assert [p.name for p in (tmp_path / "work").iterdir()] == ["spec.yaml"]  # no store, no Tune directory
    assert not (tmp_path / "home" / ".ray").exists()  # Ray never started


def test_an_unreachable_database_store_fails_in_seconds_without_printing_its_password(tmp_path):
    start = time.perf_counter()
    result = submit_subprocess(tmp_path / "work", "name: p\n" + AXES + TRAIN,
                               "--tracking-uri", "postgresql://user:hunter2@127.0.0.1:1/db")
    assert result.returncode == 2
    assert "hunter2" not in result.stderr + result.stdout
    assert "cannot reach the tracking database postgresql://user:***@127.0.0.1:1/db" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1, result.stderr
    assert time.perf_counter() - start < 60


def test_a_default_that_exceeds_the_steps_is_said_once_not_refused(tmp_path, capsys):
    path = tmp_path / "spec.yaml"
    path.write_text("name: d\ngrid: {env: [HalfCheetah-v5], algo: [td3, sac], aux: [none], seed: [0, 1]}\n"
                    "train: {steps: 2000}\n")
    assert cli.main(["submit", str(path), "--dry-run"]) == 0
    err = capsys.readouterr().err
    assert err.count("warmup_steps 10,000 (the default on HalfCheetah-v5) is more than steps 2,000") == 2  # td3, sac
    assert "HalfCheetah-v5 td3: eval_every 10,000 (the default) is more than steps 2,000" in err
    path.write_text("name: d\ngrid: {env: [Pendulum-v1], algo: [td3], aux: [none], seed: [0]}\n"
                    "train: {steps: 2000, eval_every: 5000}\n")
    assert cli.main(["submit", str(path), "--dry-run"]) == 0
    assert "Pendulum-v1 td3: eval_every 5,000 is more than steps 2,000" in capsys.readouterr().err
