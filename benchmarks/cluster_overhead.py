"""What the scaled-out topology costs on one machine, and how long a tracking outage stalls it.

Runs the smoke grid (experiments/smoke.yaml, concurrency 2) twice: on a local Ray with MLflow
in a SQLite file (the quick start), and on the local cluster (scripts/local-cluster: PostgreSQL,
``mlflow server``, a Ray head and a worker with 1 CPU each) with ``--address`` and an http
tracking URI. With ``--outage S`` the second run also has its MLflow server SIGKILLed once the
first metrics arrive and started again S seconds later; the driver's log then says how long the
outage lasted and how many writes it buffered. Prints the cluster's start and stop times and
both wall times. Run it alone: the two cores are the measurement.

    .venv/bin/python benchmarks/cluster_overhead.py [--outage 10]
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import requests
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from orchestrator.cluster.local import LocalCluster  # noqa: E402
from orchestrator.cluster.services import Ports  # noqa: E402


def spec_in(directory: Path, name: str) -> Path:
    data = yaml.safe_load((ROOT / "experiments" / "smoke.yaml").read_text())
    data["name"] = name
    data.setdefault("execution", {})["storage_path"] = str(directory / "ray")
    path = directory / "spec.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def has_metrics(uri: str, experiment: str) -> bool:
    try:
        exp = requests.get(f"{uri}/api/2.0/mlflow/experiments/get-by-name", params={"experiment_name": experiment},
                           timeout=5)
        if not exp.ok:
            return False
        runs = requests.post(f"{uri}/api/2.0/mlflow/runs/search", timeout=5, json={
            "experiment_ids": [exp.json()["experiment"]["experiment_id"]], "max_results": 100}).json()
    except requests.RequestException:
        return False
    return any(r["data"].get("metrics") for r in runs.get("runs", []))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--outage", type=float, default=0.0, help="seconds the MLflow server stays down (0: none)")
    args = parser.parse_args()
    auxrl = [sys.executable, "-m", "commands", "submit"]

    with tempfile.TemporaryDirectory(dir="/tmp") as tmp:
        work = Path(tmp)
        work.chmod(0o755)  # PostgreSQL runs as the postgres user when this runs as root
        local_dir = work / "local"
        local_dir.mkdir()
        start = time.perf_counter()
        subprocess.run([*auxrl, str(spec_in(local_dir, "bench-local")), "--no-progress", "--tracking-uri",
                        f"sqlite:///{local_dir}/mlflow.db"], cwd=local_dir, check=True,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        local_wall = time.perf_counter() - start

        cluster = LocalCluster(work / "cluster", ports=Ports(postgres=35432, mlflow=35000, ray=36379,
                                                             dashboard=38265))
        start = time.perf_counter()
        cluster.up()
        up_s = time.perf_counter() - start
        cluster_dir = work / "on-cluster"
        cluster_dir.mkdir()
        log = cluster_dir / "driver.log"
        restart_s = 0.0
        try:
            start = time.perf_counter()
            with open(log, "w") as out:
                driver = subprocess.Popen([*auxrl, str(spec_in(cluster_dir, "bench-cluster")), "--no-progress",
                                           "--address", cluster.address, "--tracking-uri", cluster.tracking_uri],
                                          cwd=cluster_dir, stdout=out, stderr=subprocess.STDOUT)
            if args.outage > 0:
                while not has_metrics(cluster.tracking_uri, "bench-cluster") and driver.poll() is None:
                    time.sleep(1)
                cluster.stop("mlflow", kill=True)
                time.sleep(args.outage)
                restart = time.perf_counter()
                cluster.start("mlflow")
                restart_s = time.perf_counter() - restart
            driver.wait()
            cluster_wall = time.perf_counter() - start
        finally:
            start = time.perf_counter()
            cluster.down()
            down_s = time.perf_counter() - start
        text = log.read_text()
        if driver.returncode != 0:
            sys.exit(f"the grid on the cluster failed ({driver.returncode}):\n{text[-2000:]}")
        recovered = re.findall(r"answers again after (\d+) s; delivering (\d+) buffered writes", text)

    print("\nsmoke grid: 8 trials, 24,000 env steps, concurrency 2 on 2 cores")
    print(f"{'setting':<58} {'wall s':>8}")
    print(f"{'local Ray, MLflow in SQLite (the quick start)':<58} {local_wall:>8.1f}")
    what = f"local cluster, http tracking{f', {args.outage:.0f} s MLflow outage' if args.outage else ''}"
    print(f"{what:<58} {cluster_wall:>8.1f}")
    print(f"\ncluster up {up_s:.1f} s, down {down_s:.1f} s; cluster / local wall: {cluster_wall / local_wall:.2f}")
    if args.outage:
        print(f"MLflow server down {args.outage:.0f} s, then {restart_s:.1f} s from its start to /health answering")
    for seconds, writes in recovered:
        print(f"outage seen by the driver: {seconds} s, {writes} writes buffered and then delivered")


if __name__ == "__main__":
    main()
