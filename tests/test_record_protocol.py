"""What a run records is the record protocol of the code that wrote the committed exports (issue 48): the record
protocol moved to workers/records.py, the built-in agents register as plugins do, and the recorders share one
base, and none of that changed a name. A real grid on a real local Ray and SQLite store, exported as `auxrl export`
writes it, against the Pendulum exports commit c20ff9c wrote (docs/reproductions/pendulum_cpu/exports): the same
params, tags and metric names per cell; and its spec's digest is the one those exports carry."""

from __future__ import annotations

import csv
import json
from pathlib import Path

from orchestrator.driver import submit
from orchestrator.rules.spec import load_spec
from orchestrator.tracking.portable import export_grid
from tests.test_grid import write_spec

ROOT = Path(__file__).resolve().parents[1]
COMMITTED = ROOT / "docs" / "reproductions" / "pendulum_cpu"
# Where a run of this test may differ from the committed ones without the protocol differing: the shard it ran in
# (these ran whole), a checkout with uncommitted files, a CPU on which bf16 was refused; a score is logged only
# where the group's baseline is complete in the part (a shard's runs were scored or not by where their seeds ran),
# with the tags scoring adds (``se80_note`` on a run whose SE80 is 0, new since those exports: issue 49).
MAY_DIFFER = {"auxrl.shard", "auxrl.commit_dirty", "precision_fallback", "se80", "norm_max_return", "auxrl.scored",
              "auxrl.score_metric", "se80_reached", "se80_note"}


def _runs(folder: Path) -> dict[tuple[str, str, str], dict]:
    """An export's runs by (kind, algo, aux): their param names, tag names and metric names."""
    out: dict[tuple[str, str, str], dict] = {}
    for path in sorted((folder / "runs").glob("*.json")):
        run = json.loads(path.read_text())
        tags = run["tags"]
        with open(path.with_name(path.name.removesuffix(".json") + ".metrics.csv"), newline="") as f:
            metrics = {row["key"] for row in csv.DictReader(f)}
        key = (tags.get("auxrl.kind", ""), tags.get("algo", ""), tags.get("aux", ""))
        seen = out.setdefault(key, {"params": set(), "tags": set(), "metrics": set()})
        seen["params"] |= set(run["params"]) - MAY_DIFFER
        seen["tags"] |= set(tags) - MAY_DIFFER
        seen["metrics"] |= metrics - MAY_DIFFER
    return out


def test_a_grid_records_what_the_committed_exports_hold_name_for_name(tmp_path, local_ray):
    spec = (COMMITTED / "spec.yaml").read_text()
    small = spec.replace("aux: [none, rwp, fsp, fsdp]", "aux: [none, fsp]").replace("seed: [0, 1]", "seed: [0]")
    small = small.replace("train: {steps: 10000, eval_every: 500}",
                          "train: {steps: 2000, eval_every: 1000, eval_episodes: 1, pretrain_steps: 20}")
    small = small.replace("execution: {max_concurrent: 2}\n", "")  # write_spec gives it this test's storage
    assert small.count("[none, fsp]") == 1 and "steps: 2000" in small and "execution" not in small
    path = write_spec(tmp_path, small)
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    assert submit(load_spec(path), path.read_text(), tracking_uri=uri, progress=False).failed == 0
    export_grid("pendulum_cpu", tmp_path / "export", tracking_uri=uri)

    committed: dict[tuple[str, str, str], dict] = {}
    for part in sorted((COMMITTED / "exports").iterdir()):
        for key, names in _runs(part).items():
            for what, found in names.items():
                committed.setdefault(key, {}).setdefault(what, set()).update(found)
    ours = _runs(tmp_path / "export")
    assert set(ours) <= set(committed) and ("trial", "sac", "fsp") in ours and ("grid", "", "") in ours
    for key, names in ours.items():
        for what in ("params", "tags", "metrics"):
            assert names[what] == committed[key][what], (key, what, names[what] ^ committed[key][what])

    # The whole spec's digest is what the committed parts were recorded under: a spec read today identifies the
    # same grid (the built-in agents' blocks, presets and added fields moved into their registrations).
    manifest = json.loads((COMMITTED / "exports" / "shard-1-of-2" / "auxrl-export.json").read_text())
    assert load_spec(COMMITTED / "spec.yaml").digest() == manifest["spec_digest"] == "2f0cfc52ae29"
