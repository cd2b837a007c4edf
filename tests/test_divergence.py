"""A diverged trial is a failure with its reason, never a result (issue "Results a researcher can
trust"): the trial stops at once, the grid records it FAILED without retrying it and scores it
nowhere, ``auxrl run`` exits non-zero; ``precision: auto`` proves bf16 before it trains with it."""

from __future__ import annotations

import csv
import io
import logging
import math
import os
import re
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from mlflow.tracking import MlflowClient

import tests.envs.faulty  # registers the faulty environments
from orchestrator.driver import submit
from orchestrator.rules.scoring import RunData, group_reference, score_runs
from orchestrator.rules.spec import load_spec
from tests.conftest import tiny
from tests.test_grid import ROOT, children, spec_text, write_spec
from workers.cpu import cpu_has_bf16
from workers.device import precision_disagreement
from workers.guards import Diverged, check_metrics
from workers.metrics import Curve
from workers.trial import Trial

REASON = re.compile(r"^diverged at step \d+: \S.* is (nan|inf|-inf)$")


def test_the_reason_names_the_step_and_the_metric():
    with pytest.raises(Diverged, match=r"^diverged at step 7: train/critic_loss is nan$"):
        check_metrics(7, {"train/q": 1.0, "train/critic_loss": math.nan})
    with pytest.raises(Diverged, match=r"^diverged at step 3: aux/loss is inf$"):
        check_metrics(3, {"aux/loss": math.inf})


def test_a_loss_that_overflows_ends_the_trial_with_its_reason():
    trial = Trial(tiny(env="tests.envs.faulty:Explodes-v0", aux="fsp"))
    with pytest.raises(Diverged) as caught:
        trial.run(progress=False)
    assert REASON.match(str(caught.value)), str(caught.value)
    assert caught.value.step < trial.cfg.steps
    assert all(np.isfinite(e.ret) for e in trial.curve)  # nothing non-finite was recorded before it
    trial.close()


def test_a_non_finite_action_never_reaches_the_simulator(tmp_path, monkeypatch):
    """MuJoCo logs "Nan, Inf or huge value in CTRL" to MUJOCO_LOG.TXT and goes on; the check comes first."""
    monkeypatch.chdir(tmp_path)
    trial = Trial(tiny(env="Hopper-v5", aux="none", warmup_steps=10, steps=50, eval_every=50))
    trial.run(progress=False, until=20)
    with torch.no_grad():
        trial.agent.actor.net[0].weight.fill_(math.nan)
    qpos = trial.env.unwrapped.data.qpos.copy()
    with pytest.raises(Diverged, match=r"^diverged at step 21: action is nan$"):
        trial._env_step()
    assert np.array_equal(trial.env.unwrapped.data.qpos, qpos)  # the simulator did not step
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()
    trial.close()


def test_a_non_finite_reward_of_the_environment_ends_the_trial():
    tests.envs.faulty.NaNReward.instances = 0  # the training env is this process's first instance
    with pytest.raises(Diverged, match=r"^diverged at step 250: env reward is nan$"):
        Trial(tiny(env="tests.envs.faulty:NaNReward-v0", aux="none")).run(progress=False)


def test_a_checkpoint_never_holds_non_finite_parameters(tmp_path):
    trial = Trial(tiny(aux="fsp"))
    with torch.no_grad():
        trial.ofenet.head.bias.fill_(math.inf)
    with pytest.raises(Diverged, match=r"a parameter of ofenet is inf"):
        trial.save(tmp_path / "checkpoint.pt")
    assert not (tmp_path / "checkpoint.pt").exists()
    trial.close()


def test_the_precision_self_check_leaves_the_trial_as_it_was():
    """auto runs two training steps in fp32 and bf16 before training: same weights, optimiser states
    and RNG afterwards as a trial that never ran them (so auto and fp32 trials start identically)."""
    auto = Trial(tiny(algo="sac", precision="auto"))
    rng_auto = torch.get_rng_state()
    fp32 = Trial(tiny(algo="sac", precision="fp32"))
    assert torch.equal(rng_auto, torch.get_rng_state())
    assert auto.run_params["precision_used"] == ("bf16" if cpu_has_bf16() else "fp32")
    assert auto.run_params["cpu_isa"] in ("amx_bf16", "avx512_bf16", "none") and auto.run_params["cpu_model"]
    assert fp32.run_params["precision_used"] == "fp32" and fp32.run_tags == {}
    assert_same_state({"agent": auto.agent.state_dict(), "aux": auto.aux_learner.state_dict()},
                      {"agent": fp32.agent.state_dict(), "aux": fp32.aux_learner.state_dict()})
    auto.close(), fp32.close()


def assert_same_state(a, b, path="state"):
    """Nested state dicts equal entry by entry (tensors exactly)."""
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and torch.equal(a, b), path
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for k in a:
            assert_same_state(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list | tuple):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same_state(x, y, f"{path}[{i}]")
    else:
        assert a == b, path


def test_bf16_that_computes_garbage_falls_back_to_fp32_with_a_warning_and_a_tag(monkeypatch, caplog):
    """A bf16 kernel that computes garbage, on any bf16 CPU: the critic returns NaN under autocast, as
    OFENet's feature pass did on a Xeon with AMX from uninitialised memory (oneDNN #5717; OFENet
    now computes in fp32, the agent's networks are what bf16 runs)."""
    if not cpu_has_bf16():
        pytest.skip("precision auto is fp32 on a CPU without AVX512-BF16/AMX: nothing to fall back from")
    from workers.nets import TwinQ

    real = TwinQ.forward

    def faulty(self, z_oa):
        q1, q2 = real(self, z_oa)
        return (q1 * math.nan, q2) if torch.is_autocast_enabled("cpu") else (q1, q2)

    monkeypatch.setattr(TwinQ, "forward", faulty)
    with caplog.at_level(logging.WARNING, logger="workers.trial"):
        trial = Trial(tiny(aux="fsp", precision="auto"))
    assert trial.precision == "fp32" and trial.run_params["precision_used"] == "fp32"
    assert "nan in bf16" in trial.run_tags["precision_fallback"]
    assert next(r.message for r in caplog.records if "precision auto" in r.message).endswith("training in fp32")
    trial.run(progress=False)  # and it trains, in fp32, with finite numbers
    assert all(np.isfinite(e.ret) for e in trial.curve)
    trial.close()


def test_precision_disagreement_rule():
    assert precision_disagreement({"a": 1.0}, {"a": 1.05}) is None
    assert "nan" in precision_disagreement({"a": 1.0}, {"a": math.nan})
    assert precision_disagreement({"a": 1.0}, {"a": 3.0}) == "a is 3 in bf16, 1 in fp32"
    assert "second step" in precision_disagreement({"a": 1.0}, {"a": 1.0}, {"b": math.inf})


def _run(aux, seed, values, status="FINISHED", diverged_at=None):
    return RunData(key=f"{aux}/{seed}", env="Pendulum-v1", algo="td3", her=False, aux=aux, seed=seed, status=status,
                   total_steps=400, curve=Curve.of(range(0, 100 * len(values), 100), values), diverged_at=diverged_at)


def test_the_scorer_never_scores_a_diverged_or_non_finite_run_and_never_builds_a_reference_from_one():
    runs = [_run("none", 0, [0, 50, 100]), _run("none", 1, [0, math.nan, math.nan]),  # recorded before the guard
            _run("fsp", 0, [0, 90, 100]), _run("fsp", 1, [0, 20], status="FAILED", diverged_at=150),
            _run("fsp", 2, [0, math.nan, 5])]
    scores = {s.run.key: s for s in score_runs(runs)}
    assert scores["none/0"].reference.rmax == 100 and scores["none/0"].reference.r0 == 0  # seed 1 left out
    assert "1 diverged" in scores["none/0"].note
    assert not scores["none/1"].scored and not scores["fsp/1"].scored and not scores["fsp/2"].scored
    assert scores["fsp/0"].se80 == pytest.approx(0.25)
    assert runs[1].divergence_step == 100 and runs[3].divergence_step == 150
    ref, note = group_reference([_run("none", 0, [math.nan, 1, 2])])
    assert ref is None and "diverged" in note


def test_a_diverged_trial_of_a_grid_is_failed_with_its_reason_not_retried_and_not_scored(tmp_path, local_ray):
    envs = "[Pendulum-v1, 'tests.envs.faulty:Explodes-v0']"
    path = write_spec(tmp_path, spec_text("diverging", envs=envs, algos="[td3]", aux="[none]", seeds="[0]"))
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    result = submit(load_spec(path), path.read_text(), tracking_uri=uri, progress=False)
    assert (result.finished, result.failed, result.diverged) == (1, 1, 1)
    client = MlflowClient(tracking_uri=uri)
    parents, kids = children(client, "diverging")
    by_env = {r.data.tags["env"]: r for r in kids}
    good, bad = by_env["Pendulum-v1"], by_env["tests.envs.faulty:Explodes-v0"]
    assert good.info.status == "FINISHED"
    for run in (good, bad):  # what chose the precision, on every run
        assert run.data.params["precision_used"] in ("bf16", "fp32")
        assert run.data.params["cpu_isa"] in ("amx_bf16", "avx512_bf16", "none") and run.data.params["cpu_model"]
    assert bad.info.status == "FAILED"
    reason = bad.data.tags["failure_reason"]
    assert REASON.match(reason), reason
    assert bad.data.tags["auxrl.diverged_at"] == reason.split()[3].rstrip(":")
    # The same said as data (workers.records.Divergence): what went non-finite, and its value.
    quantity, value = bad.data.tags["auxrl.diverged_quantity"], bad.data.tags["auxrl.diverged_value"]
    assert value in ("nan", "inf", "-inf") and reason.endswith(f": {quantity} is {value}"), bad.data.tags
    assert "auxrl.retries" not in bad.data.tags  # max_failures 1, yet not retried: it would diverge again
    assert "se80" not in bad.data.metrics and "norm_max_return" not in bad.data.metrics
    assert all(math.isfinite(m.value) for m in client.get_metric_history(bad.info.run_id, "eval/return"))
    assert parents[0].data.tags["auxrl.failed_trials"] == "1"
    local = client.download_artifacts(parents[0].info.run_id, "summary.csv", str(tmp_path))
    summary = {r["env"]: r for r in csv.DictReader(io.StringIO(Path(local).read_text()))}
    row = summary["tests.envs.faulty:Explodes-v0"]
    assert row["status"] == "FAILED" and row["diverged_at"] == bad.data.tags["auxrl.diverged_at"]
    assert row["se80"] == "" and row["max"] == "" and "diverged at step" in row["note"]


def test_auxrl_run_of_a_diverging_trial_exits_non_zero_with_the_reason(tmp_path):
    from tests.test_cli import auxrl

    uri = f"sqlite:///{tmp_path}/store.db"
    result = auxrl("run", "--env", "tests.envs.faulty:Explodes-v0", "--algo", "td3", "--aux", "fsp", "--seed", "0",
                   "--steps", "300", "--eval-every", "150", "--eval-episodes", "1", "--warmup-steps", "100",
                   "--pretrain-steps", "10", "--layers", "2", "--units", "4", "--no-progress", "--tracking-uri", uri,
                   cwd=tmp_path, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert result.returncode == 1
    last = result.stderr.strip().splitlines()[-1]
    assert re.match(r"^auxrl run: trial failed: diverged at step \d+: \S+ is (nan|inf)$", last), result.stderr
    assert "Traceback" not in result.stderr
    run = MlflowClient(tracking_uri=uri).search_runs(
        [MlflowClient(tracking_uri=uri).get_experiment_by_name("auxrl").experiment_id])[0]
    assert run.info.status == "FAILED" and REASON.match(run.data.tags["failure_reason"])
    assert run.data.params["precision_used"] in ("bf16", "fp32")


if __name__ == "__main__":
    sys.exit(pytest.main([__file__, "-q"]))
