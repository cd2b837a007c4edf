"""Memory: what a trial's replay buffer and model take, and Ray reserving it per trial."""

from __future__ import annotations

import pytest
import ray
from mlflow.tracking import MlflowClient

from orchestrator.driver import submit
from orchestrator.rules.costs import GIB, PROCESS_BYTES, footprint, transition_bytes
from orchestrator.rules.errors import SubmitError
from orchestrator.rules.spec import load_spec
from tests.test_grid import ROOT, spec_text, write_spec
from workers.config import TrialConfig


def test_footprint_of_a_paper_humanoid_trial():
    cfg = TrialConfig(env="Humanoid-v2", algo="td3", aux="fsp", seed=0, steps=3_000_000)
    f = footprint(cfg, 270, 17, 270, checkpoint_every=10_000)
    assert cfg.buffer_size == 1_000_000  # the authors' capacity, not every step
    assert transition_bytes(270, 17, her=False) == (270 + 17 + 3) * 4 + 1  # each observation once
    assert f.buffer == 1_000_000 * 1161 and f.segment == 10_000 * 1161
    assert 10 * 2**20 < f.model < 40 * 2**20  # OFENet 8 x 30 and TD3 256-256 with targets and Adam
    assert f.checkpoint == f.segment + f.model  # a checkpoint writes only the new transitions
    assert f.peak == PROCESS_BYTES + f.buffer + 2 * f.model + f.segment  # no copy of the filled buffer
    assert f.storage == f.buffer + f.segment + 2 * f.model


@pytest.fixture
def small_node():
    """A local Ray node that offers 2 CPUs but only 1 GiB of memory to tasks."""
    ray.init(num_cpus=2, _memory=GIB, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"PYTHONPATH": str(ROOT)}})
    yield
    ray.shutdown()


def test_trials_that_do_not_fit_together_are_queued_not_started(small_node, tmp_path):
    # Two trials of 0.6 GiB each on a 1 GiB node: with 2 free CPUs, Ray still runs one at a time.
    path = write_spec(tmp_path, spec_text("mem", algos="[td3]", aux="[none]", seeds="[0, 1]",
                                          extra="resources: {cpu: 1, memory: 0.6}\n"))
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    result = submit(load_spec(path), path.read_text(), tracking_uri=uri, progress=False)
    assert result.finished == 2
    client = MlflowClient(tracking_uri=uri)
    runs = sorted((r for r in client.search_runs([client.get_experiment_by_name("mem").experiment_id])
                   if r.data.tags.get("auxrl.kind") == "trial"), key=lambda r: r.info.start_time)
    assert len(runs) == 2
    assert runs[1].info.start_time >= runs[0].info.end_time  # the second waited for the first's memory


def test_a_trial_larger_than_every_node_is_refused_with_the_numbers(small_node, tmp_path):
    path = write_spec(tmp_path, spec_text("big", algos="[td3]", aux="[none]", seeds="[0]",
                                          extra="resources: {cpu: 1, memory: 3}\n"))
    with pytest.raises(SubmitError, match=r"needs 3.00 GiB of RAM and the largest node of the Ray cluster offers "
                                          r"1.00 GiB: lower train.buffer_size"):
        submit(load_spec(path), path.read_text(), tracking_uri=f"sqlite:///{tmp_path}/mlflow.db", progress=False)
