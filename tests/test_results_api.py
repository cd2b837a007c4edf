"""``from auxrl import results`` (issue 49, item 6): a grid's scores, answer, runs and curves as DataFrames, counted
and scored as the report counts and scores them, from export folders or a store: here the committed Pendulum
reproduction, whose table.csv `auxrl report` wrote, against what the API gives from its exports."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import pytest

from auxrl import results
from orchestrator.rules.errors import UserError
from orchestrator.tracking.imports import import_exports

ROOT = Path(__file__).resolve().parents[1]
REPRO = ROOT / "docs" / "reproductions" / "pendulum_cpu"
EXPORTS = sorted(str(p) for p in (REPRO / "exports").iterdir())
NUMBERS = ("se80_mean", "se80_worst", "se80_best", "norm_max_return_mean", "norm_max_return_worst",
           "norm_max_return_best", "best_eval_mean", "final_mean")


def _same(a, b) -> bool:
    """A CSV's text against the DataFrame's number: both empty, or equal to the CSV's printed precision."""
    if a in ("", None) or (isinstance(b, float) and math.isnan(b)) or b is None:
        return a in ("", None) and (b is None or (isinstance(b, float) and math.isnan(b)))
    return float(a) == pytest.approx(float(b), rel=1e-12, abs=1e-12)


def test_scores_from_the_exports_are_the_committed_reports_table_number_for_number():
    table = list(csv.DictReader((REPRO / "table.csv").open()))
    scores = results.scores("pendulum_cpu", exports=EXPORTS)
    assert len(scores) == len(table) == 8
    by_cell = {(r["env"], r["algo"], r["her"], r["aux"]): r for r in scores.to_dict("records")}
    for row in table:
        ours = by_cell[row["env"], row["algo"], row["her"], row["aux"]]
        for column in (*NUMBERS, "scored", "se80_reached", "runs", "diverged"):
            assert _same(row[column], ours[column]), (row["aux"], column, row[column], ours[column])
    assert isinstance(scores.attrs["notes"], list)


def test_a_store_and_its_exports_give_the_same_results_and_runs_curves_and_answer_agree(tmp_path):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    import_exports(EXPORTS, tracking_uri=uri)
    record = results.record("pendulum_cpu", tracking_uri=uri)
    from_store = results.scores("pendulum_cpu", of=record).drop(columns="run_ids")  # the store's own run ids
    assert from_store.equals(results.scores("pendulum_cpu", exports=EXPORTS).drop(columns="run_ids"))

    runs = results.runs("pendulum_cpu", of=record)
    assert len(runs) == 16 and runs.groupby(["algo", "aux"]).seed.nunique().eq(2).all()  # each seed once
    assert set(runs.status) == {"FINISHED"} and not runs.diverged.any()
    scores = results.scores("pendulum_cpu", of=record).set_index(["algo", "aux"])
    means = runs.groupby(["algo", "aux"]).norm_max_return.mean()
    for key, value in means.items():
        assert value == pytest.approx(scores.loc[key, "norm_max_return_mean"])

    curves = results.curves("pendulum_cpu", of=record)
    assert set(curves.run_id) == set(runs.run_id) and set(curves.metric) == {"eval/return"}
    best = curves.groupby("run_id").value.max()
    assert dict(best) == pytest.approx(dict(zip(runs.run_id, runs.best_eval, strict=True)))

    answer = results.answer("pendulum_cpu", of=record)
    base = answer[answer.aux == "none"]
    assert base.norm_max_return_minus_baseline.isna().all()  # the reference, shown once, not as +0.000
    fsp = answer[(answer.aux == "fsp") & (answer.algo == "td3")].iloc[0]
    td3 = scores.loc["td3"]
    assert fsp.norm_max_return_minus_baseline == pytest.approx(td3.loc["fsp", "norm_max_return_mean"]
                                                               - td3.loc["none", "norm_max_return_mean"])
    assert fsp.norm_max_return_minus_baseline_low is None  # 2 seeds a side: no interval
    assert "too few seeds for an interval" in fsp.in_words


def test_exports_of_another_grid_are_refused_in_one_line():
    with pytest.raises(UserError, match="the exports hold grid pendulum_cpu, not 'other'"):
        results.scores("other", exports=EXPORTS)
