"""The driver at scale (issue 37): 100 and then 1,000 cheap trials, 32 at once on a local Ray with more logical
CPUs than cores, through the real trainable, callback, recorder, outbox and a real MLflow store
(benchmarks/orchestrator_scale.py, which prints the figures; docs/performance.md holds them). Nothing is
dropped, the driver's CPU per trial does not grow with the grid, and ``auxrl status`` answers on the
1,000-trial store in under 5 s. About 15 minutes on 2 cores: slow-marked (``scripts/test -m slow -k scale``)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import orchestrator_scale as scale

pytestmark = pytest.mark.slow


def test_the_driver_grows_linearly_to_1000_trials_and_drops_nothing(tmp_path):
    import ray

    ray.shutdown()  # the grid starts its own local Ray, with 32 logical CPUs
    results = []
    for trials in (100, 1000):
        work = tmp_path / str(trials)
        work.mkdir()
        results.append(scale.measure(trials, 32, work))
    print(scale.table(results))
    for r in results:
        assert r.finished == r.trials and r.statuses == {"FINISHED": r.trials}, r
        assert r.points_min == r.points_max > 0 and r.evaluations_ok, r  # every run holds every point it made
    small, large = results
    assert large.cpu_per_trial_ms <= 1.5 * small.cpu_per_trial_ms, scale.table(results)  # linear, or better
    assert large.status_s < 5, f"auxrl status took {large.status_s:.1f} s on the 1,000-trial store"
