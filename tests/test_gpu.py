"""On a CUDA device (skipped without one; benchmarks/gpu_check.sh runs them where one is): a trial trains
there and its checkpoint resumes on a CPU, precision auto says what it chose, and an update (OFENet's and
the agent's) makes no host synchronisation: its metrics stay on the device until the trial reports.

These import the worker floor only (no Ray, no MLflow: a GPU machine may lack them) and run without
tests/conftest.py (``pytest --noconftest tests/test_gpu.py``)."""

from __future__ import annotations

import math

import pytest
import torch

from workers.config import TrialConfig
from workers.trial import Trial

pytestmark = [pytest.mark.gpu,
              pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device (benchmarks/gpu_check.sh)")]


def config(algo: str = "td3", aux: str = "fsp", **overrides) -> TrialConfig:
    fields = {"env": "Pendulum-v1", "algo": algo, "aux": aux, "seed": 0, "steps": 600, "eval_every": 300,
              "eval_episodes": 2, "warmup_steps": 200, "pretrain_steps": 20, "batch_size": 64, "device": "cuda",
              **overrides}
    return TrialConfig(**fields)


def test_a_trial_trains_on_the_gpu_and_its_checkpoint_resumes_on_a_cpu(tmp_path):
    trial = Trial(config())
    try:
        trial.run(progress=False, until=400)
        assert all(p.device.type == "cuda" for m in trial.modules().values()
                   for p in ([m] if isinstance(m, torch.Tensor) else m.parameters()))
        assert trial.run_params["gpu_model"] == torch.cuda.get_device_name(trial.device)
        path = trial.save(tmp_path / "checkpoint.pt", segments=tmp_path / "replay")
    finally:
        trial.close()
    on_cpu = Trial(config(device="cpu"))
    try:
        on_cpu.load(path, segments=tmp_path / "replay")
        assert on_cpu.step == 400
        curve = on_cpu.run(progress=False)
    finally:
        on_cpu.close()
    assert [e.step for e in curve] == [0, 300, 600] and all(math.isfinite(e.ret) for e in curve)


def test_precision_auto_on_the_gpu_trains_and_says_what_it_chose():
    trial = Trial(config(precision="auto"))
    try:
        curve = trial.run(progress=False)
    finally:
        trial.close()
    assert trial.run_params["precision_used"] in ("bf16", "fp32")
    if trial.run_params["precision_used"] == "fp32":
        assert trial.run_tags.get("precision_fallback")  # a fallback is said, never silent
    assert all(math.isfinite(e.ret) for e in curve)


@pytest.mark.parametrize(("algo", "aux"), [("td3", "none"), ("td3", "fsp"), ("sac", "none"), ("sac", "fsp")])
def test_an_update_makes_no_host_sync(algo, aux):
    trial = Trial(config(algo, aux))
    try:
        trial.run(progress=False, until=260)  # past the warm-up: the buffer holds data, the first updates ran
        batches = [trial.buffer.sample(trial.cfg.batch) for _ in range(4)]  # sampling is not the update
        torch.cuda.synchronize()
        torch.cuda.set_sync_debug_mode("error")  # any synchronising call (.item(), .cpu(), ...) raises
        try:
            with trial._update_context():
                for batch in batches:  # four steps: TD3's and SAC's delayed actor updates included
                    if trial.aux_learner is not None:
                        trial.tally.add(trial.step, trial.aux_learner.learn(batch))
                    trial.tally.add(trial.step, trial.agent.update(batch))
        finally:
            torch.cuda.set_sync_debug_mode("default")
        metrics = trial.tally.drain(trial.step)  # one read, at the report
    finally:
        trial.close()
    assert "train/critic_loss" in metrics and all(math.isfinite(v) for v in metrics.values())
