"""A grid in shards, for real: three parts of one spec into one real ``mlflow server`` (one alone, then two at
once, each its own ``auxrl submit`` with its own local Ray), counted there as one grid; a part run again adds
nothing; the grid exported, imported into empty stores (twice, and into a read-only login), reported the same.
And the partition: the same on every CPU kind, balanced on the paper's grid; bad values refused in one line."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient

from orchestrator.rules import costs
from orchestrator.rules.shards import Shard, ShardError, part_prices, partition, price
from orchestrator.rules.spec import load_spec
from tests.servers import MlflowServer
from workers.records import COUNTED_TAG, IMPORTED_FROM_TAG, KIND_TAG, SHARD_TAG, SPEC_DIGEST_TAG

ROOT = Path(__file__).resolve().parents[1]
SPEC = """name: shardgrid
grid: {env: [Pendulum-v1], algo: [td3], aux: [none, fsp], seed: [0, 1, 2]}
train: {steps: 600, eval_every: 200, eval_episodes: 2, warmup_steps: 200, log_every: 200}
ofenet: {layers: 2, units: 4}
execution: {max_concurrent: 2, storage_path: STORAGE}
"""


def auxrl(*args, cwd, env=None, timeout=600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "commands", *args], cwd=cwd, capture_output=True, text=True,
                          env=env, timeout=timeout)


def start(*args, cwd, env=None) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "commands", *args], cwd=cwd, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env)


# --- the partition --------------------------------------------------------------------------------------------


def test_the_partition_is_the_same_on_every_cpu_kind_and_balanced_on_the_paper_grid(monkeypatch):
    trials = load_spec(ROOT / "experiments" / "paper.yaml").trials()
    here = {n: partition(trials, n) for n in (8, 24, 240)}
    for kind in [measured.kind for measured in costs.RATES] + ["Some CPU / none"]:
        monkeypatch.setattr(costs, "cpu_kind", lambda *a, kind=kind: kind)
        assert {n: partition(trials, n) for n in here} == here, kind
    for n, parts in here.items():
        keys = [k for part in parts for k in part]
        assert sorted(keys) == sorted(c.key for c in trials)  # every trial in exactly one part
        prices = part_prices(trials, n)
        mean = sum(prices) / n
        longest = max(map(price, trials))
        # LPT's bound: within 1.25x of the mean where a part can hold several trials; at N = 240 (one trial a
        # part) no split can do better than the longest trial alone, and LPT gives exactly that.
        assert max(prices) <= max(1.25 * mean, longest) * (1 + 1e-9), (n, max(prices) / mean)
        if n < len(trials) / 4:
            assert max(prices) <= 1.25 * mean, (n, max(prices) / mean)
    assert all(len(part) == 1 for part in here[240])


def test_a_shard_value_that_names_no_part_is_one_line_with_nothing_recorded(tmp_path):
    spec = tmp_path / "spec.yaml"
    spec.write_text(SPEC.replace("STORAGE", str(tmp_path / "ray")))
    uri = f"sqlite:///{tmp_path / 'store.db'}"
    for value, said in (("0/4", "K counts from 1 to N=4"), ("5/4", "K counts from 1 to N=4"),
                        ("a/b", "give K/N"), ("3", "give K/N"), ("1/0", "N must be at least 1")):
        with pytest.raises(ShardError, match=said):
            Shard.parse(value)
        done = auxrl("submit", str(spec), "--shard", value, "--tracking-uri", uri, cwd=tmp_path)
        assert done.returncode == 2 and said in done.stderr and "Traceback" not in done.stderr, done.stderr
        assert len(done.stderr.strip().splitlines()) == 1, done.stderr
    done = auxrl("submit", str(spec), "--shards", "3", "--tracking-uri", uri, cwd=tmp_path)
    assert done.returncode == 2 and "--shards N prints the parts of a --dry-run" in done.stderr, done.stderr
    # A grid started in 3 parts here (the Tune state of part 1/3), resumed as a part of 4: said so.
    (tmp_path / "ray" / "shardgrid.shard-1-of-3").mkdir(parents=True)
    (tmp_path / "ray" / "shardgrid.shard-1-of-3" / "tuner.pkl").write_bytes(b"")
    done = auxrl("submit", str(spec), "--shard", "2/4", "--resume", "--tracking-uri", uri, cwd=tmp_path)
    assert done.returncode == 2 and "was started in 3 parts" in done.stderr and "--shard K/3" in done.stderr, \
        done.stderr
    done = auxrl("submit", str(spec), "--resume", "--tracking-uri", uri, cwd=tmp_path)
    assert done.returncode == 2 and "was started in 3 parts" in done.stderr, done.stderr
    assert not (tmp_path / "store.db").exists()  # nothing recorded


def test_the_dry_run_prints_each_part_and_one_part_alone(tmp_path):
    spec = tmp_path / "spec.yaml"
    spec.write_text(SPEC.replace("STORAGE", str(tmp_path / "ray")))
    env = {**os.environ, "MLFLOW_TRACKING_URI": f"sqlite:///{tmp_path / 'none.db'}"}
    done = auxrl("submit", str(spec), "--dry-run", "--shards", "3", cwd=tmp_path, env=env)
    assert done.returncode == 0, done.stderr
    rows = [line.split() for line in done.stdout.splitlines() if line.strip().startswith(("1/3", "2/3", "3/3"))]
    assert [r[0] for r in rows] == ["1/3", "2/3", "3/3"] and sum(int(r[1]) for r in rows) == 6
    assert "6 trials in 3 shards" in done.stdout
    one = auxrl("submit", str(spec), "--dry-run", "--shard", "2/3", "--trials", cwd=tmp_path, env=env)
    assert one.returncode == 0, one.stderr
    assert "shard 2/3 of grid shardgrid: 2 of its 6 trials" in one.stdout and "\n2 trials," in one.stdout


# --- shards into one server, exported and imported ------------------------------------------------------------


@pytest.fixture(scope="module")
def sharded(tmp_path_factory):
    """The test grid's three parts into one real mlflow server: part 1 alone, then parts 2 and 3 at once."""
    root = tmp_path_factory.mktemp("sharded")
    spec = root / "spec.yaml"
    spec.write_text(SPEC.replace("STORAGE", str(root / "ray")))
    with MlflowServer(root) as server:
        env = {**os.environ, "MLFLOW_TRACKING_URI": server.uri}
        first = auxrl("submit", str(spec), "--shard", "1/3", "--no-progress", cwd=root, env=env)
        assert first.returncode == 0, first.stderr[-3000:]
        both = [start("submit", str(spec), "--shard", f"{k}/3", "--no-progress", cwd=root, env=env) for k in (2, 3)]
        for proc in both:
            _out, err = proc.communicate(timeout=600)
            assert proc.returncode == 0, err[-3000:]
        yield root, spec, server, env


def trial_runs(client: MlflowClient, experiment: str = "shardgrid"):
    exp = client.get_experiment_by_name(experiment)
    runs = client.search_runs([exp.experiment_id], max_results=1000)
    return [r for r in runs if r.data.tags.get(KIND_TAG) == "trial"], [r for r in runs
                                                                        if r.data.tags.get(KIND_TAG) == "grid"]


def test_three_shards_into_one_server_are_one_grid_and_a_shard_run_again_adds_nothing(sharded):
    root, spec, server, env = sharded
    client = MlflowClient(server.uri)
    trials, parents = trial_runs(client)
    assert sorted(p.data.tags[SHARD_TAG] for p in parents) == ["1/3", "2/3", "3/3"]
    assert len({p.data.tags[SPEC_DIGEST_TAG] for p in parents}) == 1
    keys = sorted(r.data.tags["auxrl.trial_key"] for r in trials)
    assert len(keys) == 6 and len(set(keys)) == 6  # each trial once, across the parts
    assert all(r.info.status == "FINISHED" and r.data.tags[COUNTED_TAG] == "true" for r in trials)
    # No part holds all three baseline seeds: none scores its runs against the seed or two it has (status and the
    # report score the pooled grid).
    assert not any("norm_max_return" in r.data.metrics or "auxrl.scored" in r.data.tags for r in trials)
    status = auxrl("status", "shardgrid", cwd=root, env=env)
    assert status.returncode == 0, status.stderr
    assert "6 finished, 0 running, 0 failed, 0 stopped, 0 diverged, 0 pending" in status.stdout, status.stdout
    # Part 2 again, afresh (its Tune state gone, as on another machine): nothing to run, nothing recorded.
    import shutil

    shutil.rmtree(root / "ray" / "shardgrid.shard-2-of-3")
    again = auxrl("submit", str(spec), "--shard", "2/3", "--no-progress", cwd=root, env=env)
    assert again.returncode == 0, again.stderr[-2000:]
    assert "2 of them earlier in this store (not run again)" in again.stdout, again.stdout
    assert len(trial_runs(client)[0]) == 6 and len(trial_runs(client)[1]) == 3


def report_files(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


def test_an_exported_sharded_grid_imports_once_and_reports_as_the_native_one(sharded, tmp_path, monkeypatch):
    root, _spec, _server, env = sharded
    folder = tmp_path / "export"
    done = auxrl("export", "shardgrid", "--to", str(folder), cwd=root, env=env)
    assert done.returncode == 0, done.stderr
    manifest = json.loads((folder / "auxrl-export.json").read_text())
    assert manifest["format"] == 1 and manifest["shards"] == ["1/3", "2/3", "3/3"]
    assert manifest["runs"] == {"grid": 3, "trial": 6}
    metrics = {line.split(",")[0] for f in folder.glob("runs/*.metrics.csv") for line in f.read_text().splitlines()[1:]}
    assert {"eval/return", "aux/loss", "aux/target_var", "train/critic_loss"} <= metrics  # every history
    one_shard = auxrl("export", "shardgrid", "--shard", "2/3", "--to", str(tmp_path / "part2"), cwd=root, env=env)
    assert one_shard.returncode == 0, one_shard.stderr
    assert json.loads((tmp_path / "part2" / "auxrl-export.json").read_text())["runs"] == {"grid": 1, "trial": 2}

    uri = f"sqlite:///{tmp_path / 'imported.db'}"
    reports = []
    for attempt in (1, 2):
        done = auxrl("import", str(folder), "--tracking-uri", uri, cwd=tmp_path)
        assert done.returncode == 0, done.stderr
        assert (f"{9 if attempt == 1 else 0} runs added, {0 if attempt == 1 else 9} already in the store"
                in done.stdout), done.stdout
        out = tmp_path / f"report{attempt}"
        rep = auxrl("report", "shardgrid", "--tracking-uri", uri, "--out", str(out), "--no-attach", cwd=tmp_path)
        assert rep.returncode == 0, rep.stderr
        reports.append(report_files(out))
    assert reports[0] == reports[1]  # byte for byte: importing twice changed nothing
    # A part imported on top of the whole (from another machine, say): already there, nothing added.
    done = auxrl("import", str(tmp_path / "part2"), "--tracking-uri", uri, cwd=tmp_path)
    assert "0 runs added, 3 already in the store" in done.stdout, done.stdout
    client = MlflowClient(uri)
    trials, parents = trial_runs(client)
    assert len(trials) == 6 and len(parents) == 3
    assert all(r.data.tags[COUNTED_TAG] == "true" and r.data.tags[IMPORTED_FROM_TAG] for r in trials)
    # The same numbers as the store that made them: the native report beside the imported one.
    native = tmp_path / "native"
    rep = auxrl("report", "shardgrid", "--out", str(native), "--no-attach", cwd=root, env=env)
    assert rep.returncode == 0, rep.stderr
    native_table, imported_table = (t.splitlines() for t in (
        (native / "table.csv").read_text(), (tmp_path / "report1" / "table.csv").read_text()))
    cut = native_table[0].split(",").index("run_ids")
    assert [r.split(",")[:cut] for r in native_table] == [r.split(",")[:cut] for r in imported_table]
    # MLflow's task views hold the imported runs as the native ones (auxrl.counted = 'true', one group).
    views = [k for k in client.get_experiment_by_name("shardgrid").tags if k.startswith("mlflow.")]
    assert any("view" in k.lower() for k in views), views
    # report --curves draws one report from several export folders (here the three parts, exported apart).
    parts = []
    for k in (1, 2, 3):
        part = tmp_path / f"shard{k}"
        assert auxrl("export", "shardgrid", "--shard", f"{k}/3", "--to", str(part), cwd=root, env=env).returncode == 0
        parts.append(str(part))
    merged = tmp_path / "merged"
    rep = auxrl("report", "shardgrid", "--curves", *parts, "--out", str(merged), cwd=tmp_path)
    assert rep.returncode == 0, rep.stderr
    merged_table = (merged / "table.csv").read_text().splitlines()
    assert [r.split(",")[:cut] for r in merged_table] == [r.split(",")[:cut] for r in native_table]


def test_an_export_cut_short_of_a_future_format_or_into_a_read_only_store_is_one_line(sharded, tmp_path,
                                                                                          monkeypatch):
    root, _spec, _server, env = sharded
    folder = tmp_path / "export"
    assert auxrl("export", "shardgrid", "--to", str(folder), cwd=root, env=env).returncode == 0
    uri = f"sqlite:///{tmp_path / 'target.db'}"

    def refused(path: Path, said: str) -> None:
        done = auxrl("import", str(path), "--tracking-uri", uri, cwd=tmp_path)
        assert done.returncode == 2 and said in done.stderr and "Traceback" not in done.stderr, done.stderr
        assert len(done.stderr.strip().splitlines()) == 1, done.stderr
        assert not (tmp_path / "target.db").exists()  # nothing recorded

    import shutil

    future = tmp_path / "future"
    shutil.copytree(folder, future)
    manifest = json.loads((future / "auxrl-export.json").read_text())
    (future / "auxrl-export.json").write_text(json.dumps({**manifest, "format": 2}))
    refused(future, "export format 2 is newer than this auxrl reads (1)")
    cut = tmp_path / "cut"
    shutil.copytree(folder, cut)
    victim = next(cut.glob("runs/*.metrics.csv"))
    victim.write_bytes(victim.read_bytes()[: victim.stat().st_size // 2])
    refused(cut, f"runs/{victim.name} differs from what was exported")
    gone = tmp_path / "gone"
    shutil.copytree(folder, gone)
    next(gone.glob("runs/*.json")).unlink()
    refused(gone, "is missing (the export was cut short or edited)")
    refused(tmp_path, "not an auxrl export")
    # Another grid of the same name in the target (a grid run of another spec digest): refused as a resume is.
    other_uri = f"sqlite:///{tmp_path / 'other.db'}"
    client = MlflowClient(other_uri)
    client.create_run(client.create_experiment("shardgrid"), tags={KIND_TAG: "grid", SPEC_DIGEST_TAG: "0123abcd"})
    done = auxrl("import", str(folder), "--tracking-uri", other_uri, cwd=tmp_path)
    assert done.returncode == 2 and "holds a different grid named 'shardgrid'" in done.stderr, done.stderr
    assert len(client.search_runs([client.get_experiment_by_name("shardgrid").experiment_id])) == 1


def test_an_import_into_a_store_whose_login_may_only_read_is_one_line_and_records_nothing(sharded, tmp_path,
                                                                                           monkeypatch):
    from mlflow.server.auth.client import AuthServiceClient

    root, _spec, _server, env = sharded
    folder = tmp_path / "export"
    assert auxrl("export", "shardgrid", "--to", str(folder), cwd=root, env=env).returncode == 0
    (tmp_path / "auth").mkdir()
    with MlflowServer(tmp_path / "auth", basic_auth=True) as target:
        monkeypatch.setenv("MLFLOW_TRACKING_USERNAME", target.admin[0])
        monkeypatch.setenv("MLFLOW_TRACKING_PASSWORD", target.admin[1])
        MlflowClient(target.uri).create_experiment("shardgrid")
        AuthServiceClient(target.uri).create_user("reader", "a-readers-password")
        reader = {**os.environ, "MLFLOW_TRACKING_USERNAME": "reader", "MLFLOW_TRACKING_PASSWORD": "a-readers-password"}
        done = auxrl("import", str(folder), "--tracking-uri", target.uri, cwd=tmp_path, env=reader)
        assert done.returncode == 2 and "Traceback" not in done.stderr, done.stderr
        assert "may only read" in done.stderr and len(done.stderr.strip().splitlines()) == 1, done.stderr
        experiment = MlflowClient(target.uri).get_experiment_by_name("shardgrid")
        assert MlflowClient(target.uri).search_runs([experiment.experiment_id]) == []


def test_long_grid_refuses_a_shard_that_names_no_part_before_making_a_worktree(tmp_path):
    env = {**os.environ, "AUXRL_RUNS": str(tmp_path / "runs")}
    for value in ("0/2", "3/2", "x"):
        done = subprocess.run([str(ROOT / "scripts" / "long-grid"), "start", "experiments/smoke.yaml",
                               "--shard", value], cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
        assert done.returncode == 2 and "give K/N" in done.stderr, done.stderr
    assert not (tmp_path / "runs").exists()


def test_sigterm_to_a_running_shard_stops_it_as_ctrl_c_does_and_it_resumes(tmp_path):
    """A batch scheduler's time limit sends SIGTERM: once Ray is up (ray.init puts its own handler in) the grid
    still stops cleanly, its running runs KILLED with how to resume, exit 130, and --resume finishes them."""
    import signal
    import time

    spec = tmp_path / "spec.yaml"
    spec.write_text(SPEC.replace("STORAGE", str(tmp_path / "ray")).replace("steps: 600", "steps: 4000"))
    uri = f"sqlite:///{tmp_path / 'store.db'}"
    proc = start("submit", str(spec), "--shard", "1/3", "--tracking-uri", uri, "--no-progress", cwd=tmp_path)
    client, deadline = MlflowClient(uri), time.monotonic() + 300
    while time.monotonic() < deadline:
        try:
            running = [r for r in trial_runs(client)[0] if r.info.status == "RUNNING" and r.data.metrics]
        except Exception:  # the store or the experiment not made yet
            running = []
        if running or proc.poll() is not None:
            break
        time.sleep(1)
    assert running, "no trial ran"
    proc.send_signal(signal.SIGTERM)
    _out, err = proc.communicate(timeout=180)
    assert proc.returncode == 130, err[-3000:]
    assert "--shard 1/3 --resume" in err and "Traceback" not in err, err[-3000:]
    trials, (parent,) = trial_runs(client)
    assert parent.info.status == "KILLED" and {r.info.status for r in trials} <= {"KILLED", "FINISHED"}
    done = auxrl("submit", str(spec), "--shard", "1/3", "--resume", "--tracking-uri", uri, "--no-progress",
                 cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    trials, _ = trial_runs(client)
    assert len(trials) == 2 and all(r.info.status == "FINISHED" for r in trials)


def synthetic_grid(tmp_path: Path, name: str = "synthgrid"):
    """A store holding one grid run (spec digest set) and two finished trial runs, written as auxrl writes them."""
    from tests.test_report import BASE, log_run, new_grid

    spec_text = SPEC.replace("shardgrid", name).replace("STORAGE", str(tmp_path / "ray"))
    uri, client, exp_id, parent = new_grid(tmp_path, name, spec_text)
    client.set_tag(parent, SPEC_DIGEST_TAG, "d1g3st")
    for seed in (0, 1):
        log_run(client, exp_id, parent, "Pendulum-v1", "none", seed, BASE)
    return uri, client, exp_id, parent


def test_an_import_again_takes_the_newer_record_of_a_run_that_went_on_and_refuses_a_crafted_export(tmp_path):
    from orchestrator.tracking.imports import import_exports
    from orchestrator.tracking.portable import ExportError, export_grid, read_export

    uri, client, exp_id, _parent = synthetic_grid(tmp_path)
    run = client.search_runs([exp_id], "tags.seed = '1'")[0]
    client.set_terminated(run.info.run_id, status="KILLED")  # exported while interrupted ...
    first = export_grid("synthgrid", tmp_path / "first", tracking_uri=uri)
    target = f"sqlite:///{tmp_path / 'target.db'}"
    (done,) = import_exports([first.folder], tracking_uri=target)
    assert (done.added, done.already, done.replaced) == (3, 0, 0)
    client.update_run(run.info.run_id, status="FINISHED")  # ... then resumed and finished
    client.set_terminated(run.info.run_id, status="FINISHED")
    again = export_grid("synthgrid", tmp_path / "again", tracking_uri=uri)
    (done,) = import_exports([again.folder], tracking_uri=target)
    assert (done.added, done.already, done.replaced) == (1, 2, 1), done
    copies = MlflowClient(target).search_runs([MlflowClient(target).get_experiment_by_name("synthgrid").experiment_id])
    assert sorted(r.info.status for r in copies if r.data.tags.get(KIND_TAG) == "trial") == ["FINISHED", "FINISHED"]
    # An export whose run file names another run (a crafted one, its checksums made to match): refused.
    import hashlib

    crafted = tmp_path / "crafted"
    import shutil

    shutil.copytree(again.folder, crafted)
    manifest = json.loads((crafted / "auxrl-export.json").read_text())
    victim = next(n for n in manifest["files"] if n.startswith("runs/") and n.endswith(".json"))
    data = json.loads((crafted / victim).read_text())
    (crafted / victim).write_text(json.dumps({**data, "run_id": "../../etc"}))
    blob = (crafted / victim).read_bytes()
    manifest["files"][victim] = {"bytes": len(blob), "sha256": hashlib.sha256(blob).hexdigest()}
    (crafted / "auxrl-export.json").write_text(json.dumps(manifest))
    with pytest.raises(ExportError, match="not an export auxrl wrote"):
        read_export(crafted)


def test_a_shard_split_otherwise_by_another_auxrl_is_refused_before_anything_runs(tmp_path):
    spec = tmp_path / "spec.yaml"
    spec.write_text(SPEC.replace("STORAGE", str(tmp_path / "ray")))
    uri = f"sqlite:///{tmp_path / 'store.db'}"
    client = MlflowClient(uri)
    exp_id = client.create_experiment("shardgrid")
    client.create_run(exp_id, tags={KIND_TAG: "grid", SPEC_DIGEST_TAG: load_spec(spec).digest(), SHARD_TAG: "2/3",
                                    "auxrl.grid": "shardgrid", "auxrl.partition": "0123456789ab"})
    done = auxrl("submit", str(spec), "--shard", "1/3", "--tracking-uri", uri, "--no-progress", cwd=tmp_path)
    assert done.returncode == 2 and "split otherwise (partition 0123456789ab" in done.stderr, done.stderr
    assert not (tmp_path / "ray").exists() and len(client.search_runs([exp_id])) == 1
