"""One home for each concept (issue 22): the task registry and its weighted combinations, the agent
registry (a third agent registered here, in the test, runs through spec validation, --dry-run and a
tiny trial recorded in MLflow without touching any other module)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from mlflow.tracking import MlflowClient
from pydantic import Field
from torch import nn

from commands import main as cli
from orchestrator.rules.spec import SpecError, parse_spec
from tests.conftest import tiny
from tests.test_auxiliary import hand_made_batch
from workers.agents import AGENTS, register_agent
from workers.auxiliary import AuxTaskError, canonical, parse_objective
from workers.nets import adam, mlp
from workers.strict import StrictModel
from workers.trial import Trial, run_trial


@pytest.mark.parametrize(("spelling", "name"), [
    ("fsp", "fsp"), ("rwp+fsp", "fsp+rwp"), ("fsp+rwp", "fsp+rwp"), ("fsp + 0.5*rwp", "fsp+0.5*rwp"),
    ("0.5*rwp+fsp", "fsp+0.5*rwp"), ("1*fsp", "fsp"), ("2*fsdp+fsp+0.25*rwp", "2*fsdp+fsp+0.25*rwp"), ("none", "none"),
])
def test_every_combination_has_one_spelling(spelling, name):
    assert canonical(spelling) == name


@pytest.mark.parametrize(("spelling", "message"), [
    ("fsp+inv", "'inv' is refused: the inverse dynamics task"),
    ("fsp+fsq", "unknown auxiliary task 'fsq'"),
    ("fsp+fsp", "fsp is given twice"),
    ("rwp+0*fsp", "the weight of fsp must be a positive number, not '0'"),
    ("rwp+-1*fsp", "the weight of fsp must be a positive number"),
    ("rwp+x*fsp", "the weight of fsp must be a positive number, not 'x'"),
    ("rwp+nan*fsp", "the weight of fsp must be a positive number, not 'nan'"),
    ("none+fsp", "'none' (the baseline, no OFENet) cannot be part of a combination"),
    ("fsp+", "cannot read the part ''"),
])
def test_bad_combinations_are_refused_naming_the_part(spelling, message):
    with pytest.raises(AuxTaskError, match=None) as caught:
        canonical(spelling)
    assert message in str(caught.value)


def test_a_combination_predicts_the_concatenated_targets_and_weighs_each_parts_own_mse():
    objective = parse_objective("fsp+0.5*rwp")
    batch = hand_made_batch()  # obs dim 3, two transitions
    assert objective.width(3) == 3 + 1
    target = objective.target(batch, 3)
    assert target.tolist() == [[*batch.next_obs[0].tolist(), batch.rew[0].item()],
                               [*batch.next_obs[1].tolist(), batch.rew[1].item()]]
    prediction = torch.zeros_like(target)
    total, parts = objective.loss(prediction, target, 3)
    fsp = float((batch.next_obs ** 2).mean())  # each part's own mean: a 3-wide target does not outweigh a 1-wide one
    rwp = float((batch.rew ** 2).mean())
    assert parts["fsp"].item() == pytest.approx(fsp) and parts["rwp"].item() == pytest.approx(rwp)
    assert total.item() == pytest.approx(fsp + 0.5 * rwp)
    single, none = parse_objective("fsp").loss(prediction[:, :3], target[:, :3], 3)
    assert none == {} and single.item() == pytest.approx(fsp)  # a single task: its plain MSE, as before


def test_a_trial_with_a_combination_logs_each_part_beside_the_total():
    records = []
    curve = run_trial(tiny(aux="rwp+fsp"), lambda step, metrics: records.append(metrics), progress=False)
    trial_keys = {k for m in records for k in m}
    assert {"aux/loss", "aux/loss/fsp", "aux/loss/rwp"} <= trial_keys
    assert all(np.isfinite(e.ret) for e in curve)
    cfg = tiny(aux="rwp+fsp")
    assert cfg.aux == "fsp+rwp" and cfg.key.split("/")[2] == "fsp+rwp" and cfg.run_name.startswith("fsp+rwp s0")
    trial = Trial(cfg)
    assert trial.ofenet.head.out_features == 3 + 1  # Pendulum: fsp's 3 dims and rwp's 1
    trial.close()


def test_a_spec_takes_combinations_in_one_spelling(tmp_path):
    text = ("name: c\ngrid: {env: [Pendulum-v1], algo: [td3], aux: [none, fsp, 'rwp+fsp', 'fsp+0.5*rwp'], "
            "seed: [0]}\ntrain: {steps: 2000, eval_every: 1000}\n")
    spec = parse_spec(text, check_envs=False)
    assert [t.aux for t in spec.trials()] == ["none", "fsp", "fsp+rwp", "fsp+0.5*rwp"]
    with pytest.raises(SpecError, match=r"grid.aux \(line 2\): aux lists fsp\+rwp more than once"):
        parse_spec(text.replace("'fsp+0.5*rwp'", "'fsp+rwp'"), check_envs=False)
    with pytest.raises(SpecError, match=r"grid.aux \(line 2\): auxiliary task 'fsp\+0\*rwp': the weight of rwp"):
        parse_spec(text.replace("'fsp+0.5*rwp'", "'fsp+0*rwp'"), check_envs=False)


class RandomConfig(StrictModel):
    """A minimal third agent's hyperparameters."""

    lr: float = Field(1e-3, gt=0, description="Adam learning rate")


class RandomAgent:
    """Uniform random actions; its 'update' fits a linear critic to rewards (so it trains something). It follows
    the Agent protocol by hand, without TorchAgent: its action scale too."""

    action_scale = None  # actions rescaled to the env's bounds

    def __init__(self, features, act_dim: int, cfg: RandomConfig, device: torch.device):
        self.features, self.act_dim, self.device = features, act_dim, device
        self.critic = mlp(features.obs_act_dim, (8,), 1).to(device)
        self.optimizer = adam(self.critic.parameters(), lr=cfg.lr)
        self.rng = np.random.default_rng(0)

    def act(self, obs, *, deterministic):
        return self.rng.uniform(-1, 1, self.act_dim).astype(np.float32)

    def policy(self, obs):
        return np.zeros((len(obs), self.act_dim), dtype=np.float32)

    def update(self, batch):
        with self.features.agent_view(), torch.no_grad():
            z_oa = self.features.z_oa(self.features.z_o(batch.obs), batch.act)
        loss = nn.functional.mse_loss(self.critic(z_oa).squeeze(-1), batch.rew)
        self.optimizer.zero_grad()
        loss.backward()
        self.optimizer.step()
        return {"train/critic_loss": loss.item()}

    def modules(self):
        return {"critic": self.critic}

    def trained(self):
        return ("critic",)

    def state_dict(self):
        return {"critic": self.critic.state_dict(), "optimizer": self.optimizer.state_dict()}

    def load_state_dict(self, state):
        self.critic.load_state_dict(state["critic"])
        self.optimizer.load_state_dict(state["optimizer"])


@pytest.fixture
def third_agent():
    register_agent("rand", RandomAgent, RandomConfig)
    yield "rand"
    AGENTS.pop("rand")


def test_a_third_agent_registered_in_a_test_runs_through_spec_dry_run_and_a_recorded_trial(third_agent, tmp_path,
                                                                                          monkeypatch, capsys):
    spec = tmp_path / "spec.yaml"
    spec.write_text("name: third\ngrid: {env: [Pendulum-v1], algo: [td3, rand], aux: [none, fsp], seed: [0]}\n"
                    "train: {steps: 300, eval_every: 150, eval_episodes: 1, warmup_steps: 100, batch_size: 32}\n")
    monkeypatch.chdir(tmp_path)
    assert cli.main(["submit", str(spec), "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "4 trials" in out and out.count(" rand ") == 2
    uri = f"sqlite:///{tmp_path}/store.db"
    code = cli.main(["run", "--env", "Pendulum-v1", "--algo", "rand", "--aux", "fsp", "--seed", "0", "--steps", "300",
                     "--eval-every", "150", "--eval-episodes", "1", "--warmup-steps", "100", "--batch-size", "32",
                     "--layers", "2", "--units", "4", "--log-every", "100", "--no-progress", "--tracking-uri", uri])
    assert code == 0, capsys.readouterr().err
    client = MlflowClient(tracking_uri=uri)
    (run,) = client.search_runs([client.get_experiment_by_name("auxrl").experiment_id])
    assert run.info.status == "FINISHED" and run.data.tags["algo"] == "rand"
    assert run.data.params["rand.lr"] == "0.001" and "td3.tau" not in run.data.params
    losses = [m.value for m in client.get_metric_history(run.info.run_id, "train/critic_loss")]
    assert losses and all(math.isfinite(v) for v in losses)


def test_imports_run_one_way_spec_to_dashboards_and_the_command_line_sits_above_them():
    """workers/ import neither ray nor mlflow nor anything above them; orchestrator/ never imports the
    dashboards or the command line; dashboards/ never the command line (issue 22: one arrow ran back up)."""
    import ast
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    forbidden = {"workers": {"ray", "mlflow", "orchestrator", "dashboards", "commands"},
                 "orchestrator": {"dashboards", "commands"}, "dashboards": {"commands"}}
    found = []
    for floor, banned in forbidden.items():
        for path in (root / floor).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text())):
                names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                    [node.module] if isinstance(node, ast.ImportFrom) and node.module else []
                found += [f"{path.relative_to(root)}: {n}" for n in names if n.split(".")[0] in banned]
    assert found == []
