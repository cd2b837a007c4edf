"""``auxrl report`` on a real MLflow store filled with synthetic curves of known SE80 / norm max."""

from __future__ import annotations

import os
import re
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
from matplotlib.collections import PolyCollection
from mlflow.entities import Metric
from mlflow.tracking import MlflowClient

from commands import main as cli
from dashboards.analysis import iqm, probability_of_improvement, seed_band, smooth
from dashboards.report import aggregate_rows, build, close
from orchestrator.tracking.readback import load_experiment
from workers.metrics import Curve
from workers.records import DIVERGED_QUANTITY_TAG, DIVERGED_TAG, DIVERGED_VALUE_TAG

SPEC = """\
name: synth
grid: {env: [Pendulum-v1, Hopper-v5], algo: [td3], aux: [none, fsp], seed: [0, 1]}
train: {steps: 1000}
"""
STEPS = list(range(0, 1001, 100))
SE80, NORM, FINAL = "se80 mean [fastest, slowest] (n)", "norm max return mean [worst, best] (n)", "final mean +- sd (n)"
BEST = "best eval mean [worst, best] (n)"
BASE = np.linspace(0, 100, 11)  # R0 = 0, Rmax = 100, threshold 80 reached at step 800


def log_run(client, exp_id, parent, env, aux, seed, values, status="FINISHED", tags=()):
    tags = {"auxrl.kind": "trial", "env": env, "algo": "td3", "aux": aux, "seed": str(seed), "her": "false",
            "mlflow.parentRunId": parent, **dict(tags)}
    run = client.create_run(exp_id, run_name=f"{env}/td3/{aux}/seed{seed}", tags=tags)
    client.log_param(run.info.run_id, "steps", "1000")
    now = int(time.time() * 1000)
    client.log_batch(run.info.run_id, metrics=[Metric("eval/return", float(v), now, s)
                                               for s, v in zip(STEPS, values, strict=False)])
    client.set_terminated(run.info.run_id, status=status)


def new_grid(tmp_path, name: str, spec: str) -> tuple[str, MlflowClient, str, str]:
    """An empty store holding one grid's parent run with its spec: (uri, client, experiment, parent)."""
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    client = MlflowClient(tracking_uri=uri)
    exp_id = client.create_experiment(name)
    parent = client.create_run(exp_id, run_name=name, tags={"auxrl.kind": "grid"}).info.run_id
    client.log_text(parent, spec, "spec.yaml")
    return uri, client, exp_id, parent


@pytest.fixture
def store(tmp_path):
    uri, client, exp_id, parent = new_grid(tmp_path, "synth", SPEC)
    log_run(client, exp_id, parent, "Pendulum-v1", "none", 0, BASE)
    log_run(client, exp_id, parent, "Pendulum-v1", "none", 1, BASE)
    log_run(client, exp_id, parent, "Pendulum-v1", "fsp", 0, 2 * BASE)  # SE80 0.4, norm 2.0
    log_run(client, exp_id, parent, "Pendulum-v1", "fsp", 1, 0.5 * BASE)  # never reached, norm 0.5
    log_run(client, exp_id, parent, "Hopper-v5", "fsp", 0, BASE[:6], status="RUNNING")  # no baseline, running
    return uri, client, parent


def test_tables_hold_exactly_the_constructed_scores(store, tmp_path):
    uri, _, _ = store
    report = build(load_experiment("synth", tracking_uri=uri), smooth_k=1, reps=200)
    rows = {(r["env"], r["aux"]): r for r in report.table_rows}
    # 2 seeds: their values and n, never an interval; SE80 ascending (fastest first)
    assert rows[("Pendulum-v1", "none")][SE80] == "0.800 (n=2: 0.800, 0.800; not an interval)"
    assert rows[("Pendulum-v1", "none")][NORM] == "1.000 (n=2: 1.000, 1.000; not an interval)"
    assert rows[("Pendulum-v1", "fsp")][SE80] == "0.400 (n=1) (1 never)"
    assert rows[("Pendulum-v1", "fsp")][NORM] == "1.250 (n=2: 0.500, 2.000; not an interval)"
    assert rows[("Pendulum-v1", "fsp")][FINAL] == "125.000 +- 106.066 (n=2)"  # sample sd of 200, 50
    numbers = {(r["env"], r["aux"]): r for r in report.numbers}["Pendulum-v1", "fsp"]
    assert (numbers["norm_max_return_mean"], numbers["norm_max_return_worst"], numbers["norm_max_return_best"]) \
        == pytest.approx((1.25, 0.5, 2.0))
    assert numbers["se80_reached"] == 1 and numbers["final_sd"] == pytest.approx(106.066, abs=1e-3)
    assert rows[("Pendulum-v1", "fsp")]["runs / expected"] == "2 / 2"
    # Hopper's two baseline seeds have no run yet: the one scorer leaves the group unscored until they end.
    assert rows[("Hopper-v5", "fsp")][SE80] == "baseline not finished yet: not scored"
    assert rows[("Hopper-v5", "fsp")]["runs / expected"] == "1 / 2"
    text = " ".join(report.notes)
    assert "1 runs are not finished (1 running)" in text
    assert "3 of 8 trials of the grid have no run yet" in text  # Hopper: 2 baselines + 1 fsp seed missing
    assert "1 of 2 seeds reached the threshold" in text
    close(report)


def test_figures_have_the_expected_panels_lines_and_bands(store):
    uri, _, _ = store
    report = build(load_experiment("synth", tracking_uri=uri), smooth_k=1, reps=100)
    assert set(report.figures) == {"curves_td3", "efficiency_map"}
    curves = report.figures["curves_td3"]
    panels = {ax.get_title(): ax for ax in curves.axes}
    assert set(panels) == {"Pendulum-v1", "Hopper-v5"}
    pendulum = panels["Pendulum-v1"]
    assert [line.get_label() for line in pendulum.get_lines()] == ["baseline (2)", "fsp (2)"]
    assert sum(isinstance(c, PolyCollection) for c in pendulum.collections) == 2  # min-max bands
    fsp_line = pendulum.get_lines()[1]
    np.testing.assert_allclose(fsp_line.get_ydata(), 1.25 * BASE)  # seed mean of 2x and 0.5x
    band = [c for c in pendulum.collections if isinstance(c, PolyCollection)][1].get_paths()[0].vertices
    assert band[:, 1].max() == pytest.approx(200) and band[:, 1].min() == pytest.approx(0)
    assert [line.get_label() for line in panels["Hopper-v5"].get_lines()] == ["fsp (1)"]
    emap = report.figures["efficiency_map"]
    assert sorted(ax.get_title() for ax in emap.axes) == ["Hopper-v5", "Pendulum-v1"]
    # Fig. 5's caption: y = normalised max return over all seeds (1.25: the seed that never reached the
    # threshold counts); SE80 is not averaged over seeds that reached it only: the marker sits at the
    # best seed's SE80 and its bar runs to the end of training.
    fsp = next(c for c in report.cells if (c.group.env, c.aux) == ("Pendulum-v1", "fsp"))
    best = min(v for v in fsp.se80 if v is not None)
    emap_panel = next(ax for ax in emap.axes if ax.get_title() == "Pendulum-v1")
    container = next(c for c in emap_panel.containers if c.get_label() == "td3/fsp (n=2)")
    marker = container.lines[0]
    assert marker.get_ydata()[0] == pytest.approx(1.25) and marker.get_xdata()[0] == pytest.approx(best)
    xbar = container.lines[2][0].get_segments()[0]
    assert xbar[:, 0].min() == pytest.approx(best) and xbar[:, 0].max() == pytest.approx(1.0)
    assert any("the SE80 marker is the best seed's" in n for n in report.notes)
    close(report)


def test_smoothing_is_never_longer_than_a_third_of_the_curve(store):
    uri, _, _ = store
    report = build(load_experiment("synth", tracking_uri=uri), smooth_k=10, reps=50)
    title = report.figures["curves_td3"].texts[0].get_text()  # the suptitle
    # Hopper's 6 points: 6 // 3, and the caption says why it is less than asked
    assert "trailing mean over 2 evaluations (--smooth 10 is capped at a third of the shortest curve, 6 " \
        "evaluations)" in title.replace("\n", " ")
    close(report)


def test_an_se80_of_zero_is_noted_as_met_before_training(tmp_path):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    client = MlflowClient(tracking_uri=uri)
    exp_id = client.create_experiment("z")
    parent = client.create_run(exp_id, tags={"auxrl.kind": "grid"}).info.run_id
    log_run(client, exp_id, parent, "Pendulum-v1", "none", 0, BASE)
    log_run(client, exp_id, parent, "Pendulum-v1", "fsp", 0, BASE + 90)  # above the threshold at step 0
    report = build(load_experiment("z", tracking_uri=uri), reps=50)
    row = next(r for r in report.table_rows if r["aux"] == "fsp")
    assert row[SE80].endswith("(threshold met before training)")
    assert any("SE80 = 0 for 1 of 1 scored seeds" in n for n in report.notes)
    # on the map it is crossed out, never a plain marker that reads as the fastest learner
    (ax,) = report.figures["efficiency_map"].axes
    crosses = [line for line in ax.get_lines() if line.get_marker() == "x"]
    assert len(crosses) == 1 and crosses[0].get_xdata()[0] == 0.0  # at the bar end of the seed at 0
    assert crosses[0].get_label().startswith("x: SE80 0")
    labels = {c.get_label() for c in ax.containers}
    assert labels == {"td3/baseline (n=1)", "td3/fsp (n=1)"}  # each marker says how many seeds it rests on
    close(report)


def test_smoothing_is_a_trailing_mean():
    np.testing.assert_allclose(smooth(np.array([0.0, 3.0, 6.0, 9.0]), 2), [0.0, 1.5, 4.5, 7.5])
    np.testing.assert_allclose(smooth(np.array([1.0, 2.0]), 1), [1.0, 2.0])


def test_aggregates_by_hand():
    assert iqm(np.array([0.0, 1.0, 2.0, 3.0, 100.0, -100.0, 1.5, 2.5])) == pytest.approx(np.mean([1.0, 1.5, 2.0, 2.5]))
    assert probability_of_improvement([np.array([2.0, 3.0])], [np.array([1.0, 3.0])]) == pytest.approx(0.625)


def test_cli_writes_files_and_attaches_them_to_the_parent_run(store, tmp_path, capsys):
    uri, client, parent = store
    out = tmp_path / "report"
    assert cli.main(["report", "synth", "--tracking-uri", uri, "--out", str(out), "--format", "png,svg"]) == 0
    for name in ("curves_td3.png", "curves_td3.svg", "efficiency_map.png", "table.csv", "table.md",
                 "aggregate.csv", "aggregate.md", "index.html"):
        assert (out / name).stat().st_size > 0, name
    html = (out / "index.html").read_text()
    # Self-contained: every figure is embedded (MLflow's artifact viewer loads no relative link).
    assert html.count("<img src='data:image/png;base64,") == 2 and "src='curves" not in html
    assert "Learning curves: TD3" in html and "Efficiency map (Fig. 5)" in html and "How to read this" in html
    assert "not finished" in html
    import csv

    with (out / "table.csv").open() as f:
        rows = {(r["env"], r["aux"]): r for r in csv.DictReader(f)}
    assert float(rows["Pendulum-v1", "fsp"]["norm_max_return_mean"]) == pytest.approx(1.25)  # numbers, not text
    assert rows["Hopper-v5", "fsp"]["norm_max_return_mean"] == ""  # unscored: empty, the reason in its note
    from PIL import Image

    assert Image.open(out / "curves_td3.png").info["dpi"][0] == pytest.approx(150, abs=1)
    attached = {a.path for a in client.list_artifacts(parent, "report")}
    assert {"report/index.html", "report/curves_td3.png", "report/table.csv"} <= attached


@pytest.mark.parametrize(("args", "message"), [
    (["nope"], "unknown experiment 'nope'"),
    (["empty"], "holds no auxrl runs"),
    (["synth", "--format", "gif"], "--format: choose from png, svg, pdf"),
])
def test_clear_errors(store, capsys, args, message):
    uri, client, _ = store
    client.create_experiment("empty")
    assert cli.main(["report", *args, "--tracking-uri", uri]) == 2
    assert message in capsys.readouterr().err


def test_unreachable_server_is_a_clear_error(capsys):
    start = time.time()
    assert cli.main(["report", "synth", "--tracking-uri", "http://127.0.0.1:9"]) == 2
    assert "cannot reach the tracking store http://127.0.0.1:9" in capsys.readouterr().err
    assert time.time() - start < 60


def test_the_score_tag_picks_the_scored_metric_and_names_the_axes(tmp_path):
    """Goal-env runs log return and both success metrics; the ``score`` tag decides which one the
    scorer and the report use (success at any step here, where the return would say otherwise)."""
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    client = MlflowClient(tracking_uri=uri)
    exp_id = client.create_experiment("fetch")
    parent = client.create_run(exp_id, run_name="fetch", tags={"auxrl.kind": "grid"}).info.run_id
    now = int(time.time() * 1000)
    for aux, seed, success in (("none", 0, BASE / 200), ("fsp", 0, BASE / 100)):  # success 0 -> 0.5, 0 -> 1
        run = client.create_run(exp_id, tags={"auxrl.kind": "trial", "env": "FetchSlideDense-v4", "algo": "td3",
                                              "aux": aux, "seed": str(seed), "her": "false", "score": "success_any",
                                              "mlflow.parentRunId": parent}).info.run_id
        client.log_param(run, "steps", "1000")
        client.log_batch(run, metrics=[Metric(name, float(v), now, s) for s, v0 in zip(STEPS, success, strict=True)
                                       for name, v in (("eval/success_any", v0), ("eval/success_rate", 0.0),
                                                       ("eval/return", -10.0))])
        client.set_terminated(run, status="FINISHED")
    record = load_experiment("fetch", tracking_uri=uri)
    assert {r.metric for r in record.runs} == {"eval/success_any"}
    report = build(record, smooth_k=1, reps=50)
    fsp = next(c for c in report.cells if c.aux == "fsp")
    assert fsp.norm == [pytest.approx(2.0)]  # max 1.0 against the baseline's R0 = 0, Rmax = 0.5 (the return: 0/0)
    assert report.figures["curves_td3"].axes[0].get_ylabel().startswith("success at any step")
    assert report.figures["efficiency_map"].axes[0].get_ylabel() == "normalised max success_any"
    close(report)


def test_a_degenerate_baseline_leaves_each_runs_best_in_the_table_and_says_so_on_the_empty_map(tmp_path):
    """FetchSlide without HER as the paper finds it: the baseline's success never gets 0.1 above its step-0
    level, so its reference normalises nothing and no cell is scored. The table still holds each run's best
    and final success in the score's units, and the map's empty panel says why it is empty."""
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    client = MlflowClient(tracking_uri=uri)
    exp_id = client.create_experiment("flat")
    parent = client.create_run(exp_id, run_name="flat", tags={"auxrl.kind": "grid"}).info.run_id
    now = int(time.time() * 1000)
    flat = np.full(len(STEPS), 0.03)
    for algo, aux, success in (("td3", "none", np.where(np.arange(len(STEPS)) == 4, 0.05, flat)),
                               ("td3", "fsp", np.where(np.arange(len(STEPS)) == 7, 0.08, flat)),
                               ("sac", "none", flat)):
        run = client.create_run(exp_id, tags={"auxrl.kind": "trial", "env": "FetchSlideDense-v4", "algo": algo,
                                              "aux": aux, "seed": "0", "her": "false", "score": "success_any",
                                              "mlflow.parentRunId": parent}).info.run_id
        client.log_param(run, "steps", "1000")
        client.log_batch(run, metrics=[Metric("eval/success_any", float(v), now, s)
                                       for s, v in zip(STEPS, success, strict=True)])
        client.set_terminated(run, status="FINISHED")
    report = build(load_experiment("flat", tracking_uri=uri), smooth_k=1, reps=50)
    rows = {r["aux"]: r for r in report.table_rows if r["algo"] == "td3"}
    assert "degenerate" in rows["none"][SE80] and "degenerate" in rows["fsp"][NORM]
    assert (rows["none"][BEST], rows["fsp"][BEST]) == ("0.050 (n=1)", "0.080 (n=1)")
    assert rows["fsp"][FINAL] == "0.030 (n=1)"
    numbers = {r["aux"]: r for r in report.numbers if r["algo"] == "td3"}
    assert numbers["fsp"]["best_eval_best"] == pytest.approx(0.08) and numbers["fsp"]["norm_max_return_mean"] is None
    (ax,) = report.figures["efficiency_map"].axes
    assert not ax.containers  # no marker
    (said,) = [t.get_text() for t in ax.texts]
    # TD3 and SAC share the panel: each cell is named with its agent, each group's reason on its own
    assert said.startswith("Nothing to place:") and "td3/baseline, td3/fsp:" in said and "sac/baseline:" in said
    assert said.count("degenerate") == 2
    close(report)


DIVERGED_SPEC = """\
name: nan
grid: {env: [Pendulum-v1], algo: [td3], aux: [none, rwp, fsp], seed: [0, 1, 2]}
train: {steps: 1000}
"""


def nan_from(step: int, values) -> np.ndarray:
    return np.where(np.array(STEPS) >= step, np.nan, values)


def diverged_tags(step: int, metric: str = "train/critic_loss", *, recorded: bool = True) -> dict:
    """A diverged run's tags (``recorded=False``: as runs recorded before the quantity was, the step only)."""
    tags = {"failure_reason": f"diverged at step {step}: {metric} is nan", DIVERGED_TAG: str(step)}
    return {**tags, DIVERGED_QUANTITY_TAG: metric, DIVERGED_VALUE_TAG: "nan"} if recorded else tags


@pytest.fixture
def diverged_store(tmp_path):
    """One group where runs diverged: recorded as such (FAILED, tagged, curve stopping before the step) and
    as runs recorded before divergence was detected (FINISHED, NaN in the curve)."""
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    client = MlflowClient(tracking_uri=uri)
    exp_id = client.create_experiment("nan")
    parent = client.create_run(exp_id, run_name="nan", tags={"auxrl.kind": "grid"}).info.run_id
    client.log_text(parent, DIVERGED_SPEC, "spec.yaml")
    log_run(client, exp_id, parent, "Pendulum-v1", "none", 0, BASE)
    log_run(client, exp_id, parent, "Pendulum-v1", "none", 1, BASE)
    log_run(client, exp_id, parent, "Pendulum-v1", "none", 2, nan_from(300, BASE))  # old run: NaN from step 300
    log_run(client, exp_id, parent, "Pendulum-v1", "fsp", 0, 2 * BASE)  # SE80 0.4, norm 2.0
    log_run(client, exp_id, parent, "Pendulum-v1", "fsp", 1, 3 * BASE[:5], status="FAILED", tags=diverged_tags(500))
    # Old run, above the threshold (80) at step 0 and NaN from step 700: no SE80 = 0, no weak-baseline note.
    log_run(client, exp_id, parent, "Pendulum-v1", "fsp", 2, nan_from(700, BASE + 90))
    log_run(client, exp_id, parent, "Pendulum-v1", "rwp", 0, BASE[:3], status="FAILED",
            tags=diverged_tags(300, "aux/loss", recorded=False))  # every rwp seed that ran diverged
    return uri, client, parent


def shown(value) -> bool:
    """A table cell reads as a number (or numbers) nowhere computed from NaN."""
    return not re.search(r"\bnan\b|\binf\b", str(value), re.IGNORECASE)


def test_diverged_runs_are_named_and_left_out_of_every_number(diverged_store):
    uri, _, _ = diverged_store
    report = build(load_experiment("nan", tracking_uri=uri), smooth_k=1, reps=200)
    rows = {r["aux"]: r for r in report.table_rows}
    assert rows["none"][SE80] == "0.800 (n=2: 0.800, 0.800; not an interval)"  # reference from seeds 0, 1
    assert rows["none"]["seeds diverged"] == "1 of 3 at step 300"
    # fsp: only seed 0 is a result; the diverged seeds are not "never reached", nor "met before training".
    assert rows["fsp"][SE80] == "0.400 (n=1)"
    assert rows["fsp"][NORM] == "2.000 (n=1)"
    assert rows["fsp"][FINAL] == "200.000 (n=1)"
    assert rows["fsp"]["seeds diverged"] == "2 of 3 at steps 500, 700"
    assert rows["rwp"][SE80] == "-" and rows["rwp"][FINAL] == "-"
    assert rows["rwp"]["seeds diverged"] == "1 of 1 at step 300"
    assert all(shown(v) for r in report.table_rows for v in r.values())
    numbers = {r["aux"]: r for r in report.numbers}
    assert (numbers["fsp"]["diverged"], numbers["fsp"]["diverged_at"], numbers["fsp"]["scored"]) == (2, "500 700", 1)
    assert all(v is None or not isinstance(v, float) or np.isfinite(v) for r in report.numbers for v in r.values())

    notes = report.notes
    summary = next(i for i, n in enumerate(notes) if n.startswith("4 of 7 runs diverged"))
    assert "not drawn, not scored, left out of the efficiency map, IQM and P(improvement)" in notes[summary]
    assert [n.split(":")[0] for n in notes[summary + 1:summary + 4]] == [  # then the cells, by name
        f"Pendulum-v1 / td3 / {aux}" for aux in ("none", "rwp", "fsp")]
    fsp_note = next(n for n in notes if n.startswith("Pendulum-v1 / td3 / fsp: 2 of 3 seeds diverged"))
    assert "at steps 500, 700 (seed 1: train/critic_loss is nan; seed 2: eval/return is nan, recorded as FINISHED " \
           "before divergence was detected)" in fsp_note
    # A run recorded before the quantity was a tag: its whole reason, never parsed back.
    assert any(n.startswith("Pendulum-v1 / td3 / rwp: 1 of 1 seeds diverged at step 300 (seed 0: diverged at step "
                            "300: aux/loss is nan)") for n in notes)
    assert not any("SE80 = 0" in n or "not finished" in n for n in notes)  # diverged runs are not "unfinished"
    # "nan" in a note is only ever the reason a run diverged ("... is nan"), never a number shown.
    assert all(shown(re.sub(r"is nan\b|NaN or inf", "", n)) for n in notes)
    assert "Pendulum-v1 / td3: reference from 2 of 3 baseline seeds (1 diverged)" in notes
    assert "Pendulum-v1 / td3 / rwp: not drawn (every seed diverged)" in notes

    # IQM and P(improvement): scored runs only, and the table and a note say how many were left out.
    agg = {a.aux: a for a in report.aggregates}
    assert (agg["none"].runs, agg["none"].diverged, agg["none"].iqm) == (2, 1, pytest.approx(1.0))
    assert (agg["fsp"].runs, agg["fsp"].diverged, agg["fsp"].iqm) == (1, 2, pytest.approx(2.0))
    assert agg["fsp"].p_improve == pytest.approx(1.0)  # 2.0 against the two finite baseline seeds' 1.0
    assert (agg["rwp"].runs, agg["rwp"].iqm, agg["rwp"].p_improve) == (0, None, None)
    agg_rows = {r["aux"]: r for r in aggregate_rows(report.aggregates)}
    assert agg_rows["rwp"]["IQM norm max return"] == "-" and agg_rows["rwp"]["diverged (left out)"] == 1
    assert all(shown(v) for r in agg_rows.values() for v in r.values())
    assert "IQM and P(improvement over baseline) leave out 4 diverged runs (none: 1, rwp: 1, fsp: 2)" \
        in " ".join(notes)
    close(report)


def test_curves_leave_diverged_runs_out_and_say_so(diverged_store):
    uri, _, _ = diverged_store
    report = build(load_experiment("nan", tracking_uri=uri), smooth_k=3, reps=50)
    fig = report.figures["curves_td3"]
    panel = fig.axes[0]
    assert [line.get_label() for line in panel.get_lines()] == [
        "baseline (2; 1 diverged)", "rwp (0; 1 diverged)", "fsp (1; 2 diverged)"]
    assert all(np.isfinite(line.get_ydata()).all() for line in panel.get_lines())
    np.testing.assert_allclose(panel.get_lines()[2].get_ydata(), smooth(2 * BASE, 3))  # seed 0 alone
    bands = [c for c in panel.collections if isinstance(c, PolyCollection)]
    assert len(bands) == 2 and all(np.isfinite(b.get_paths()[0].vertices).all() for b in bands)
    # Smoothing is sized by the curves drawn, not by rwp's 3-point diverged one.
    title = fig.texts[0].get_text().replace("\n", " ")
    assert "trailing mean over 3 evaluations" in title
    assert "4 diverged runs not drawn (legend: seeds drawn; diverged)" in title
    assert "4 diverged runs left out" in report.figures["efficiency_map"].texts[0].get_text().replace("\n", " ")
    with pytest.raises(ValueError, match="diverged run"):
        seed_band([Curve.of([0, 1], [0.0, np.nan])])
    close(report)


def test_the_report_page_names_diverged_runs_in_a_browser(diverged_store, tmp_path):
    """The page as a reader sees it in headless Chromium: the notes name the diverged seeds, the tables
    hold no NaN, every figure loads. The screenshot goes to AUXRL_SCREENSHOTS (or tmp_path)."""
    uri, _, _ = diverged_store
    if not (shutil.which("chromium") and shutil.which("chromedriver")):
        pytest.skip("no headless Chromium here (scripts/install-chromium)")
    webdriver = pytest.importorskip("selenium.webdriver")
    from selenium.webdriver.chrome.service import Service
    from selenium.webdriver.common.by import By

    out = tmp_path / "report"
    assert cli.main(["report", "nan", "--tracking-uri", uri, "--out", str(out)]) == 0
    options = webdriver.ChromeOptions()
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--window-size=1400,900",
                "--hide-scrollbars"):
        options.add_argument(arg)
    driver = webdriver.Chrome(service=Service(shutil.which("chromedriver")), options=options)
    try:
        driver.get((out / "index.html").as_uri())
        notes = [li.text for li in driver.find_elements(By.CSS_SELECTOR, "ul li")]
        assert any(n.startswith("4 of 7 runs diverged") for n in notes)
        assert any("fsp: 2 of 3 seeds diverged at steps 500, 700" in n for n in notes)
        cells = [td.text for td in driver.find_elements(By.TAG_NAME, "td")]
        assert "2 of 3 at steps 500, 700" in cells and all(shown(c) for c in cells)
        assert driver.execute_script("return [...document.images].every(i => i.complete && i.naturalWidth > 0)")
        height = driver.execute_script("return document.documentElement.scrollHeight")
        driver.execute_cdp_cmd("Emulation.setDeviceMetricsOverride",  # the whole page, not the window's height
                               {"width": 1400, "height": height, "deviceScaleFactor": 1, "mobile": False})
        shots = Path(os.environ.get("AUXRL_SCREENSHOTS", tmp_path))
        shots.mkdir(parents=True, exist_ok=True)
        driver.save_screenshot(str(shots / "report_diverged.png"))
    finally:
        driver.quit()


# Curves where the two SE80 readings differ (docs/scoring.md), smoothed by a trailing mean over 3:
# baseline (both seeds) raw max 100 at step 500, smoothed [0, 10, 20, 40, 60, 80, 73.3, 60, 40, 40, 40]: max 80.
SPIKY_BASE = np.array([0, 20, 40, 60, 80, 100, 40, 40, 40, 40, 40], dtype=float)
PLATEAU = np.array([0, 50, 70, 70, 70, 70, 70, 70, 70, 70, 70], dtype=float)  # smoothed: 0, 25, 40, 63.3, 70, ...
SPIKE = np.array([0, 100, 0, 0, 0, 0, 0, 0, 0, 0, 0], dtype=float)  # smoothed: 0, 50, 33.3, 33.3, 0, ...
READING_SPEC = "name: readings\ngrid: {env: [Pendulum-v1], algo: [td3], aux: [none, fsp], seed: [0, 1]}\n" \
               "train: {steps: 1000}\n"


@pytest.fixture
def readings_store(tmp_path):
    uri, client, exp_id, parent = new_grid(tmp_path, "readings", READING_SPEC)
    for seed in (0, 1):
        log_run(client, exp_id, parent, "Pendulum-v1", "none", seed, SPIKY_BASE)
    log_run(client, exp_id, parent, "Pendulum-v1", "fsp", 0, PLATEAU)
    log_run(client, exp_id, parent, "Pendulum-v1", "fsp", 1, SPIKE)
    return uri


@pytest.mark.parametrize(("reading", "expected"), [
    # raw: R0 0, Rmax 100, threshold 80. Baseline reaches it at step 400; PLATEAU never (max 70: 0.7),
    # SPIKE at step 100 (max 100: 1.0).
    ("raw", {"none": (0.4, 0.4, 1.0, 1.0), "fsp": (0.1, 0.1, 0.7, 1.0), "rmax": 100.0}),
    # smoothed (k = 3): R0 0, Rmax 80, threshold 64. Baseline reaches it at step 500 (80); PLATEAU at step 400
    # (70; max 70: 0.875), SPIKE never (max 50: 0.625).
    ("smoothed", {"none": (0.5, 0.5, 1.0, 1.0), "fsp": (0.4, 0.4, 0.625, 0.875), "rmax": 80.0}),
])
def test_the_se80_reference_reads_raw_or_smoothed_curves_as_computed_by_hand(readings_store, reading, expected):
    report = build(load_experiment("readings", tracking_uri=readings_store), smooth_k=3, reps=50,
                   se80_reference=reading)
    cells = {c.aux: c for c in report.cells}
    assert cells["none"].reference.r0 == 0.0 and cells["none"].reference.rmax == pytest.approx(expected["rmax"])
    for aux in ("none", "fsp"):
        numbers = next(r for r in report.numbers if r["aux"] == aux)
        se_best, se_worst, nm_worst, nm_best = expected[aux]
        assert (numbers["se80_best"], numbers["se80_worst"]) == pytest.approx((se_best, se_worst))
        assert (numbers["norm_max_return_worst"], numbers["norm_max_return_best"]) == pytest.approx((nm_worst, nm_best))
        assert numbers["se80_reached"] == (2 if aux == "none" else 1)
    assert sorted(cells["fsp"].norm) == pytest.approx(sorted(expected["fsp"][2:]))
    title = report.figures["efficiency_map"].texts[0].get_text().replace("\n", " ")
    assert f"scores read from the {reading} curves" in title
    assert ("trailing mean over 3 evaluations" in report.reading) == (reading == "smoothed")
    assert ("evaluations as logged" in report.reading) == (reading == "raw")
    close(report)


def test_auxrl_report_se80_reference_is_said_on_the_page_and_refused_when_unknown(readings_store, tmp_path, capsys):
    import csv

    for reading, se80 in (("raw", "0.1"), ("smoothed", "0.4")):
        out = tmp_path / reading
        args = ["report", "readings", "--tracking-uri", readings_store, "--out", str(out), "--no-attach"]
        assert cli.main([*args, "--se80-reference", reading] if reading != "raw" else args) == 0  # raw: the default
        assert f"scores read from the {reading} curves" in capsys.readouterr().out
        with (out / "table.csv").open() as f:
            fsp = next(r for r in csv.DictReader(f) if r["aux"] == "fsp")
        assert fsp["se80_best"] == se80
        page = (out / "index.html").read_text()
        assert f"Scores read from the {reading} curves." in page
        assert f"<dt>Scores read from</dt><dd>{reading}: R0, Rmax, each run&#x27;s maximum" in page
    with pytest.raises(SystemExit) as err:
        cli.main(["report", "readings", "--tracking-uri", readings_store, "--se80-reference", "mean"])
    assert err.value.code == 2 and "invalid choice: 'mean' (choose from 'raw', 'smoothed')" in capsys.readouterr().err
    with pytest.raises(ValueError, match="se80_reference: choose from raw, smoothed"):
        build(load_experiment("readings", tracking_uri=readings_store), se80_reference="mean")


def test_machine_and_code_section_names_cpu_isa_precision_and_commit(tmp_path):
    """Runs carry params cpu_model / cpu_isa / precision_used (the trial's) and the tag auxrl.commit (the
    submitting code's); the report groups runs by them, and says 'not recorded' for a run that predates them."""
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    client = MlflowClient(tracking_uri=uri)
    exp_id = client.create_experiment("machines")
    parent = client.create_run(exp_id, tags={"auxrl.kind": "grid"}).info.run_id
    sha = "0123456789abcdef0123456789abcdef01234567"
    for seed, aux in ((0, "none"), (1, "none"), (0, "fsp")):
        log_run(client, exp_id, parent, "Pendulum-v1", aux, seed, BASE, tags={"auxrl.commit": sha})
    log_run(client, exp_id, parent, "Pendulum-v1", "fsp", 1, BASE)  # an older run: nothing recorded
    runs = {r.info.run_id: r for r in client.search_runs([exp_id])}
    for run_id, run in runs.items():
        if run.data.tags.get("auxrl.commit"):
            for name, value in (("cpu_model", "AMD EPYC 7B13"), ("cpu_isa", "avx512_bf16"), ("precision_used", "bf16")):
                client.log_param(run_id, name, value)
    report = build(load_experiment("machines", tracking_uri=uri), reps=50)
    assert report.machines == [
        {"CPU": "AMD EPYC 7B13", "bf16 ISA": "avx512_bf16", "precision": "bf16", "code commit": sha, "runs": 3},
        {"CPU": "not recorded", "bf16 ISA": "not recorded", "precision": "not recorded", "code commit": "not recorded",
         "runs": 1}]
    out = tmp_path / "out"
    from dashboards.report import write

    write(report, out)
    page = (out / "index.html").read_text()
    assert "<h2>Machine and code</h2>" in page and f"<td>{sha}</td>" in page and "<td>AMD EPYC 7B13</td>" in page
    assert "| AMD EPYC 7B13 | avx512_bf16 | bf16 |" in (out / "machine.md").read_text()


def test_every_efficiency_map_legend_entry_has_its_marker_inside_the_axes(tmp_path):
    """SE80 at 0 and at 1 for the tasks shifted furthest left (TD3) and right (SAC, a combination the furthest):
    each legend entry's marker is drawn inside its panel (a marker pushed past the axes' edge left its legend
    entry pointing at nothing)."""
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    client = MlflowClient(tracking_uri=uri)
    exp_id = client.create_experiment("edges")
    parent = client.create_run(exp_id, run_name="edges", tags={"auxrl.kind": "grid"}).info.run_id
    late = np.where(np.array(STEPS) == 1000, 100.0, 0.0)  # reaches the threshold at the last step: SE80 1.0
    for algo, aux, values in (("td3", "none", BASE), ("td3", "fsdp", 100 + BASE), ("sac", "none", BASE),
                              ("sac", "fsdp", late), ("sac", "fsp+rwp", late)):
        for seed in (0, 1):
            run = client.create_run(exp_id, tags={"auxrl.kind": "trial", "env": "Pendulum-v1", "algo": algo,
                                                  "aux": aux, "seed": str(seed), "her": "false",
                                                  "mlflow.parentRunId": parent}).info.run_id
            client.log_param(run, "steps", "1000")
            client.log_batch(run, metrics=[Metric("eval/return", float(v), 0, s) for s, v in zip(STEPS, values,
                                                                                                 strict=True)])
            client.set_terminated(run)
    report = build(load_experiment("edges", tracking_uri=uri), smooth_k=1, reps=50)
    ax, markers = map_markers(report)
    seen = {label: ax.bbox.x0 < x < ax.bbox.x1 and ax.bbox.y0 < y < ax.bbox.y1
            for label, (_, (x, y)) in markers.items()}
    assert seen == {"td3/baseline": True, "td3/fsdp": True, "sac/baseline": True, "sac/fsdp": True,
                    "sac/fsp+rwp": True}
    assert [t.get_text().split(" (n=")[0] for t in ax.get_legend().get_texts()
            if not t.get_text().startswith("x: ")] == list(seen)
    close(report)


def test_efficiency_map_markers_sit_at_their_values_unless_they_would_hide_another(tmp_path):
    """Only markers that would coincide are shifted on screen (and a note says so): the others sit at their
    SE80 and normalised max return, so the map reads as the table (a 200k HalfCheetah map drew every TD3
    task shifted left by up to 10 pt, fsdp's SE80 0.225 at about 0.18)."""
    uri, client, exp_id, parent = new_grid(tmp_path, "ties", "name: ties\ngrid: {env: [Pendulum-v1], algo: [td3], "
                                                          "aux: [none, rwp, fsp, fsdp], seed: [0, 1]}\n")
    ramps = {"none": BASE, "rwp": np.linspace(0, 120, 11), "fsp": np.minimum(2 * BASE, 150),
             "fsdp": np.minimum(2 * BASE, 150)}  # fsp and fsdp tie at (0.4, 1.5)
    for aux, values in ramps.items():
        for seed in (0, 1):
            log_run(client, exp_id, parent, "Pendulum-v1", aux, seed, values)
    report = build(load_experiment("ties", tracking_uri=uri), smooth_k=1, reps=50)
    ax, markers = map_markers(report)
    assert {label: round(float(data[0]), 2) for label, (data, _) in markers.items()} == \
        {"td3/baseline": 0.8, "td3/rwp": 0.7, "td3/fsp": 0.4, "td3/fsdp": 0.4}
    drift = {label: (shown - ax.transData.transform(data))[0] for label, (data, shown) in markers.items()}
    assert drift["td3/baseline"] == 0 and drift["td3/rwp"] == 0
    assert drift["td3/fsdp"] < drift["td3/fsp"] < 0  # shifted apart, TD3 to the left, a step per task
    shifted = [n for n in report.notes if "marker shifted" in n]
    assert [n.split(":")[0] for n in shifted] == ["Pendulum-v1 / td3 / fsp", "Pendulum-v1 / td3 / fsdp"], shifted
    close(report)


def map_markers(report) -> tuple:
    """The efficiency map's (one) axes and each marker's label -> (its data point, where it is drawn on screen)."""
    fig = report.figures["efficiency_map"]
    fig.canvas.draw()
    (ax,) = fig.axes
    markers = {}
    for container in ax.containers:
        marker = container.lines[0]
        data = np.array([marker.get_xdata()[0], marker.get_ydata()[0]])
        markers[container.get_label().split(" (n=")[0]] = (data, marker.get_transform().transform(data))
    return ax, markers


def test_each_table_row_names_its_runs_and_the_page_links_them(store, tmp_path):
    """Table rows give seed:run-id (table.csv the whole ids); index.html links each run and the row's compare
    page (kept in MLflow's ML workflow), absolute where a tracking server is known, else by data-path for the
    script that makes them absolute inside MLflow's artifact viewer."""
    from dashboards.report import write

    uri, _, _ = store
    record = load_experiment("synth", tracking_uri=uri)
    report = build(record, smooth_k=1, reps=50)
    runs = {(r.env, r.aux, r.seed): r.run_id for r in record.runs}
    row = {(r["env"], r["aux"]): r for r in report.table_rows}[("Pendulum-v1", "fsp")]
    assert row["runs (seed:run id)"] == f"s0:{runs['Pendulum-v1', 'fsp', 0][:8]} s1:{runs['Pendulum-v1', 'fsp', 1][:8]}"
    numbers = {(r["env"], r["aux"]): r for r in report.numbers}[("Pendulum-v1", "fsp")]
    assert numbers["run_ids"] == f"{runs['Pendulum-v1', 'fsp', 0]} {runs['Pendulum-v1', 'fsp', 1]}"
    write(report, tmp_path / "local")
    page = (tmp_path / "local" / "index.html").read_text()
    exp = record.experiment_id
    assert f"data-path='/#/experiments/{exp}/runs/{runs['Pendulum-v1', 'fsp', 0]}?workflowType=machine_learning'" \
        in page
    assert "href=" not in page.split("<h2>Per environment")[1].split("</table>")[0]  # SQLite: no address known
    report.ui_base = "http://mlflow.example:5000"
    write(report, tmp_path / "served")
    page = (tmp_path / "served" / "index.html").read_text()
    assert f"href='http://mlflow.example:5000/#/experiments/{exp}/runs/{runs['Pendulum-v1', 'fsp', 0]}" in page
    assert "href='http://mlflow.example:5000/#/compare-runs?runs=" in page
    close(report)


def test_the_ui_address_of_a_record_never_carries_a_login():
    from orchestrator.tracking.readback import ExperimentRecord

    def base(uri):
        return ExperimentRecord("x", [], None, None, tracking_uri=uri).ui_base

    assert base("http://admin:secret@mlflow.example:5000/") == "http://mlflow.example:5000"
    assert base("https://mlflow.example/prefix/") == "https://mlflow.example/prefix"
    assert base("sqlite:////tmp/mlflow.db") is None


def test_the_aux_loss_figure_draws_each_task_loss_over_the_loss_of_predicting_the_mean(tmp_path):
    """rwp on a constant reward learns nothing beyond the mean: its curve sits at 1; fsp at a tenth. A task
    whose runs predate aux/target_var is drawn as logged, and its legend says so; the baseline is not drawn."""
    uri, client, exp_id, parent = new_grid(tmp_path, "auxloss", SPEC)
    log_run(client, exp_id, parent, "Pendulum-v1", "none", 0, BASE)
    now = int(time.time() * 1000)
    for aux, loss, spread in (("fsp", 0.02, 0.2), ("rwp", 0.5, 0.5)):
        log_run(client, exp_id, parent, "Pendulum-v1", aux, 0, BASE)
        run = client.search_runs([exp_id], f"tags.aux = '{aux}'")[0].info.run_id
        client.log_batch(run, metrics=[Metric(name, value, now, step) for step in (100, 200, 300)
                                       for name, value in (("aux/loss", loss), ("aux/target_var", spread))])
    report = build(load_experiment("auxloss", tracking_uri=uri), smooth_k=1, reps=50)
    fig = report.figures["aux_loss_td3"]
    lines = {line.get_label(): line.get_ydata().tolist() for line in fig.axes[0].get_lines()
             if not line.get_label().startswith("_")}
    assert lines == {"fsp (1)": pytest.approx([0.1] * 3), "rwp (1)": pytest.approx([1.0] * 3)}
    assert fig.axes[0].get_yscale() == "log"
    close(report)
    log_run(client, exp_id, parent, "Hopper-v5", "fsp", 0, BASE)  # recorded before aux/target_var existed
    hopper = client.search_runs([exp_id], "tags.env = 'Hopper-v5'")[0].info.run_id
    client.log_batch(hopper, metrics=[Metric("aux/loss", 0.3, now, step) for step in (100, 200)])
    report = build(load_experiment("auxloss", tracking_uri=uri), smooth_k=1, reps=50)
    panels = {ax.get_title(): ax for ax in report.figures["aux_loss_td3"].axes}
    assert [line.get_label() for line in panels["Hopper-v5"].get_lines()] == ["fsp (1), MSE as logged"]
    assert panels["Hopper-v5"].get_lines()[0].get_ydata().tolist() == pytest.approx([0.3, 0.3])
    close(report)


def test_a_precision_fallback_is_said_where_the_precision_is_shown(tmp_path):
    """precision auto that refused bf16 (its self-check failed) trained in fp32: the Machine and code table
    says fp32 and why, not a plain fp32 beside runs that chose it."""
    uri, client, exp_id, parent = new_grid(tmp_path, "fallback", SPEC)
    log_run(client, exp_id, parent, "Pendulum-v1", "none", 0, BASE,
            tags={"precision_fallback": "bf16 self-check failed on Intel Xeon: critic_loss is nan in bf16"})
    run = client.search_runs([exp_id], "tags.aux = 'none'")[0].info.run_id
    client.log_param(run, "precision_used", "fp32")
    report = build(load_experiment("fallback", tracking_uri=uri), reps=50)
    assert report.machines[0]["precision"] == \
        "fp32 (bf16 refused: bf16 self-check failed on Intel Xeon: critic_loss is nan in bf16)"
    close(report)


def test_intervals_need_three_seeds_and_pooled_rows_say_what_they_pool():
    """The aggregate across environments: an interval only from 3 or more seeds per cell (2 seeds' bootstrap
    has 3 distinct resamples: its "95% CI" is the seeds themselves); each row says what it pools, and with two
    algorithms a set of rows per algorithm follows the pooled ones."""
    from orchestrator.tracking.readback import ExperimentRecord, RunRecord

    def run(algo: str, aux: str, seed: int, top: float) -> RunRecord:
        return RunRecord(run_id=f"{algo}{aux}{seed}", env="Pendulum-v1", algo=algo, aux=aux, seed=seed, her=False,
                         status="FINISHED", total_steps=1000, metric="eval/return",
                         curve=Curve.of(STEPS, np.linspace(0, top, len(STEPS))))

    runs = [run(algo, aux, seed, (100 if aux == "none" else 150) + 10 * seed)
            for algo, seeds in (("td3", (0, 1, 2)), ("sac", (0, 1))) for aux in ("none", "fsp") for seed in seeds]
    report = build(ExperimentRecord(experiment="x", runs=runs, parent_run_id=None, spec_text=None), reps=200)
    rows = {(r["pooled"], r["aux"]): r for r in aggregate_rows(report.aggregates)}
    assert list(dict.fromkeys(pooled for pooled, _ in rows)) == ["sac + td3 over 1 env", "sac over 1 env",
                                                                 "td3 over 1 env"]
    assert rows["sac + td3 over 1 env", "fsp"]["IQM 95% CI"] == "n=2 per cell: not an interval"  # SAC: 2 seeds
    assert rows["sac over 1 env", "fsp"]["P 95% CI"] == "n=2 per cell: not an interval"
    # and below 3 seeds a cell neither is a number to quote (P(improvement) 1.000 for 2 seeds a side, issue 49)
    assert rows["sac over 1 env", "fsp"]["P(improvement over baseline)"] == "too few seeds (n=2 per cell)"
    assert rows["sac + td3 over 1 env", "fsp"]["IQM norm max return"] == "too few seeds (n=2 per cell)"
    td3 = rows["td3 over 1 env", "fsp"]
    assert td3["IQM 95% CI"].startswith("[") and td3["P 95% CI"].startswith("[") and td3["runs"] == 3
    assert rows["td3 over 1 env", "none"]["P 95% CI"] == "-"
    close(report)


def test_curve_bands_span_min_max_or_the_standard_error_or_a_bootstrap_interval_of_the_mean():
    a, b, c = (Curve.of([0, 10], [v, v]) for v in (0.0, 3.0, 6.0))
    _, mean, low, high = seed_band([a, b, c])
    assert mean.tolist() == [3.0, 3.0] and (low.tolist(), high.tolist()) == ([0.0, 0.0], [6.0, 6.0])
    _, mean, low, high = seed_band([a, b, c], band="se")
    assert high.tolist() == pytest.approx([3.0 + 3.0 / np.sqrt(3)] * 2)  # sd 3 (ddof 1) over sqrt(3)
    _, mean, low, high = seed_band([a, b, c], band="ci")
    assert 0.0 <= low[0] < 3.0 < high[0] <= 6.0  # resampled means stay within the seeds' range
    _, mean, low, high = seed_band([a, b], band="ci")  # 2 seeds: no interval, the band collapses on the mean
    assert low.tolist() == high.tolist() == mean.tolist()
    with pytest.raises(ValueError, match="band: choose from minmax, se, ci"):
        seed_band([a], band="iqr")
