"""The one scorer (orchestrator.rules.scoring): pure unit tests with hand-computed oracles, and the
driver's and the report's paths held to the same answer on the same runs."""

from __future__ import annotations

import numpy as np
import pytest

from dashboards.analysis import score_cells
from orchestrator.rules.scoring import RunData, group_reference, score_metric, score_runs
from orchestrator.tracking.grid import GridRecorder
from orchestrator.tracking.readback import load_experiment
from orchestrator.tracking.store import client_for
from workers.config import TrialConfig
from workers.metrics import Curve

STEPS = list(range(0, 1001, 100))
BASE = np.linspace(0, 100, 11)  # R0 0, Rmax 100: threshold 80, first reached at step 800


def run(aux: str, seed: int, values, status: str = "FINISHED", env: str = "Pendulum-v1") -> RunData:
    curve = Curve.of(STEPS[:len(values)], values) if values is not None else None
    return RunData(key=f"{env}/td3/{aux}/seed{seed}", env=env, algo="td3", her=False, aux=aux, seed=seed,
                   status=status, total_steps=1000, curve=curve)


def test_scores_against_the_finished_baseline_with_hand_computed_values():
    scores = {s.run.key: s for s in score_runs([
        run("none", 0, BASE), run("none", 1, BASE), run("fsp", 0, 2 * BASE), run("fsp", 1, 0.5 * BASE)])}
    fast, slow = scores["Pendulum-v1/td3/fsp/seed0"], scores["Pendulum-v1/td3/fsp/seed1"]
    assert fast.se80 == pytest.approx(0.4) and fast.norm_max_return == pytest.approx(2.0)  # 80 first at step 400
    assert slow.se80 is None and not slow.reached and slow.norm_max_return == pytest.approx(0.5)
    assert scores["Pendulum-v1/td3/none/seed0"].se80 == pytest.approx(0.8)


def test_one_rule_for_an_incomplete_baseline():
    # A baseline seed still running: nothing in the group is scored yet.
    ref, note = group_reference([run("none", 0, BASE), run("none", 1, BASE[:4], status="RUNNING")])
    assert ref is None and "not finished yet" in note
    # The same seed failed: the reference comes from the finished seed, and the note says so.
    ref, note = group_reference([run("none", 0, BASE), run("none", 1, 3 * BASE[:4], status="FAILED")])
    assert (ref.r0, ref.rmax) == (0.0, 100.0) and "1 of 2 baseline seeds" in note
    assert group_reference([run("none", 0, None, status="FAILED")])[0] is None
    assert "degenerate" in group_reference([run("none", 0, np.zeros(11))])[1]
    assert "no baseline" in group_reference([])[1]


def test_failed_runs_are_not_scored_and_groups_do_not_mix():
    scores = score_runs([run("none", 0, BASE), run("fsp", 0, 2 * BASE[:5], status="FAILED"),
                         run("fsp", 0, 2 * BASE, env="Hopper-v5")])
    assert not scores[1].scored  # failed: its curve stops early
    assert not scores[2].scored and "no baseline" in scores[2].note  # Hopper has no baseline of its own


def test_score_metric_is_success_rate_on_goal_envs():
    assert score_metric(["eval/return", "eval/success_rate", "train/q"]) == "eval/success_rate"
    assert score_metric(["eval/return"]) == "eval/return"


def test_driver_and_report_agree_when_one_baseline_seed_failed(tmp_path):
    """The same four runs (one failed baseline seed) through GridRecorder.score and the report."""
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    runs = [("none", 0, BASE, "FINISHED"), ("none", 1, 3 * BASE[:4], "FAILED"),
            ("fsp", 0, 2 * BASE, "FINISHED"), ("fsp", 1, 0.5 * BASE, "FINISHED")]
    trials = {f"Pendulum-v1/td3/{aux}/seed{seed}": TrialConfig(env="Pendulum-v1", algo="td3", aux=aux, seed=seed,
                                                                steps=1000)
              for aux, seed, _, _ in runs}
    recorder = GridRecorder(tracking_uri=uri, experiment="agree", grid_name="agree", digest="d", trials=trials)
    recorder.open_parent(spec_text="name: agree\n", resume=False)
    for aux, seed, values, status in runs:
        key = f"Pendulum-v1/td3/{aux}/seed{seed}"
        recorder.start(key)
        recorder.log_records(key, [(s, {"eval/return": float(v)}) for s, v in zip(STEPS, values, strict=False)])
        recorder.finish(key, status, "diverged" if status == "FAILED" else None)
    driver = {row["key"]: row for row in recorder.score()}
    assert recorder.flush(wait=30)

    record = load_experiment("agree", tracking_uri=uri)
    cells = {c.aux: c for c in score_cells(record.runs)}
    report = {}
    for cell in cells.values():
        for r, se, norm in zip(cell.runs, cell.se80, cell.norm, strict=True):
            report[f"{r.env}/{r.algo}/{r.aux}/seed{r.seed}"] = (se, norm)
    assert set(report) == set(driver)
    for key, row in driver.items():
        se, norm = report[key]
        assert (row["se80"] if row["se80"] != "" else None) == (pytest.approx(se) if se is not None else None), key
        assert (row["norm_max_return"] if row["norm_max_return"] != "" else None) == (
            pytest.approx(norm) if norm is not None else None), key
    assert driver["Pendulum-v1/td3/fsp/seed0"]["se80"] == pytest.approx(0.4)  # scored despite the failed seed
    assert driver["Pendulum-v1/td3/none/seed1"]["norm_max_return"] == ""  # the failed seed itself is not
    # What the driver logged to MLflow is what both computed.
    client = client_for(uri)
    logged = client.get_run(driver["Pendulum-v1/td3/fsp/seed0"]["run_id"]).data.metrics
    assert logged["se80"] == pytest.approx(0.4) and logged["norm_max_return"] == pytest.approx(2.0)


def test_a_run_whose_se80_is_0_is_told_why_in_its_tags_and_no_other_is():
    """What the driver logs on a scored run (tracking.grid_summary.score_batch): an SE80 of 0 (the threshold met
    at step 0) carries ``se80_note``, which MLflow's task view shows beside it; an SE80 above 0 does not."""
    from orchestrator.rules.scoring import SE80_AT_START
    from orchestrator.tracking.grid_summary import score_batch

    at_start = np.full(11, 90.0)  # 90 from step 0: above the threshold 80 before any training
    scores = {s.run.key: s for s in score_runs([run("none", 0, BASE), run("fsp", 0, at_start)])}
    tags = {key: dict(score_batch(s)["tags"]) for key, s in scores.items()}
    assert scores["Pendulum-v1/td3/fsp/seed0"].se80 == 0.0
    assert tags["Pendulum-v1/td3/fsp/seed0"]["se80_note"] == f"SE80 0: {SE80_AT_START}"
    assert "se80_note" not in tags["Pendulum-v1/td3/none/seed0"]
