"""Every number a committed reproduction shows is recomputed from the repository: its report's curves.csv
and spec.yaml, read back and scored by the same code, give its table.csv and aggregate.csv again; a report
written before auxrl kept its curves says so on its page. And the round trip itself, on a real store."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

from commands import main as cli
from dashboards.raw_curves import CURVES_FILE, FORMAT_LINE, CurvesError, read_record, same_numbers
from dashboards.report import aggregate_rows, build, close, write
from orchestrator.tracking.readback import load_experiment
from tests.test_report import BASE, SPEC, log_run, new_grid

REPRODUCTIONS = Path(__file__).resolve().parents[1] / "docs" / "reproductions"
NOT_KEPT = "id='curves-not-kept'"


def _csv_rows(path: Path) -> list[dict]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def _as_written(rows: list[dict], tmp_path: Path) -> list[dict]:
    """Rows as the report's CSV writer leaves them on disk (text), so both sides compare alike. None (a group
    whose baseline is degenerate aggregates nothing: FetchSlide) stay none, as the report's empty CSV reads."""
    if not rows:
        return []
    path = tmp_path / "rows.csv"
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    return _csv_rows(path)


def exports_of(directory: Path) -> list[Path]:
    """The exports a reproduction carries (``exports/<part>``, auxrl export): every run and metric it ran."""
    from orchestrator.tracking.portable import is_export

    folder = directory / "exports"
    return sorted(p for p in folder.iterdir() if is_export(p)) if folder.is_dir() else []


def record_of(directory: Path, tmp_path: Path):
    """What the page's numbers are computed from: its exports, imported into a store of this test's own, where it
    carries them (every run and metric, each seed once, as auxrl report reads a store); else its curves.csv."""
    exports = exports_of(directory)
    if not exports:
        return read_record(directory)
    from orchestrator.tracking.imports import as_exported, imported_store
    from orchestrator.tracking.portable import read_export

    store = tmp_path / "store"
    store.mkdir(exist_ok=True)
    uri = imported_store(exports, store)
    return as_exported(load_experiment(read_export(exports[0]).grid, tracking_uri=uri), uri)


def recomputed(directory: Path, tmp_path: Path) -> list[str]:
    """Where a report directory's committed tables differ from what its exports (else its curves) give (empty:
    they agree)."""
    report = build(record_of(directory, tmp_path))  # the defaults auxrl report used: raw reading, 2,000 resamples
    try:
        table = _as_written(report.numbers, tmp_path)
        agg = _as_written(aggregate_rows(report.aggregates), tmp_path)
    finally:
        close(report)
    return ([f"table.csv {line}" for line in same_numbers(_csv_rows(directory / "table.csv"), table)]
            + [f"aggregate.csv {line}" for line in same_numbers(_csv_rows(directory / "aggregate.csv"), agg)])


def committed() -> list[Path]:
    return sorted(p for p in REPRODUCTIONS.iterdir() if (p / "table.csv").is_file())


@pytest.mark.parametrize("directory", committed(), ids=lambda p: p.name)
def test_each_committed_reproduction_is_recomputed_from_its_curves_or_says_they_were_not_kept(directory, tmp_path):
    if exports_of(directory) or (directory / CURVES_FILE).is_file():
        assert recomputed(directory, tmp_path) == []
        assert NOT_KEPT not in (directory / "index.html").read_text()
    else:  # its store was lost before reports kept their curves: the page must say its numbers cannot be checked
        page = (directory / "index.html").read_text()
        assert NOT_KEPT in page and "cannot be recomputed" in page, f"{directory.name}: no curves and no note"


def test_a_report_redrawn_from_its_curves_has_the_same_numbers_as_from_mlflow(tmp_path):
    uri, client, exp_id, parent = new_grid(tmp_path, "synth", SPEC)
    for seed in (0, 1):
        log_run(client, exp_id, parent, "Pendulum-v1", "none", seed, BASE)
    log_run(client, exp_id, parent, "Pendulum-v1", "fsp", 0, 2 * BASE)
    log_run(client, exp_id, parent, "Pendulum-v1", "fsp", 1, 0.5 * BASE)
    log_run(client, exp_id, parent, "Hopper-v5", "fsp", 0, BASE[:6], status="RUNNING")  # partial: kept as it is
    client.set_tag(client.search_runs([exp_id], "tags.aux = 'fsp'")[0].info.run_id, "auxrl.commit", "abc123")
    record = load_experiment("synth", tracking_uri=uri)
    first = build(record, smooth_k=1, reps=200)
    out = tmp_path / "report"
    written = write(first, out, record=record)
    assert {out / "curves.csv", out / "spec.yaml"} <= set(written)
    assert (out / "curves.csv").read_text().splitlines()[0] == FORMAT_LINE
    again = read_record(out, "synth")
    assert sorted((r.run_id, r.status, r.total_steps, r.metric, r.machine) for r in again.runs) == \
        sorted((r.run_id, r.status, r.total_steps, r.metric, r.machine) for r in record.runs)
    assert again.expected == record.expected
    second = build(again, smooth_k=1, reps=200)
    assert same_numbers(_as_written(first.numbers, tmp_path), _as_written(second.numbers, tmp_path)) == []
    assert aggregate_rows(first.aggregates) == aggregate_rows(second.aggregates)
    assert first.machines == second.machines and first.notes == second.notes
    close(first), close(second)
    # the same through the command a reader runs on a committed report directory
    assert cli.main(["report", "synth", "--curves", str(out), "--out", str(tmp_path / "again"), "--smooth", "1"]) == 0
    assert (tmp_path / "again" / "curves.csv").read_text() == (out / "curves.csv").read_text()
    assert _csv_rows(tmp_path / "again" / "table.csv") == _csv_rows(out / "table.csv")
    # the recompute check is not blind: a changed number in the table is found
    rows = _csv_rows(out / "table.csv")
    rows[0]["norm_max_return_mean"] = str(float(rows[0]["norm_max_return_mean"] or 0) + 0.001)
    with (out / "table.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    assert any("norm_max_return_mean" in line for line in recomputed(out, tmp_path))


def test_a_curves_file_of_another_format_is_refused_in_one_line(tmp_path):
    (tmp_path / CURVES_FILE).write_text("run_id,step,value\nabc,0,1.0\n")
    with pytest.raises(CurvesError, match="not an auxrl curves file of format 1"):
        read_record(tmp_path)
    with pytest.raises(CurvesError, match=r"no curves\.csv"):
        read_record(tmp_path / "elsewhere")


def test_every_file_of_a_committed_export_is_in_the_repository():
    """A clean clone holds what an export's manifest lists: no ignore rule hides part of it (a `runs/` rule once
    kept every run file of the Pendulum exports out of the commit, and only CI's clean clone found it)."""
    import json
    import subprocess

    root = REPRODUCTIONS.parents[1]
    listed = [str((part / name).relative_to(root)) for directory in committed() for part in exports_of(directory)
              for name in [*json.loads((part / "auxrl-export.json").read_text())["files"], "auxrl-export.json"]]
    if not listed or not (root / ".git").exists():
        pytest.skip("no committed export, or not a git checkout")
    ignored = subprocess.run(["git", "check-ignore", "--no-index", *listed], cwd=root, capture_output=True, text=True)
    assert ignored.returncode in (0, 1), ignored.stderr  # 1: none ignored; anything else: git could not say
    assert ignored.stdout.split() == [], "ignored by .gitignore, so never committed"
