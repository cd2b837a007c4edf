"""Spec validation and grid expansion (no Ray needed)."""

import time
from pathlib import Path

import pytest

from commands import main as cli
from orchestrator.rules.spec import SpecError, load_spec

ROOT = Path(__file__).resolve().parents[1]
GOOD = """\
name: g
grid:
  env: [Pendulum-v1, HalfCheetah-v2]
  algo: [td3, sac]
  aux: [none, fsp]
  seed: [0, 1]
train: {steps: 1000, eval_every: 500}
overrides:
  Pendulum-v1: {train: {steps: 300, warmup_steps: 100, eval_every: 150}, ofenet: {units: 4}}
"""


def write(tmp_path, text: str) -> Path:
    path = tmp_path / "spec.yaml"
    path.write_text(text)
    return path


def test_grid_is_the_product_of_its_axes_with_overrides_applied(tmp_path):
    spec = load_spec(write(tmp_path, GOOD))
    trials = spec.trials()
    assert len(trials) == 2 * 2 * 2 * 2
    pendulum = [t for t in trials if t.env == "Pendulum-v1"]
    assert {t.steps for t in pendulum} == {300} and {t.warmup for t in pendulum} == {100}
    assert {t.ofenet_units for t in pendulum} == {4} and {t.ofenet_layers for t in pendulum} == {2}  # Table 1 layers
    cheetah = [t for t in trials if t.env == "HalfCheetah-v2"]
    assert {t.steps for t in cheetah} == {1000} and {(t.ofenet_layers, t.ofenet_units) for t in cheetah} == {(8, 30)}
    assert len({t.key for t in trials}) == len(trials)


def test_paper_grid_has_240_trials_with_the_papers_warmups_and_presets():
    spec = load_spec(ROOT / "experiments" / "paper.yaml", check_envs=False)
    trials = spec.trials()
    assert len(trials) == 240
    her = [t for t in trials if t.her]
    assert len(her) == 40 and {t.env for t in her} == {"FetchSlideDense-v1"}
    assert {t.eval_episodes for t in trials if t.env == "FetchSlideDense-v1"} == {100}
    by_env = {t.env: t for t in trials}
    assert by_env["Pendulum-v1"].warmup == 1000 and by_env["Hopper-v2"].warmup == 10000
    assert (by_env["Hopper-v2"].ofenet_layers, by_env["Hopper-v2"].ofenet_units) == (6, 40)
    assert (by_env["Pendulum-v1"].ofenet_layers, by_env["Pendulum-v1"].ofenet_units) == (2, 10)
    assert {t.seed for t in trials} == {0, 1, 2, 3, 4}


def test_smoke_grid_is_small():
    trials = load_spec(ROOT / "experiments" / "smoke.yaml").trials()
    assert len(trials) <= 8 and sum(t.steps for t in trials) <= 30_000


@pytest.mark.parametrize(("text", "message"), [
    (GOOD + "colour: blue\n", "colour (line 10): unknown key"),
    (GOOD.replace("seed: [0, 1]", "seed: [0, one]"), "grid.seed[1] (line 6)"),
    (GOOD.replace("aux: [none, fsp]", "aux: [none, inv]"), "grid.aux (line 5): auxiliary task 'inv' is refused"),
    (GOOD.replace("aux: [none, fsp]", "aux: [none, sr]"), "already"),
    (GOOD.replace("algo: [td3, sac]", "algo: [td3, ppo]"), "grid.algo (line 4): unknown algorithm 'ppo'"),
    (GOOD.replace("Pendulum-v1, HalfCheetah-v2", "Pendulum-v1, Cheetah-v9"), "unknown environment 'Cheetah-v9'"),
    (GOOD.replace("seed: [0, 1]", "seed: []"), "grid.seed (line 6): List should have at least 1 item"),
    (GOOD.replace("steps: 1000,", "steps: 0,"), "train.steps (line 7): Input should be greater than 0"),
    (GOOD.replace("steps: 300,", "steps: -5,"), "overrides.Pendulum-v1.train.steps (line 9)"),
    (GOOD.replace("{steps: 1000, eval_every: 500}", "{eval_every: 500}"), "train.steps: missing for HalfCheetah-v2"),
    (GOOD + "td3: {tau: 2}\n", "td3.tau (line 10): Input should be less than or equal to 1"),
    (GOOD + "resources: {cpu: 0}\n", "resources.cpu (line 10)"),
    (GOOD + "execution: {storage_path: 's3://bucket/runs'}\n", "execution.storage_path (line 10): "
     "'s3://bucket/runs': storage_path must be a directory"),
    (GOOD + "tracking: {outage_wait: -1}\n", "tracking.outage_wait (line 10)"),
    (GOOD.replace("grid:", "grid: [\n"), "not valid YAML (line"),
    ("- a\n- b\n", "a spec is a YAML mapping"),
    (GOOD.replace("Pendulum-v1: {train", "Hopper-v5: {train"), "'Hopper-v5' is not in grid.env"),
    (GOOD.replace("seed: [0, 1]", "seed: [1, 1]"), "grid.seed (line 6): seed lists 1 more than once"),
    (GOOD.replace("Pendulum-v1, HalfCheetah-v2", "Pendulum-v1, Hopper-v3"), "grid.env: cannot build 'Hopper-v3'"),
    (GOOD.replace("seed: [0, 1]", "seed: [0, 1]\n  her: [true]"), "grid.her: Pendulum-v1 has no goals"),
    ("name: g\ngrid:\n  - {env: [Pendulum-v1], algo: [td3], aux: [none], seed: [0]}\n"
     "  - {env: [Pendulum-v1], algo: [sac], aux: [none], seed: [0, one]}\ntrain: {steps: 10}\n",
     "grid[1].seed[1] (line 4)"),
    ("name: g\ngrid:\n  - {env: [Pendulum-v1], algo: [td3], aux: [none], seed: [0]}\n"
     "  - {env: [Pendulum-v1], algo: [td3], aux: [none, fsp], seed: [0]}\ntrain: {steps: 10}\n",
     "the blocks repeat trials: Pendulum-v1/td3/none/seed0/her0"),
])
def test_bad_specs_fail_with_field_path_and_line(tmp_path, text, message):
    with pytest.raises(SpecError) as err:
        load_spec(write(tmp_path, text))
    assert message in str(err.value)


def test_missing_spec_file(tmp_path):
    with pytest.raises(SpecError, match="no such spec file"):
        load_spec(tmp_path / "nope.yaml")


def test_cli_reports_spec_errors_in_one_block_without_traceback(tmp_path, capsys):
    path = write(tmp_path, GOOD.replace("aux: [none, fsp]", "aux: [none, inv]"))
    assert cli.main(["submit", str(path)]) == 2
    err = capsys.readouterr().err
    assert "grid.aux (line 5)" in err and "Traceback" not in err


def test_dry_run_prints_trials_count_and_cost_without_ray(tmp_path, capsys, monkeypatch):
    import sys

    # The pace comes from the store: this test's own, never the user's mlflow.db (a quick start writes one).
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'empty.db'}")

    assert cli.main(["submit", str(write(tmp_path, GOOD)), "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "16 trials, 10,400 env steps in all" in out and "CPU-hours" in out
    assert sum(line.startswith("HalfCheetah-v2 ") for line in out.splitlines()) == 4  # a row per cell, 2 seeds each
    assert "(8 rows, one per cell: env x algo x her x task, its seeds together; --trials for a row per trial)" in out
    assert "wall clock: about" in out
    assert "memory: largest trial peak" in out and "checkpoints: each writes" in out and "storage for the grid" in out
    assert "ray" not in sys.modules or not __import__("ray").is_initialized()
    assert cli.main(["submit", str(write(tmp_path, GOOD)), "--dry-run", "--trials"]) == 0
    assert sum(line.startswith("HalfCheetah-v2 ") for line in capsys.readouterr().out.splitlines()) == 8


def test_the_dry_runs_wall_clock_schedules_longest_first_on_the_cpus_given():
    """The makespan of trials handed out longest first to the free slots, as the driver orders them."""
    from orchestrator.planning import longest_first, wall_clock_seconds
    from orchestrator.rules.costs import trial_seconds
    from orchestrator.rules.spec import parse_spec

    trials = parse_spec(GOOD, check_envs=False).trials()
    seconds = sorted((trial_seconds(c) for c in trials), reverse=True)
    assert [trial_seconds(c) for c in longest_first(trials)] == seconds
    assert wall_clock_seconds(trials, 1) == pytest.approx(sum(seconds))
    assert wall_clock_seconds(trials, len(trials)) == pytest.approx(seconds[0])
    slots = [0.0, 0.0, 0.0]
    for s in seconds:  # by hand: each trial to the slot that frees first
        slots[slots.index(min(slots))] += s
    assert wall_clock_seconds(trials, 3) == pytest.approx(max(slots))


def test_the_dry_run_of_the_paper_grid_answers_in_seconds_and_estimates_for_the_cpus_given(capsys):
    start = time.process_time()
    assert cli.main(["submit", "experiments/paper.yaml", "--dry-run", "--cpus", "64"]) == 0
    assert time.process_time() - start < 10  # CPU time: the machine may be shared; it took 46 s before issue 25
    out = capsys.readouterr().out
    assert "wall clock: about" in out and "on 64 CPUs (64 trials at once at 1 CPU each" in out
    assert "(48 rows, one per cell" in out


def test_the_dry_runs_wall_clock_shares_the_cores_among_fractional_trials():
    """Four trials at 0.5 CPU on 2 cores run at half a core each, not at a core each: the FetchSlide grid's
    baseline (b seconds alone) ends at 2b, and the three OFENet trials (t each) then share 2 cores at 2/3 of
    one, so the grid takes 2b + 1.5 (t - b). Before, the dry run said t (1.2 h for a 2.0 h grid)."""
    from orchestrator.planning import wall_clock_seconds
    from orchestrator.rules.costs import trial_seconds
    from orchestrator.rules.spec import load_spec

    trials = load_spec("experiments/fetchslide_td3_80k.yaml", check_envs=False).trials()
    by_task = {c.aux: trial_seconds(c) for c in trials}
    b, t = by_task.pop("none"), by_task["fsp"]
    assert set(by_task.values()) == {t} and b < t
    assert wall_clock_seconds(trials, 4, 2) == pytest.approx(2 * b + 1.5 * (t - b))
    assert wall_clock_seconds(trials, 4, 2) >= sum(trial_seconds(c) for c in trials) / 2
    assert wall_clock_seconds(trials, 4) == pytest.approx(t)  # a core each: the longest trial
    assert wall_clock_seconds(trials, 2, 2) == pytest.approx(wall_clock_seconds(trials, 2))
