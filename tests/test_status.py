"""``auxrl status``: a grid's live state from a real MLflow store (no driver running)."""

import time

import numpy as np
import pytest
from mlflow.entities import Metric, Param
from mlflow.tracking import MlflowClient

from commands import main as cli
from dashboards.status import grid_status
from orchestrator.tracking.readback import load_experiment
from workers.records import DIVERGED_TAG, Divergence

SPEC = """\
name: live
grid: {env: [Pendulum-v1], algo: [td3], aux: [none, fsp], seed: [0, 1]}
train: {steps: 1000}
"""
STEPS = list(range(0, 1001, 100))
BASE = np.linspace(0, 100, 11)


def log_run(client, exp_id, parent, aux, seed, values, status, rate_steps=(), tags=()):
    tags = {"auxrl.kind": "trial", "env": "Pendulum-v1", "algo": "td3", "aux": aux, "seed": str(seed),
            "her": "false", "score": "return", "mlflow.parentRunId": parent, **dict(tags)}
    run = client.create_run(exp_id, tags=tags).info.run_id
    client.log_param(run, "steps", "1000")
    now = int(time.time() * 1000)
    metrics = [Metric("eval/return", float(v), now, s) for s, v in zip(STEPS, values, strict=False)]
    metrics += [Metric("time/steps_per_sec", 50.0, now, s) for s in rate_steps]
    client.log_batch(run, metrics=metrics)
    if status != "RUNNING":
        client.set_terminated(run, status=status)


@pytest.fixture
def store(tmp_path):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    client = MlflowClient(tracking_uri=uri)
    exp_id = client.create_experiment("live")
    parent = client.create_run(exp_id, tags={"auxrl.kind": "grid"}).info.run_id
    client.log_text(parent, SPEC, "spec.yaml")
    log_run(client, exp_id, parent, "none", 0, BASE, "FINISHED")
    log_run(client, exp_id, parent, "none", 1, BASE, "FINISHED")
    log_run(client, exp_id, parent, "fsp", 0, 2 * BASE, "FINISHED")
    log_run(client, exp_id, parent, "fsp", 1, BASE[:4], "RUNNING", rate_steps=(100, 200, 300, 400, 500))
    return uri


def test_status_prints_each_cell_with_counts_steps_best_se80_and_eta(store, capsys):
    assert cli.main(["status", "live", "--tracking-uri", store]) == 0
    out = capsys.readouterr().out
    rows = {line.split()[2]: line.split()[3:] for line in out.splitlines() if line.startswith("Pendulum-v1 td3")}
    # done, run, fail, div, pend, steps done/total, best, SE80 (reached)
    assert rows["none"][:8] == ["2", "0", "0", "0", "0", "0", "2,000/2,000", "100.0"]
    assert rows["fsp"][:8] == ["1", "1", "0", "0", "0", "0", "1,500/2,000", "200.0"]  # the running seed logged step 500
    # norm max (n), then SE80 (reached): fsp's finished seed is 2x the baseline, its running seed not scored yet
    assert rows["none"][8:] == ["1.00", "(n=2)", "0.80", "(2/2)"] and rows["fsp"][8:] == ["2.00", "(n=1)", "0.40",
                                                                                            "(1/1)"]
    assert "3 finished, 1 running, 0 failed, 0 stopped, 0 diverged, 0 pending; 3,500 of 4,000 env steps (88%)" in out
    assert "ETA: under a minute at 1 trials at once" in out  # 500 steps left at 50 steps/s: 10 s
    assert "SE80: the fraction of its training steps" in out  # the columns' units, under the table


PACED = """\
name: paced
grid: {env: [Pendulum-v1], algo: [td3], aux: [none, fsp], seed: [0, 1]}
train: {steps: 1000, warmup_steps: 100}
"""


def paced_store(tmp_path, fsp_rates, spec=PACED):
    """none s0 finished at 100 training steps/s, fsp s0 running at step 500 (its rates: ``fsp_rates``), and the
    seeds 1 pending."""
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    client = MlflowClient(tracking_uri=uri)
    exp_id = client.create_experiment("paced")
    parent = client.create_run(exp_id, tags={"auxrl.kind": "grid"}).info.run_id
    client.log_text(parent, spec, "spec.yaml")
    now = int(time.time() * 1000)
    for aux, status, last, rates in (("none", "FINISHED", 1000, {1000: 100.0}), ("fsp", "RUNNING", 500, fsp_rates)):
        tags = {"auxrl.kind": "trial", "env": "Pendulum-v1", "algo": "td3", "aux": aux, "seed": "0", "her": "false",
                "score": "return", "mlflow.parentRunId": parent}
        run = client.create_run(exp_id, tags=tags).info.run_id
        client.log_batch(run, params=[Param("steps", "1000"), Param("warmup_steps", "100")], metrics=[
            *(Metric("eval/return", 1.0, now, s) for s in range(0, last + 1, 100)),
            *(Metric("time/steps_per_sec", v, now, s) for s, v in rates.items())])
        if status != "RUNNING":
            client.set_terminated(run, status=status)
    return uri


def test_the_eta_counts_training_steps_at_training_rates_scaled_to_this_grids_pace(tmp_path, capsys):
    """The running trial at its own rate, the median of its last logged (readback.RECENT_RATES), so that one
    interval slowed by a test beside the grid does not swing the ETA; the pending ones at costs.py's rates
    times the median measured / benchmarked ratio of the runs that logged a rate; warm-up steps are not
    counted."""
    from orchestrator.rules.costs import steps_per_sec
    from orchestrator.rules.spec import parse_spec

    uri = paced_store(tmp_path, {200: 50.0, 300: 50.0, 400: 50.0, 500: 5.0})  # its last interval 10x slower
    plan = {c.aux: c for c in parse_spec(PACED, check_envs=False).trials()}
    bench = {aux: steps_per_sec(cfg)[0] for aux, cfg in plan.items()}
    pace = (100.0 / bench["none"] + 50.0 / bench["fsp"]) / 2  # the median of two ratios
    status = grid_status(load_experiment("paced", tracking_uri=uri))
    assert status.measured == 2 and status.pace == pytest.approx(pace)
    expected = 500 / 50.0 + 900 / (bench["none"] * pace) + 900 / (bench["fsp"] * pace)  # 1 trial running
    assert status.eta_seconds == pytest.approx(expected)
    assert cli.main(["status", "paced", "--tracking-uri", uri]) == 0
    assert f"rates x {pace:.2f}, this grid's pace" in capsys.readouterr().out


def test_between_two_trials_the_eta_holds_the_specs_concurrency(tmp_path, capsys):
    """One trial running and three pending under execution.max_concurrent 2: the ETA divides by 2 (a slot is
    free only while Tune starts the next trial), and says why."""
    uri = paced_store(tmp_path, {200: 40.0, 500: 50.0}, PACED + "execution: {max_concurrent: 2}\n")
    status = grid_status(load_experiment("paced", tracking_uri=uri))
    assert (status.running, status.parallel) == (1, 2)
    assert status.eta_seconds == pytest.approx(sum(c.seconds_left for c in status.cells) / 2)
    assert cli.main(["status", "paced", "--tracking-uri", uri]) == 0
    assert "at 2 trials at once (execution.max_concurrent; 1 running now)" in capsys.readouterr().out


def test_without_a_training_rate_there_is_no_eta_and_it_says_so(tmp_path, capsys):
    uri = paced_store(tmp_path, {})
    client = MlflowClient(tracking_uri=uri)
    finished = client.search_runs([client.get_experiment_by_name("paced").experiment_id], "tags.aux = 'none'")[0]
    client.delete_run(finished.info.run_id)  # the only rate left was the finished run's
    assert grid_status(load_experiment("paced", tracking_uri=uri)).eta_seconds is None
    assert cli.main(["status", "paced", "--tracking-uri", uri]) == 0
    assert "ETA: not yet: no run has logged a training rate" in capsys.readouterr().out


def test_status_of_a_grid_with_no_run_yet_counts_every_trial_pending(tmp_path, capsys):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    client = MlflowClient(tracking_uri=uri)
    parent = client.create_run(client.create_experiment("live"), tags={"auxrl.kind": "grid"}).info.run_id
    client.log_text(parent, SPEC, "spec.yaml")
    assert cli.main(["status", "live", "--tracking-uri", uri]) == 0
    out = capsys.readouterr().out
    assert "0 finished, 0 running, 0 failed, 0 stopped, 0 diverged, 4 pending; 0 of 4,000 env steps (0%)" in out
    assert "ETA: unknown (no trial is running now)" in out


def test_status_of_an_unknown_grid_is_one_line(store, capsys):
    assert cli.main(["status", "nope", "--tracking-uri", store]) == 2
    assert "unknown experiment 'nope'" in capsys.readouterr().err


def test_status_counts_diverged_runs_apart_and_its_best_eval_is_finite(tmp_path, capsys):
    """A diverged run (FAILED and tagged, or an older FINISHED one with NaN in its curve) is counted as
    diverged only, and its evaluations are not the cell's best (they are not results)."""
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    client = MlflowClient(tracking_uri=uri)
    exp_id = client.create_experiment("live")
    parent = client.create_run(exp_id, tags={"auxrl.kind": "grid"}).info.run_id
    client.log_text(parent, SPEC.replace("seed: [0, 1]", "seed: [0, 1, 2]"), "spec.yaml")
    log_run(client, exp_id, parent, "none", 0, BASE, "FINISHED")
    log_run(client, exp_id, parent, "none", 1, BASE, "FINISHED")
    log_run(client, exp_id, parent, "none", 2, np.where(np.array(STEPS) >= 300, np.nan, 10 * BASE), "FINISHED")
    log_run(client, exp_id, parent, "fsp", 0, 2 * BASE, "FINISHED")
    log_run(client, exp_id, parent, "fsp", 1, 10 * BASE[:5], "FAILED",
            tags={"failure_reason": "diverged at step 500: aux/loss is nan", DIVERGED_TAG: "500"})

    status = grid_status(load_experiment("live", tracking_uri=uri))
    cells = {c.aux: c for c in status.cells}
    assert (cells["none"].finished, cells["none"].failed, cells["none"].diverged) == (2, 0, 1)
    assert (cells["fsp"].finished, cells["fsp"].failed, cells["fsp"].diverged, cells["fsp"].pending) == (1, 0, 1, 1)
    assert cells["none"].best == 100.0 and cells["fsp"].best == 200.0  # not the diverged runs' 200 / 400
    assert cells["none"].se80 == "0.80 (2/2)" and cells["fsp"].se80 == "0.40 (1/1)"  # from the scored runs

    assert cli.main(["status", "live", "--tracking-uri", uri]) == 0
    out = capsys.readouterr().out
    assert "div" in out.splitlines()[1].split()  # the header
    rows = {line.split()[2]: line.split()[3:] for line in out.splitlines() if line.startswith("Pendulum-v1 td3")}
    assert rows["none"] == ["2", "0", "0", "0", "1", "0", "3,000/3,000", "100.0", "1.00", "(n=2)", "0.80", "(2/2)"]
    assert rows["fsp"] == ["1", "0", "0", "0", "1", "1", "1,400/3,000", "200.0", "2.00", "(n=1)", "0.40",
                           "(1/1)"]  # diverged at 400 logged
    assert "nan" not in out.lower()
    assert "3 finished, 0 running, 0 failed, 0 stopped, 2 diverged, 1 pending; 4,400 of 6,000 env steps (73%)" in out

    log_run(client, exp_id, parent, "fsp", 2, 2 * BASE, "FINISHED")
    assert cli.main(["status", "live", "--tracking-uri", uri]) == 0
    assert "nothing left to run (2 diverged, not retried: auxrl report names where)" in capsys.readouterr().out


def test_a_stopped_run_is_counted_as_stopped_and_resumable_not_as_failed(tmp_path, capsys):
    """A run interrupted (KILLED: Ctrl-C, SIGTERM, a Slurm time limit) is no failure: status counts it in its own
    column, says it is resumable, and does not call a grid with one "nothing left to run" (issue 49, item 5)."""
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    client = MlflowClient(tracking_uri=uri)
    exp_id = client.create_experiment("live")
    parent = client.create_run(exp_id, tags={"auxrl.kind": "grid"}).info.run_id
    client.log_text(parent, SPEC, "spec.yaml")
    log_run(client, exp_id, parent, "none", 0, BASE, "FINISHED")
    log_run(client, exp_id, parent, "none", 1, BASE, "FINISHED")
    log_run(client, exp_id, parent, "fsp", 0, BASE[:4], "KILLED", tags={"failure_reason": "interrupted"})
    log_run(client, exp_id, parent, "fsp", 1, BASE[:4], "FAILED", tags={"failure_reason": "RuntimeError: boom"})

    cells = {c.aux: c for c in grid_status(load_experiment("live", tracking_uri=uri)).cells}
    assert (cells["fsp"].finished, cells["fsp"].failed, cells["fsp"].stopped) == (0, 1, 1)
    assert cli.main(["status", "live", "--tracking-uri", uri]) == 0
    out = capsys.readouterr().out
    assert out.splitlines()[1].split()[1:7] == ["done", "run", "fail", "stop", "div", "pend"]
    assert "2 finished, 0 running, 1 failed, 1 stopped, 0 diverged, 0 pending" in out
    assert "stopped, resumable: 1 trial interrupted; auxrl submit SPEC --resume continues them" in out
    assert "nothing left to run" not in out and "1 failed: auxrl submit SPEC --resume retries them" in out


def test_the_progress_bar_and_status_count_the_same_pending_trials(tmp_path):
    """The driver's bar counts from its recorder what `auxrl status` counts from MLflow (Tune's own list holds
    only the trials it has created so far: it said "pending 0" where status said 6)."""
    from orchestrator.rules.spec import parse_spec
    from orchestrator.tracking.grid import GridRecorder

    spec = parse_spec(SPEC.replace("seed: [0, 1]", "seed: [0, 1, 2]"), check_envs=False)
    trials = {c.key: c for c in spec.trials()}
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    recorder = GridRecorder(tracking_uri=uri, experiment="live", grid_name="live", digest=spec.digest(),
                            trials=trials)
    recorder.open_parent(spec_text=SPEC.replace("seed: [0, 1]", "seed: [0, 1, 2]"), resume=False)
    keys = list(trials)
    for key in keys[:3]:
        recorder.start(key)
    recorder.log_records(keys[0], [(0, {"eval/return": 1.0}), (1000, {"eval/return": 2.0})])
    recorder.finish(keys[0], "FINISHED")
    recorder.diverged(keys[1], Divergence(500, "diverged at step 500: aux/loss is nan", "aux/loss", "nan"))
    assert recorder.flush(wait=10)
    counts = recorder.counts()
    assert counts == {"finished": 1, "running": 1, "failed": 0, "stopped": 0, "diverged": 1, "pending": 3}
    status = grid_status(load_experiment("live", tracking_uri=uri))
    assert {k: sum(getattr(c, k) for c in status.cells) for k in counts} == counts


def test_the_progress_bar_counts_its_rate_from_what_this_session_trains(tmp_path):
    """After --resume, the bar's rate and time left count only the steps this session trains: not the
    trials finished earlier, nor the steps a resumed trial restored from its checkpoint (the 200k
    HalfCheetah grid's bar said 1 h 40 min left where 4 h were)."""
    from types import SimpleNamespace

    from orchestrator.grid_callback import LiveGrid, RecordingCallback, live_grid
    from orchestrator.rules.spec import parse_spec
    from orchestrator.rules.trial_messages import TrialAssignment, TrialReport, TrialStart
    from orchestrator.tracking.grid import GridRecorder

    spec = parse_spec(SPEC, check_envs=False)
    trials = {c.key: c for c in spec.trials()}
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    recorder = GridRecorder(tracking_uri=uri, experiment="live", grid_name="live", digest=spec.digest(),
                            trials=trials)
    recorder.open_parent(spec_text=SPEC, resume=False)
    finished, resumed, fresh, _ = trials
    recorder.start(finished)  # an earlier session: one trial finished, one checkpointed at 600
    recorder.log_records(finished, [(s, {"eval/return": 1.0}) for s in STEPS])
    recorder.finish(finished, "FINISHED")
    recorder.start(resumed)
    recorder.log_records(resumed, [(s, {"eval/return": 1.0}) for s in STEPS if s <= 600])
    assert recorder.flush(wait=10)

    try:
        with live_grid("live", spec.digest(), LiveGrid(recorder, total_steps=4000, progress=False)):
            callback = RecordingCallback("live", spec.digest())
            callback.setup()
            assert callback.progress() == (1000, 1000)

            def report(key: str, step: int, resumed_from: int | None = None) -> None:  # what Tune hands the callback
                trial = SimpleNamespace(config=TrialAssignment(key=key, trial={}).trial_config())
                start = None if resumed_from is None else TrialStart(resumed_from=resumed_from)
                callback.on_trial_result(0, [], trial, TrialReport(env_step=step, start=start).to_result())

            report(resumed, 700, resumed_from=600)  # restored at 600, its first evaluation since at 700
            report(fresh, 100, resumed_from=0)
            assert callback.progress() == (1800, 1600)  # 200 steps trained in this session
            report(resumed, 900)
            report(resumed, 800, resumed_from=700)  # retried in this session from its checkpoint at 700
            assert callback.progress() == (1900, 1600)
    finally:
        recorder.close(failed=0)


def test_a_cell_without_an_se80_says_why_in_its_column_and_a_note(tmp_path, capsys):
    """A baseline that never gets clear of its start normalises nothing: the SE80 column says "degenerate"
    (not a bare "-") and a note under the table gives the reason in full."""
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    client = MlflowClient(tracking_uri=uri)
    exp_id = client.create_experiment("live")
    parent = client.create_run(exp_id, tags={"auxrl.kind": "grid"}).info.run_id
    client.log_text(parent, SPEC, "spec.yaml")
    flat = np.full(11, -200.0)
    for seed in (0, 1):
        log_run(client, exp_id, parent, "none", seed, flat, "FINISHED")
        log_run(client, exp_id, parent, "fsp", seed, BASE, "FINISHED")
    assert cli.main(["status", "live", "--tracking-uri", uri]) == 0
    out = capsys.readouterr().out
    rows = {line.split()[2]: line.split()[3:] for line in out.splitlines() if line.startswith("Pendulum-v1 td3")}
    assert rows["none"][-1] == rows["fsp"][-1] == "degenerate"
    assert "note: Pendulum-v1 / td3: SE80 degenerate: baseline range Rmax - R0 = 0 is not above 5% of |R0|" in out


def test_watch_waits_for_a_grid_that_has_not_started_yet(tmp_path, capsys):
    """`auxrl status GRID --watch` right after `auxrl submit` (its driver still starting): it waits for the
    store and the experiment to appear instead of exiting, then follows the grid to its end."""
    import threading

    uri = f"sqlite:///{tmp_path}/mlflow.db"
    result = {}
    watcher = threading.Thread(target=lambda: result.setdefault(
        "rc", cli.main(["status", "live", "--tracking-uri", uri, "--watch", "1"])), daemon=True)
    watcher.start()
    time.sleep(2.5)
    assert watcher.is_alive()  # no store yet: waiting, not failed
    client = MlflowClient(tracking_uri=uri)
    exp_id = client.create_experiment("live")
    parent = client.create_run(exp_id, tags={"auxrl.kind": "grid"}).info.run_id
    client.log_text(parent, SPEC, "spec.yaml")
    for aux in ("none", "fsp"):
        for seed in (0, 1):
            log_run(client, exp_id, parent, aux, seed, BASE, "FINISHED")
    watcher.join(timeout=60)
    assert not watcher.is_alive() and result["rc"] == 0
    out = capsys.readouterr().out
    assert "waiting for grid 'live'" in out and "nothing left to run" in out


def test_a_run_that_logged_its_last_step_but_has_not_ended_has_an_eta_without_a_pace(tmp_path, capsys):
    """Between a trial's last evaluation and its end its run is RUNNING with nothing left to train and, where
    it never logged a rate, the grid has no pace: the ETA line must still print (it raised a TypeError)."""
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    client = MlflowClient(tracking_uri=uri)
    exp_id = client.create_experiment("live")
    parent = client.create_run(exp_id, tags={"auxrl.kind": "grid"}).info.run_id
    client.log_text(parent, SPEC.replace("seed: [0, 1]", "seed: [0]").replace("aux: [none, fsp]", "aux: [none]"),
                    "spec.yaml")
    log_run(client, exp_id, parent, "none", 0, BASE, "RUNNING")  # every step logged, no rate, not ended
    assert cli.main(["status", "live", "--tracking-uri", uri]) == 0
    assert "ETA: under a minute at 1 trials at once" in capsys.readouterr().out
