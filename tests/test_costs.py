"""The dry run's rates are those of the CPU kind they were measured on; another kind borrows them, visibly."""

from __future__ import annotations

from orchestrator.rules.costs import RATES, cpu_kind, measured_rates, rates_note, steps_per_sec
from workers.config import TrialConfig


def test_cpu_kinds_are_vendor_family_and_bf16_isa():
    assert cpu_kind("AMD EPYC 9R14 96-Core Processor", "avx512_bf16") == "AMD EPYC / avx512_bf16"
    assert cpu_kind("Intel(R) Xeon(R) Processor", "amx_bf16") == "Intel Xeon / amx_bf16"
    assert cpu_kind("Apple M2", "none") == "Apple M2 / none"


def test_each_kind_prices_with_its_own_rates_and_another_kind_borrows_them_and_says_so():
    cfg = TrialConfig(env="HalfCheetah-v5", algo="td3", aux="fsp", seed=0, steps=20_000)
    for measured in RATES:
        own, is_own = measured_rates(measured.kind)
        assert is_own and own is measured
        assert steps_per_sec(cfg, measured.kind) == (measured.rates[("HalfCheetah-v5", "td3", True, False)], True)
        assert "measured by benchmarks/throughput.py --rates" in rates_note(measured.kind)
    other = "Vendor X / none"
    assert measured_rates(other) == (RATES[0], False)
    note = rates_note(other)
    assert note.startswith("steps/s borrowed") and other in note and RATES[0].kind in note


def test_the_dry_run_prices_at_the_pace_this_store_measured_on_this_cpu_kind(tmp_path):
    """A store whose trial runs trained at half costs.py's rate on this CPU kind makes the dry run's hours
    twice as long, and it says which pace it used; runs of another CPU kind do not count."""
    import io

    import torch
    from mlflow.tracking import MlflowClient

    from orchestrator.planning import print_dry_run
    from orchestrator.rules.spec import parse_spec
    from workers.device import hardware

    uri = f"sqlite:///{tmp_path}/mlflow.db"
    spec = parse_spec(f"name: paced\ngrid: {{env: [HalfCheetah-v5], algo: [td3], aux: [fsp], seed: [0]}}\n"
                      f"train: {{steps: 100000}}\ntracking: {{uri: '{uri}'}}\n", check_envs=False)
    before = io.StringIO()
    print_dry_run(spec, before)
    assert "no run of this store measured a rate on this CPU kind" in before.getvalue()
    client = MlflowClient(tracking_uri=uri)
    exp = client.create_experiment("earlier")
    cfg = TrialConfig(env="HalfCheetah-v5", algo="td3", aux="fsp", seed=0, steps=1)
    rate = steps_per_sec(cfg)[0]
    for model, isa in ((hardware(torch.device("cpu"))["cpu_model"], hardware(torch.device("cpu"))["cpu_isa"]),
                       ("Some Other CPU", "none")):
        run = client.create_run(exp, tags={"auxrl.kind": "trial", "env": "HalfCheetah-v5", "algo": "td3",
                                           "aux": "fsp", "seed": "0", "her": "false"}).info.run_id
        client.log_param(run, "cpu_model", model)
        client.log_param(run, "cpu_isa", isa)
        client.log_metric(run, "time/steps_per_sec", rate / 2 if model != "Some Other CPU" else rate * 10)
    after = io.StringIO()
    print_dry_run(spec, after)
    text = after.getvalue()
    assert "x 0.50: the pace 1 trial runs of this store" in text and "trial-hours at the pace measured here" in text
    hours = [float(row.split()[-1]) for out in (before.getvalue(), text)
             for row in out.splitlines() if row.startswith("HalfCheetah-v5")]
    assert abs(hours[1] - 2 * hours[0]) <= 0.02 * hours[1]  # twice as long, to the table's rounding


def test_trials_whose_memory_differs_by_a_few_mb_share_one_request_so_tune_reuses_their_actors():
    """Tune hands a finished trial's worker process to a new trial only if their resource requests are equal;
    a request within 10% of a larger one takes it. Far apart ones (HalfCheetah's 1M buffer, Pendulum's) keep
    their own, and resources.memory, where a spec sets it, is every trial's."""
    from orchestrator.planning import footprints, memory_requests
    from orchestrator.rules.spec import parse_spec

    small = parse_spec("name: g\ngrid: {env: [Pendulum-v1], algo: [td3, sac], aux: [none, rwp, fsp], seed: [0, 1]}\n"
                       "train: {steps: 10000}\n", check_envs=False)
    peaks = {key: f.peak for key, f in footprints(small).items()}
    assert len(set(peaks.values())) > 1  # the cells' own peaks differ (by a few MB)
    requests = memory_requests(small)
    assert set(requests) == set(peaks) and set(requests.values()) == {max(peaks.values())}
    mixed = parse_spec("name: m\ngrid: {env: [Pendulum-v1, HalfCheetah-v5], algo: [td3], aux: [none], seed: [0]}\n"
                       "train: {steps: 1000000}\n", check_envs=False)
    requests = memory_requests(mixed)
    assert requests == {key: f.peak for key, f in footprints(mixed).items()} and len(set(requests.values())) == 2
    fixed = parse_spec("name: f\ngrid: {env: [Pendulum-v1], algo: [td3], aux: [none], seed: [0, 1]}\n"
                       "train: {steps: 1000}\nresources: {memory: 1.5}\n", check_envs=False)
    assert set(memory_requests(fixed).values()) == {int(1.5 * 2**30)}
