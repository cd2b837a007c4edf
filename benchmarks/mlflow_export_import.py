"""Measure Databricks' mlflow-export-import against a grid of runs in SQLite stores.

Question: can it carry a grid (parent run + nested children with full metric
histories) from one MLflow store to another, faithfully and idempotently?

Needs its own venv (kept apart from the project's .venv), same mlflow as .venv:
    python3.11 -m venv /tmp/eximp
    /tmp/eximp/bin/pip install "mlflow==$(.venv/bin/python -c 'import mlflow;print(mlflow.__version__)')" \
        databricks-mlflow-export-import
Run from the repo root:
    /tmp/eximp/bin/python benchmarks/mlflow_export_import.py
It also starts the project's own server (/work/main/.venv/bin/mlflow, port 5077) and polls it with curl.
Everything it writes lives in /tmp/eximp/work (wiped at start). Result record:
benchmarks/results/mlflow_export_import.txt
"""
import json
import os
import random
import shutil
import subprocess
import sys
import time

os.environ["MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR"] = "false"  # before mlflow reads it
from importlib.metadata import version

import mlflow
from mlflow import MlflowClient
from mlflow.entities import Metric, Param

from workers.records import AUX_LOSS, RETURN_METRIC

WORK = "/tmp/eximp/work"
SRC, DST = f"sqlite:///{WORK}/src.db", f"sqlite:///{WORK}/dst.db"
EXPORT = f"{WORK}/export"
BIN = os.path.dirname(sys.executable)
MLFLOW_SERVER = "/work/main/.venv/bin/mlflow"  # the project's mlflow, serving the target store
PORT = 5077
URL = f"http://127.0.0.1:{PORT}"
T0 = 1_700_000_000_000  # fixed past start time (ms) so "kept start_time" is detectable
CHILDREN = [("FAILED", 0), ("KILLED", 1), ("FINISHED", 2)]
HISTS = {RETURN_METRIC: [i * 200_000 // 39 for i in range(40)],
         AUX_LOSS: [i * 500 for i in range(400)],
         "train/critic_loss": [i * 500 for i in range(400)]}
SPEC = "env: Pendulum-v1\nalgos: [sac]\naux: [none, spr]\nseeds: [0, 1, 2]\n"


def build_source():
    c = MlflowClient(SRC)
    exp = c.create_experiment("grid", artifact_location=f"{WORK}/src_artifacts")
    parent = c.create_run(exp, start_time=T0, tags={"auxrl.kind": "grid", "mlflow.user": "alice"}, run_name="grid")
    pid = parent.info.run_id
    c.log_text(pid, SPEC, "spec.yaml")
    c.log_param(pid, "grid.size", "3")
    c.set_terminated(pid, "FINISHED", end_time=T0 + 7_200_000)
    rng = random.Random(0)
    for status, seed in CHILDREN:
        start = T0 + 1000 * (seed + 1)
        tags = {"mlflow.parentRunId": pid, "env": "Pendulum-v1", "algo": "sac",
                "aux": "spr", "seed": str(seed), "mlflow.user": "alice"}
        r = c.create_run(exp, start_time=start, tags=tags, run_name=f"seed{seed}")
        rid = r.info.run_id
        c.log_batch(rid, params=[Param("lr", "0.0003"), Param("batch_size", "256"),
                                 Param("seed", str(seed))])
        ms = [Metric(k, rng.uniform(-1500, 0) if k == RETURN_METRIC else rng.random(),
                     start + 17 * s + j, s)  # explicit, irregular timestamps
              for k, steps in HISTS.items() for j, s in enumerate(steps)]
        for i in range(0, len(ms), 1000):
            c.log_batch(rid, metrics=ms[i:i + 1000])
        c.set_terminated(rid, status, end_time=start + 3_600_000 + seed)
    return pid


def cli(cmd, uri):
    """Run one of the tool's console scripts; return (seconds, rc, tail of output)."""
    env = dict(os.environ, MLFLOW_TRACKING_URI=uri)
    t = time.perf_counter()
    p = subprocess.run([f"{BIN}/{cmd[0]}", *cmd[1:]], env=env, cwd=WORK,
                       capture_output=True, text=True)
    return time.perf_counter() - t, p.returncode, (p.stdout + p.stderr)[-1500:]


def read_text(path):
    with open(path) as fh:
        return fh.read()


def read_json(path):
    with open(path) as fh:
        return json.load(fh)


def snapshot(uri, exp_name="grid"):
    """Everything we care about, keyed by run_name (stable across stores)."""
    c = MlflowClient(uri)
    exp = c.get_experiment_by_name(exp_name)
    if exp is None:
        return {}, {}
    runs = c.search_runs([exp.experiment_id], max_results=1000)
    ids = {r.info.run_id: r.info.run_name for r in runs}
    snap = {}
    for r in runs:
        snap.setdefault(r.info.run_name, []).append(dict(
            id=r.info.run_id, status=r.info.status, start=r.info.start_time,
            end=r.info.end_time, params=r.data.params, tags=r.data.tags,
            parent=ids.get(r.data.tags.get("mlflow.parentRunId"), r.data.tags.get("mlflow.parentRunId")),
            hist={k: sorted((m.step, m.timestamp, m.value) for m in c.get_metric_history(r.info.run_id, k))
                  for k in r.data.metrics},
            arts=[a.path for a in c.list_artifacts(r.info.run_id)]))
        if "spec.yaml" in snap[r.info.run_name][-1]["arts"]:
            snap[r.info.run_name][-1]["spec"] = read_text(c.download_artifacts(r.info.run_id, "spec.yaml", WORK))
    return snap, c


def main():
    shutil.rmtree(WORK, ignore_errors=True)
    os.makedirs(WORK)
    rows, _notes = [], []
    print(f"mlflow {mlflow.__version__}, databricks-mlflow-export-import "
          f"{version('databricks-mlflow-export-import')}, python {sys.version.split()[0]}")
    t = time.perf_counter()
    build_source()
    rows.append(("build source store", time.perf_counter() - t, 0))
    src, _ = snapshot(SRC)

    rows.append(("CLI start-up only (--help)", *cli(["export-experiment", "--help"], SRC)[:2]))
    imp = ["import-experiment", "--experiment-name", "grid", "--input-dir", EXPORT]
    for label, cmd, uri in [("export-experiment, sqlite src", ["export-experiment", "--experiment", "grid",
                                                                  "--output-dir", EXPORT], SRC),
                            ("import-experiment, sqlite dst", imp, DST)]:
        dt, rc, out = cli(cmd, uri)
        rows.append((label, dt, rc))
        if rc:
            print(f"--- {label} failed, last line: {out.strip().splitlines()[-1]}")
    n_direct = sum(map(len, snapshot(DST)[0].values()))
    # Import needs a REST server (it asks the store for host creds): serve dst.db and retry.
    t = time.perf_counter()
    with open(f"{WORK}/server.log", "w") as server_log:
        server = subprocess.Popen([MLFLOW_SERVER, "server", "--backend-store-uri", DST, "--host", "127.0.0.1",
                                   "--port", str(PORT), "--artifacts-destination", f"{WORK}/dst_artifacts"],
                                  cwd=WORK, stdout=server_log, stderr=subprocess.STDOUT)
        while subprocess.run(["curl", "-sf", f"{URL}/health"], capture_output=True).returncode:
            time.sleep(0.3)
        rows.append(("start mlflow server on dst.db", time.perf_counter() - t, 0))
        try:
            dt, rc, out = cli(imp, URL)
            rows.append(("import-experiment #1, server", dt, rc))
            dst, _dc = snapshot(URL)
            n_first = sum(map(len, dst.values()))
            dt, rc, _ = cli(imp, URL)
            rows.append(("import-experiment #2, server", dt, rc))
            n_second = sum(map(len, snapshot(URL)[0].values()))
        finally:
            server.terminate()
            server.wait()

    print(f"\n{'step':<30} {'seconds':>9} {'rc':>3}")
    for label, dt, rc in rows:
        print(f"{label!s:<30} {dt:9.2f} {rc:3d}")

    # --- fidelity checks: first import vs source, run by run ---
    checks = []
    def check(name, ok, detail=""):
        checks.append((name, ok, detail))
    check("direct sqlite import works", n_direct == 4, f"{n_direct} runs imported")
    check("runs after import #1 == source", n_first == 4, f"{n_first} vs 4")
    for name, rs in dst.items():
        if len(rs) > 1:
            check(f"{name}: unique in dst after #1", False, f"{len(rs)} copies")
    check("import #2 idempotent (no dupes)", n_second == n_first, f"{n_first} -> {n_second} runs")
    for name, (s,) in sorted(src.items()):
        d = dst.get(name, [None])[0]
        if d is None:
            check(f"{name}: present", False)
            continue
        nd = sum(len(v) for v in d["hist"].values())
        ns = sum(len(v) for v in s["hist"].values())
        check(f"{name}: metric histories identical", d["hist"] == s["hist"], f"{nd}/{ns} points")
        check(f"{name}: params", d["params"] == s["params"])
        def user(t):
            return {k: v for k, v in t.items() if k not in ("mlflow.parentRunId", "mlflow.user")}
        check(f"{name}: tags (excl. parentRunId, user)", user(d["tags"]) == user(s["tags"]),
              str(set(user(s["tags"]).items()) ^ set(user(d["tags"]).items())) or "")
        check(f"{name}: mlflow.user", d["tags"].get("mlflow.user") == s["tags"].get("mlflow.user"),
              f"{s['tags'].get('mlflow.user')} -> {d['tags'].get('mlflow.user')}")
        check(f"{name}: status", d["status"] == s["status"], f"{s['status']} -> {d['status']}")
        check(f"{name}: start_time", d["start"] == s["start"], f"shift {(d['start'] - s['start']) / 1000:.0f}s")
        check(f"{name}: end_time", d["end"] == s["end"], f"shift {(d['end'] - s['end']) / 1000:.0f}s")
        if s["parent"]:
            ok = d["parent"] == s["parent"] and d["tags"]["mlflow.parentRunId"] in {r["id"] for r in dst["grid"]}
            check(f"{name}: parentRunId remapped", ok, f"-> {d['tags']['mlflow.parentRunId'][:8]}")
        else:
            check(f"{name}: artifact spec.yaml", d["arts"] == s["arts"] and d.get("spec") == SPEC, str(d["arts"]))
    print(f"\n{'check':<42} {'ok':<5} {'detail'}")
    for name, ok, detail in checks:
        print(f"{name!s:<42} {'yes' if ok else 'NO':<5} {detail!s}")

    # --- export folder: size and format ---
    files = [os.path.join(dp, f) for dp, _, fs in os.walk(EXPORT) for f in fs]
    total = sum(os.path.getsize(f) for f in files)
    print(f"\nexport folder: {len(files)} files, {total / 1024:.1f} KiB (JSON, indent=2, + raw artifacts)")
    for f in sorted(files):
        print(f"  {os.path.getsize(f):>8} B  {os.path.relpath(f, EXPORT)}")
    child = next(f for f in files if f.endswith("run.json") and
                 read_json(f)["mlflow"]["tags"].get("seed") == "0")
    m = read_json(child)["mlflow"]["metrics"]
    npts = sum(map(len, m.values()))
    print(f"  child run.json: {os.path.getsize(child)} B for {npts} points = "
          f"{os.path.getsize(child) / npts:.0f} B/point on disk")
    for k in HISTS:
        text = json.dumps(m[k], indent=2)  # as nested in run.json: 6 more spaces of indent per line
        b = len(text) + 6 * text.count("\n")
        print(f"  {k}: {len(m[k])} points -> {b} B in run.json ({b / len(m[k]):.0f} B/point); "
              f"first point {json.dumps(m[k][0])}")


if __name__ == "__main__":
    main()
