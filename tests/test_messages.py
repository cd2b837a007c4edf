"""The protocols between floors, each said once (issue 36): a trial's report and assignment as Tune carries
them, the divergence and machine params as a run records them, and when a checkpoint is due."""

from __future__ import annotations

import pytest
import torch

from orchestrator.rules.trial_messages import (
    OBJECTIVE,
    TIME_ATTR,
    StudyReport,
    TrialAssignment,
    TrialReport,
    TrialStart,
)
from workers.config import checkpoint_due
from workers.device import hardware
from workers.guards import Diverged, check_metrics
from workers.records import (
    DIVERGED_QUANTITY_TAG,
    DIVERGED_TAG,
    DIVERGED_VALUE_TAG,
    FAILURE_TAG,
    Divergence,
    MachineParams,
)


def test_a_report_reads_back_as_it_was_sent_and_ignores_tunes_own_keys():
    divergence = Divergence(700, "diverged at step 700: train/critic_loss is nan", "train/critic_loss", "nan")
    report = TrialReport(env_step=700, records=[(500, {"train/critic_loss": 1.0})], eval_return=-12.5,
                         start=TrialStart(run_params={"precision_used": "fp32"}, notes=["a note"], resumed_from=500),
                         divergence=divergence)
    result = {**report.to_result(), "training_iteration": 3, "done": False, "config": {}}  # what Tune adds
    assert TrialReport.from_result(result) == report
    plain = TrialReport(env_step=100)
    assert plain.to_result() == {"env_step": 100, "records": []}  # nothing it does not carry
    assert TrialReport.from_result(plain.to_result()) == plain


def test_an_assignment_is_the_trial_config_tune_makes():
    assignment = TrialAssignment(key="Pendulum-v1/td3/fsp/seed0", trial={"env": "Pendulum-v1"}, checkpoint_every=500,
                                 segments_dir="/tmp/replay")
    config = assignment.trial_config()
    assert config == {"grid": "Pendulum-v1/td3/fsp/seed0"}  # Tune's saved state: the key alone
    assert TrialAssignment.from_config(config, {assignment.key: assignment.to_dict()}) == assignment
    assert TrialAssignment.key_of(config) == assignment.key
    with pytest.raises(KeyError, match="no assignment for trial"):
        TrialAssignment.from_config(config, {})
    # A grid started before the search was over keys holds the whole assignment in each trial's config.
    before = {"grid": {"key": "Pendulum-v1/td3/fsp/seed0", "trial": {"env": "Pendulum-v1"}, "checkpoint_every": 500,
                       "segments_dir": "/tmp/replay"}}
    assert TrialAssignment.from_config(before) == assignment and TrialAssignment.key_of(before) == assignment.key


@pytest.mark.parametrize(("value", "said"), [(float("nan"), "nan"), (float("inf"), "inf"), (float("-inf"), "-inf")])
def test_a_divergence_is_recorded_as_data_beside_its_message(value, said):
    with pytest.raises(Diverged) as caught:
        check_metrics(40, {"train/actor_loss": 1.0, "aux/loss": value})
    divergence = Divergence.of(caught.value)
    assert divergence == Divergence(40, f"diverged at step 40: aux/loss is {said}", "aux/loss", said)
    tags = dict(divergence.tags())
    assert tags == {DIVERGED_TAG: "40", DIVERGED_QUANTITY_TAG: "aux/loss", DIVERGED_VALUE_TAG: said}
    assert Divergence.from_tags({**tags, FAILURE_TAG: divergence.reason}) == divergence
    assert divergence.what == f"aux/loss is {said}"
    older = Divergence.from_tags({DIVERGED_TAG: "40", FAILURE_TAG: divergence.reason})  # recorded before the quantity
    assert older.step == 40 and older.what is None
    assert Divergence.from_tags({FAILURE_TAG: "out of memory"}) is None


def test_the_trials_machine_params_read_back_as_written():
    produced = MachineParams(precision_used="fp32", **hardware(torch.device("cpu"))).to_params()  # Trial.run_params
    machine = MachineParams.from_params({**produced, "steps": "1000"})
    assert machine.precision_used == "fp32" and machine.cpu_model == produced["cpu_model"]
    assert machine.gpu_model is None and machine.to_params() == produced


def test_a_checkpoint_is_due_every_interval_since_the_last_and_at_the_end_never_at_step_0():
    def saved(evaluations, every, total, last=0):
        out = []
        for step in evaluations:
            if checkpoint_due(step, last, every, total):
                out.append(step)
                last = step
        return out

    assert saved(range(0, 6001, 1000), 1000, 6000) == [1000, 2000, 3000, 4000, 5000, 6000]
    assert saved(range(0, 6001, 1000), 1500, 6000) == [2000, 4000, 6000]  # at the evaluations that pass it
    assert saved(range(0, 5001, 1000), 3000, 5000) == [3000, 5000]  # and at the last step
    assert saved(range(2000, 6001, 1000), 1500, 6000, last=2000) == [4000, 6000]  # counted from the resumed one
    assert saved(range(1, 601), 250, 600) == [250, 500, 600]  # asked at every step: its multiples, and the end
    assert saved(range(0, 3001, 1000), None, 3000) == []


def test_a_study_report_carries_what_optuna_and_asha_read():
    report = StudyReport(objective=0.25, env_step=2000, curve=[(0, -1500.0), (1000, -900.5)],
                         curve_metric="eval/success_any")
    result = report.to_result()
    assert result[OBJECTIVE] == 0.25 and result[TIME_ATTR] == 2000  # the searcher's metric, ASHA's time attribute
    assert StudyReport.from_result({**result, "training_iteration": 2}) == report
