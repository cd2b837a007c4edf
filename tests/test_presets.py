"""Presets (workers/presets.py): the authors' column and the original OFENet's, as built, tracked and
overridden; per-algorithm train fields and the explicit score in specs."""

import subprocess
from pathlib import Path

import pytest
import torch
from mlflow.tracking import MlflowClient
from torch import nn

from commands import main as cli
from orchestrator.rules.spec import SpecError, parse_spec
from workers.config import TrialConfig
from workers.presets import PRESETS
from workers.trial import Trial


def linears(module: nn.Module) -> list[nn.Linear]:
    return [m for m in module.modules() if isinstance(m, nn.Linear)]


def is_orthogonal(weight: torch.Tensor) -> bool:
    w = weight if weight.shape[0] <= weight.shape[1] else weight.T  # rows (or columns) orthonormal
    return torch.allclose(w @ w.T, torch.eye(w.shape[0]), atol=1e-5)


def test_the_authors_preset_builds_exactly_the_authors_column():
    """Issue 14's table, left column: SAC alpha fixed at 0.05, log-std in [-20, 2], orthogonal init,
    100 evaluation episodes (TD3: 10); OFENet Adam 1e-3, BatchNorm momentum 0.1 / eps 1e-5."""
    sac = Trial(_authors("sac"))
    try:
        cfg = sac.cfg
        assert cfg.eval_episodes == 100
        assert not cfg.sac.autotune and cfg.sac.init_alpha == 0.05
        assert sac.agent.alpha.item() == pytest.approx(0.05) and not sac.agent.log_alpha.requires_grad
        assert (sac.agent.actor.log_std_min, sac.agent.actor.log_std_max) == (-20.0, 2.0)
        for net in (sac.agent.actor, sac.agent.critic):
            for layer in linears(net):
                assert is_orthogonal(layer.weight.detach()) and not layer.bias.detach().any()
        norms = [m for m in sac.ofenet.modules() if isinstance(m, nn.BatchNorm1d)]
        assert norms and all((m.momentum, m.eps) == (0.1, 1e-5) for m in norms)
        assert sac.aux_learner.optimizer.param_groups[0]["lr"] == 1e-3
    finally:
        sac.close()
    assert _authors("td3").eval_episodes == 10


def _authors(algo: str) -> TrialConfig:
    """A tiny trial on the authors' preset: only sizes set, everything the preset covers left to it."""
    return TrialConfig(env="Pendulum-v1", algo=algo, aux="fsp", seed=0, steps=300, eval_every=150, warmup_steps=100,
                       pretrain_steps=20, batch_size=32, preset="authors", ofenet={"layers": 2, "units": 8},
                       td3={"hidden": (32, 32)}, sac={"hidden": (32, 32)})


def test_without_a_preset_the_models_defaults_are_the_ota2020_column():
    plain, ota = (TrialConfig(env="Pendulum-v1", algo="sac", aux="fsp", seed=0, steps=10, preset=p)
                  for p in (None, "ota2020"))
    assert plain.sac == ota.sac and plain.ofenet == ota.ofenet and plain.eval_episodes == ota.eval_episodes
    assert set(PRESETS) == {"authors", "authors-code", "ota2020"}


def test_every_field_of_a_preset_stays_overridable():
    cfg = TrialConfig(env="Pendulum-v1", algo="sac", aux="fsp", seed=0, steps=10, preset="authors",
                      eval_episodes=7, sac={"init_alpha": 0.2, "autotune": True}, ofenet={"lr": 5e-4})
    assert (cfg.eval_episodes, cfg.sac.init_alpha, cfg.sac.autotune, cfg.ofenet.lr) == (7, 0.2, True, 5e-4)
    assert cfg.sac.log_std_min == -20.0 and cfg.ofenet.bn_momentum == 0.1  # the rest still from the preset
    assert TrialConfig(**cfg.model_dump()) == cfg  # a dumped config reloads to itself


def _tiny_sac_run(tmp_path, preset: str):
    """A 200-step SAC + fsp ``auxrl run`` under ``preset`` into a fresh store: its MLflow run."""
    uri = f"sqlite:///{tmp_path}/store.db"
    assert cli.main(["run", "--env", "Pendulum-v1", "--algo", "sac", "--aux", "fsp", "--seed", "0", "--steps", "200",
                     "--eval-every", "200", "--warmup-steps", "100", "--pretrain-steps", "5", "--layers", "2",
                     "--units", "4", "--preset", preset, "--tracking-uri", uri, "--no-progress"]) == 0
    client = MlflowClient(tracking_uri=uri)
    run = client.search_runs([client.get_experiment_by_name("auxrl").experiment_id])[0]
    return run


def test_auxrl_run_preset_authors_records_the_preset_and_its_values(tmp_path):
    run = _tiny_sac_run(tmp_path, "authors")
    params = run.data.params
    assert params["preset"] == "authors" and run.data.tags["preset"] == "authors"
    assert params["sac.autotune"] == "false" and params["sac.log_std_min"] == "-20"
    assert params["ofenet.lr"] == "0.001" and params["eval_episodes"] == "100"
    assert [v for k, v in params.items() if k.endswith("alpha")] == ["0.05"]  # sac.init_alpha, the fixed one
    assert params["score"] == "return" and run.data.tags["score"] == "return"
    assert not any(k.startswith("her_config.") for k in params)  # no HER: no HER settings


SPEC = """
name: s
preset: authors
grid: {env: [Pendulum-v1, FetchSlideDense-v1], algo: [td3, sac], aux: [none], seed: [0]}
train: {steps: 1000}
sac: {eval_episodes: 50}
overrides:
  FetchSlideDense-v1: {preset: ota2020, td3: {eval_episodes: 7, lr: 0.001}}
"""


def test_a_spec_sets_train_fields_per_algorithm_and_presets_per_env():
    trials = {(t.env, t.algo): t for t in parse_spec(SPEC, check_envs=False).trials()}
    pendulum_td3, pendulum_sac = trials[("Pendulum-v1", "td3")], trials[("Pendulum-v1", "sac")]
    assert (pendulum_td3.eval_episodes, pendulum_sac.eval_episodes) == (10, 50)  # preset's TD3 10, spec's SAC 50
    assert pendulum_sac.preset == "authors" and not pendulum_sac.sac.autotune
    fetch_td3, fetch_sac = trials[("FetchSlideDense-v1", "td3")], trials[("FetchSlideDense-v1", "sac")]
    assert fetch_td3.preset == "ota2020" and fetch_sac.sac.autotune
    assert (fetch_td3.eval_episodes, fetch_td3.td3.lr) == (7, 0.001) and fetch_sac.eval_episodes == 50
    assert pendulum_td3.td3.lr == 3e-4  # an env's override stays in its env


def test_the_score_is_explicit_per_env_and_checked_against_the_env():
    trials = parse_spec(SPEC, check_envs=False).trials()
    assert {t.env: t.score_name for t in trials} == {"Pendulum-v1": "return", "FetchSlideDense-v1": "success_any"}
    assert {t.env: t.score_metric for t in trials}["FetchSlideDense-v1"] == "eval/success_any"
    chosen = parse_spec(SPEC.replace("FetchSlideDense-v1: {", "FetchSlideDense-v1: {score: success_rate, "),
                        check_envs=False).trials()
    assert {t.env: t.score_name for t in chosen}["FetchSlideDense-v1"] == "success_rate"
    with pytest.raises(SpecError, match="Pendulum-v1 reports no success"):
        parse_spec(SPEC.replace("preset: authors", "preset: authors\nscore: success_any"))
    with pytest.raises(SpecError, match=r"preset \(line 3\): unknown preset 'author'"):
        parse_spec(SPEC.replace("preset: authors", "preset: author"), check_envs=False)


def test_the_paper_grid_dry_run_shows_preset_sac_evaluation_and_fetch_score():
    import io

    from orchestrator.planning import print_dry_run
    from orchestrator.rules.spec import load_spec

    out = io.StringIO()
    print_dry_run(load_spec("experiments/paper.yaml", check_envs=False), out)
    rows = [line.split() for line in out.getvalue().splitlines()[1:] if line.startswith(("Pendulum", "Fetch"))]
    # env algo aux seed her steps warm-up ofenet preset eval-episodes score
    assert {r[8] for r in rows} == {"authors"}
    assert {r[9] for r in rows if r[0] == "Pendulum-v1" and r[1] == "sac"} == {"100"}
    assert {r[9] for r in rows if r[0] == "Pendulum-v1" and r[1] == "td3"} == {"10"}
    assert {r[10] for r in rows if r[0] == "FetchSlideDense-v1"} == {"success_any"}
    assert {r[10] for r in rows if r[0] == "Pendulum-v1"} == {"return"}


def test_the_dry_run_columns_line_up_whatever_the_lengths_of_the_names():
    """A combination's name (fsp+rwp) or a long env id widens its column instead of pushing the row's later
    fields out from under their headings."""
    import io

    from orchestrator.planning import print_dry_run
    from orchestrator.rules.spec import load_spec

    out = io.StringIO()
    print_dry_run(load_spec("experiments/halfcheetah_combo.yaml", check_envs=False), out)
    header, *rows = [line for line in out.getvalue().splitlines() if line.startswith(("env ", "HalfCheetah"))]
    assert len(rows) == 5 and any(" fsp+rwp " in row for row in rows)
    her, score = header.index("her"), header.index("score")
    for row in rows:
        assert row[her:her + 5] == "false" and row[score:score + 6] == "return", (header, row)


def _cfg(env: str, algo: str, preset: str | None, **kw) -> TrialConfig:
    return TrialConfig(env=env, algo=algo, aux="fsp", seed=0, steps=3_000_000, preset=preset, **kw)


def test_authors_keeps_the_protocol_the_text_states_and_authors_code_takes_the_codes():
    """docs/fidelity.md: rows 1, 3, 5 and 7 as each preset decides them (row 2, FetchSlide's 31-dim target,
    holds under every preset: the text and the code agree)."""
    for preset in ("authors", "authors-code"):
        td3 = _cfg("HalfCheetah-v2", "td3", preset)
        assert td3.ofenet.batch == ("shared" if preset == "authors" else "separate")  # row 1
        assert td3.buffer_size == 1_000_000  # TD3: Fujimoto's 1M in both
        assert (td3.ofenet.lr, td3.eval_episodes) == (1e-3, 10)
        fetch_sac = _cfg("FetchSlideDense-v1", "sac", preset)
        fetch_her = _cfg("FetchSlideDense-v1", "sac", preset, her=True)
        fetch_td3 = _cfg("FetchSlideDense-v1", "td3", preset)
        widths = (fetch_sac.ofenet_layers, fetch_sac.ofenet_units)
        assert widths == ((8, 30) if preset == "authors" else (6, 40))  # row 3: agent/sac.py lacks Fetch
        # HER runs take the code's values too (the paper's HER code is not public): SAC+HER as SAC
        assert (fetch_her.ofenet_layers, fetch_her.ofenet_units) == widths
        assert fetch_td3.ofenet_layers == 8  # TD3's main.py lists Fetch: Table 1
        assert fetch_sac.ofenet.predict_goals  # row 2
        pendulum, humanoid = _cfg("Pendulum-v1", "sac", preset), _cfg("Humanoid-v2", "sac", preset)
        assert (pendulum.sac.max_action, humanoid.sac.max_action) == \
            ((None, None) if preset == "authors" else (1.0, 0.4))  # row 5
        assert humanoid.buffer_size == 3_000_000  # row 7: train.yaml's capacity = the run's steps
        assert (pendulum.warmup, pendulum.pretrain) == (1_000, 1_000)  # row 4: the text (and runs.sh)
    plain = _cfg("Humanoid-v2", "sac", None)
    assert (plain.ofenet.batch, plain.sac.max_action, plain.buffer_size) == ("shared", None, 1_000_000)


def test_fetchslide_is_evaluated_over_100_episodes_under_every_preset_and_agent_unless_the_trial_says():
    """Sect. 5 ("in how many cases out of 100") and the authors' code: the env's count wins over a preset's
    per-agent one (TD3's 10 elsewhere), so success moves in steps of 0.01, not 0.1; a trial's own value wins."""
    for preset in (None, *PRESETS):
        for algo in ("td3", "sac"):
            for her in (False, True):
                assert _cfg("FetchSlideDense-v1", algo, preset, her=her).eval_episodes == 100, (preset, algo, her)
        assert _cfg("HalfCheetah-v5", "td3", preset).eval_episodes == 10
    assert _cfg("FetchSlideDense-v4", "td3", "authors", eval_episodes=20).eval_episodes == 20


def test_a_spec_or_flag_still_wins_over_the_conditional_values():
    cfg = _cfg("FetchSlideDense-v1", "sac", "authors-code", ofenet={"layers": 8, "batch": "shared"},
               sac={"max_action": 0.5}, buffer_size=500_000)
    assert (cfg.ofenet_layers, cfg.ofenet_units, cfg.ofenet.batch) == (8, 40, "shared")
    assert (cfg.sac.max_action, cfg.buffer_size) == (0.5, 500_000)
    assert TrialConfig(**cfg.model_dump()) == cfg


@pytest.mark.parametrize(("field", "value", "message"), [
    ("ofenet", {"batch": "twice"}, "ofenet.batch: Input should be 'shared' or 'separate'"),
    ("sac", {"max_action": 0}, "sac.max_action: Input should be greater than 0"),
    ("ofenet", {"predict_goals": "maybe"}, "ofenet.predict_goals: Input should be a valid boolean"),
])
def test_new_fields_refuse_bad_values_naming_the_field(field, value, message):
    from pydantic import ValidationError

    from workers.config import describe_validation_error

    with pytest.raises(ValidationError) as err:
        TrialConfig(env="Pendulum-v1", algo="sac", aux="fsp", seed=0, steps=10, **{field: value})
    assert message in describe_validation_error(err.value)


def test_auxrl_run_records_the_new_fields_as_params(tmp_path):
    run = _tiny_sac_run(tmp_path, "authors-code")
    params = run.data.params
    assert run.data.tags["preset"] == "authors-code"
    assert (params["ofenet.batch"], params["ofenet.predict_goals"], params["sac.max_action"]) == \
        ("separate", "true", "1")
    assert params["buffer_size"] == "3000000" and params["sac.autotune"] == "false"
    head = subprocess.run(["git", "-C", str(Path(__file__).resolve().parents[1]), "rev-parse", "HEAD"],
                          capture_output=True, text=True, check=True).stdout.strip()
    assert run.data.tags["auxrl.commit"] == head  # the code that made the run (issue 24, item 4)


def test_a_grid_started_before_the_new_fields_keeps_its_digest():
    """Specs' digests leave the fields added by issue 24 out at their defaults: experiments/halfcheetah_cpu.yaml
    has the digest auxrl gave it before (commit 3ba0ac7), so its running grid still resumes. A grid with a goal
    env keeps predict_goals in it: FetchSlide's target changed (25 -> 31 dims), and such a grid is refused."""
    from orchestrator.rules.spec import load_spec

    assert load_spec("experiments/halfcheetah_cpu.yaml", check_envs=False).digest() == "042f1ad0cafc"
    base = "name: d\ngrid: {env: [ENV], algo: [td3], aux: [fsp], seed: [0]}\ntrain: {steps: 100}\n"
    for env, kept in (("Pendulum-v1", False), ("FetchSlideDense-v1", True)):
        plain = parse_spec(base.replace("ENV", env), check_envs=False).digest()
        shared = parse_spec(base.replace("ENV", env) + "ofenet: {batch: shared}\n", check_envs=False).digest()
        separate = parse_spec(base.replace("ENV", env) + "ofenet: {batch: separate}\n", check_envs=False).digest()
        goals = parse_spec(base.replace("ENV", env) + "ofenet: {predict_goals: false}\n", check_envs=False).digest()
        assert plain == shared and separate != plain and goals != plain
        spec = parse_spec(base.replace("ENV", env), check_envs=False)
        assert ("predict_goals" in spec._without_added_defaults(spec.model_dump(mode="json"))["ofenet"]) == kept
