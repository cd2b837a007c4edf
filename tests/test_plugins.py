"""Plugins (issue 36): tasks and agents registered by modules outside auxrl, named in a spec or by --plugin.

The two example plugins (examples/kstep_forward.py: a 3-step forward prediction that needs the next three
observations; examples/ddpg.py: OurDDPG) run through ``auxrl run`` and a grid on a real local Ray with a real
MLflow store; the replay buffer's ``NextObs`` is checked against the transitions it was given, HER's too; and
plugins that are missing, fail, clash or compute a bad target are refused in one line before anything runs.
(On the local cluster, where the plugin must be shipped to another node: tests/test_cluster.py.)
"""

from __future__ import annotations

import importlib
import math
import os
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
from mlflow.tracking import MlflowClient

from commands import main as cli
from tests.test_grid import children, spec_text, write_spec
from workers import plugins
from workers.agents import AGENTS
from workers.auxiliary import TASKS
from workers.her import HERConfig, HerReplayBuffer
from workers.registry import BUILT_IN
from workers.replay import KStepReturn, NextActions, NextDones, NextObs, NextRewards, ReplayBuffer

EXAMPLES = ("examples.kstep_forward", "examples.ddpg")


@pytest.fixture
def fresh_registry():
    """Whatever a test's plugins register is gone after it (the examples stay: other tests share them)."""
    tasks, agents, loaded, modules, path = set(TASKS), set(AGENTS), set(plugins.LOADED), set(sys.modules), sys.path[:]
    probed = os.environ.get(plugins.PROBED)
    yield
    if probed is None:  # the probes this test's plugins had: a later test's plugin of the same name probes again
        os.environ.pop(plugins.PROBED, None)
    else:
        os.environ[plugins.PROBED] = probed
    sys.path[:] = path  # the loader appended the test's directory
    importlib.invalidate_caches()
    for name in set(TASKS) - tasks:
        del TASKS[name]
    for name in set(AGENTS) - agents:
        del AGENTS[name]
    for name in set(plugins.LOADED) - loaded:
        del plugins.LOADED[name]
    for name in set(sys.modules) - modules:
        if name.startswith("myplug"):
            del sys.modules[name]


# --- what a task may ask of the replay buffer ---------------------------------------------------------------
def _filled(buffer, episodes: list[int]) -> dict[float, list[float]]:
    """Episodes of the given lengths (the last one still running) with observations 0, 1, 2, ... (unique), and
    for each observation value the observations that follow it in its episode, its final one included."""
    following, value = {}, 0.0
    for number, length in enumerate(episodes):
        values = [value + i for i in range(length + 1)]  # o_0 ... o_length
        for t in range(length):
            ended = t == length - 1 and number < len(episodes) - 1
            buffer.add(np.array([values[t], 0.0, 0.0], np.float32), np.zeros(1, np.float32), 0.0,
                       np.array([values[t + 1], 0.0, 0.0], np.float32), False, ended)
            following[values[t]] = values[t + 1:]
        value += length + 1
    return following


@pytest.mark.parametrize("capacity", [64, 9])  # 9: the buffer has wrapped, its oldest episodes half overwritten
def test_next_obs_are_the_episodes_next_observations_and_stop_at_its_end(capacity):
    buffer = ReplayBuffer(3, 1, capacity, seed=0, needs=(NextObs(3),))
    following = _filled(buffer, [4, 2, 5, 3])
    batch = buffer.sample(256)
    ahead, valid = batch.extras["next_obs_3"], batch.extras["next_obs_3_valid"]
    assert ahead.shape == (256, 3, 3) and valid.shape == (256, 3)
    for obs, rows, ok in zip(batch.obs[:, 0].tolist(), ahead[:, :, 0].tolist(), valid.tolist(), strict=True):
        after = following[obs][:3]  # o_{t+1} ... up to the episode's end (the running one's newest)
        assert rows == after + [after[-1]] * (3 - len(after)), (obs, rows)
        assert ok == [1.0] * len(after) + [0.0] * (3 - len(after)), (obs, ok)
    assert torch.equal(ahead[:, 0], batch.next_obs)


def test_her_batches_carry_next_obs_with_the_relabelled_goal():
    dims = {"observation": 2, "achieved_goal": 1, "desired_goal": 1}
    buffer = HerReplayBuffer(4, 1, 200, seed=0, key_dims=dims, compute_reward=lambda a, g, _: -np.abs(a - g)[:, 0],
                             cfg=HERConfig(), needs=(NextObs(2),))
    rng = np.random.default_rng(0)
    for episode in range(6):
        goal = float(episode)
        obs = np.array([0.0, 0.0, 0.0, goal], np.float32)
        for t in range(10):
            nxt = np.array([t + 1.0, rng.standard_normal(), rng.standard_normal(), goal], np.float32)
            buffer.add(obs, np.zeros(1, np.float32), 0.0, nxt, False, t == 9)
            obs = nxt
    batch = buffer.sample(128)
    ahead = batch.extras["next_obs_2"]
    assert ahead.shape == (128, 2, 4) and torch.isfinite(ahead).all()
    # Relabelled or not, every later step of a transition carries the goal its observation carries.
    assert torch.equal(ahead[:, 0, 3], batch.obs[:, 3]) and torch.equal(ahead[:, 1, 3], batch.obs[:, 3])
    assert torch.equal(ahead[:, 0], batch.next_obs)
    relabelled = batch.obs[:, 3] != batch.obs[:, 3].round()  # achieved goals are random, real goals integers
    assert relabelled.any() and (~relabelled).any()


@pytest.mark.parametrize("capacity", [64, 7])  # 7: wrapped, the oldest episode half overwritten
def test_rewards_actions_dones_and_k_step_returns_follow_each_transitions_episode(capacity):
    """Issue 49, item 7: three episodes (terminated, truncated, still running), every stored value its own number
    (observation t+v, reward t+v, action 10(t+v)), each need against the episode by hand."""
    needs = (NextRewards(3), NextActions(2), NextDones(3), KStepReturn(3, 0.5))
    buffer = ReplayBuffer(1, 1, capacity, seed=0, needs=needs)
    episodes = {}  # first observation of each step -> (its episode's values from it on, how the episode ended)
    for base, (length, how) in zip((0, 100, 200), ((4, "terminated"), (3, "truncated"), (2, "running")),
                                     strict=True):
        values = [base + t for t in range(length)]
        for t, v in enumerate(values):
            last = t == length - 1
            buffer.add(np.array([v], np.float32), np.array([10.0 * v], np.float32), float(v),
                       np.array([v + 1], np.float32), last and how == "terminated", last and how == "truncated")
            episodes[v] = (values[t:], how)
    batch = buffer.sample(300)
    for i, v in enumerate(batch.obs[:, 0].tolist()):
        rest, how = episodes[v]
        rewards = [*rest, 0.0, 0.0, 0.0][:3]
        inside = [1.0] * min(3, len(rest)) + [0.0] * (3 - min(3, len(rest)))
        assert batch.extras["next_rew_3"][i].tolist() == rewards
        assert batch.extras["next_rew_3_valid"][i].tolist() == inside
        after = [10.0 * x for x in rest[1:3]]
        assert batch.extras["next_act_2"][i, :, 0].tolist() == [*after, 0.0, 0.0][:2]
        assert batch.extras["next_act_2_valid"][i].tolist() == [1.0] * len(after) + [0.0] * (2 - len(after))
        dones = [1.0 if how == "terminated" and j == len(rest) - 1 else 0.0 for j in range(3)]
        assert batch.extras["next_done_3"][i].tolist() == dones
        to_go = sum(r * 0.5 ** j for j, r in enumerate(rest[:3]))
        whole = len(rest) >= 3 or how == "terminated"  # a time limit or the newest step cut the rest short
        assert batch.extras["kstep_return_3_0.5"][i].item() == pytest.approx(to_go), (v, rest)
        assert batch.extras["kstep_return_3_0.5_valid"][i].item() == float(whole), (v, rest, how)


def test_her_batches_carry_the_rewards_of_the_relabelled_goal():
    dims = {"observation": 2, "achieved_goal": 1, "desired_goal": 1}

    def reward(achieved, goal, _):
        return -np.abs(achieved - goal)[:, 0]

    buffer = HerReplayBuffer(4, 1, 200, seed=0, key_dims=dims, compute_reward=reward, cfg=HERConfig(),
                             needs=(NextObs(3), NextRewards(3), KStepReturn(3, 0.9)))
    rng = np.random.default_rng(0)
    for episode in range(6):
        obs = np.array([0.0, 0.0, 0.0, float(episode)], np.float32)
        for t in range(10):
            nxt = np.array([t + 1.0, 0.0, rng.standard_normal(), float(episode)], np.float32)
            buffer.add(obs, np.zeros(1, np.float32), float(reward(nxt[None, 2:3], nxt[None, 3:4], None)[0]), nxt,
                       False, t == 9)
            obs = nxt
    batch = buffer.sample(256)
    ahead, rewards, valid = (batch.extras[k].numpy() for k in ("next_obs_3", "next_rew_3", "next_rew_3_valid"))
    goal = batch.obs[:, 3].numpy()[:, None]
    expected = -np.abs(ahead[:, :, 2] - goal) * valid  # each step's achieved goal against the batch's goal
    assert np.allclose(rewards, expected) and np.allclose(rewards[:, 0], batch.rew.numpy())
    assert np.allclose(batch.extras["kstep_return_3_0.9"].numpy(), (rewards * 0.9 ** np.arange(3)).sum(axis=1))
    relabelled = goal[:, 0] != np.round(goal[:, 0])
    assert relabelled.any() and (~relabelled).any()


def test_a_need_with_a_bad_argument_is_refused_at_once():
    for bad in (lambda: NextRewards(0), lambda: NextActions(True), lambda: KStepReturn(5, 1.5)):
        with pytest.raises(ValueError, match=r"k must be a positive int|a discount in"):
            bad()


# --- the example plugins, end to end -------------------------------------------------------------------------
def test_the_example_plugins_run_through_auxrl_run_and_record_their_code(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path.parent)  # anywhere: the examples are found on the path the checkout is on
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    args = ["run", "--env", "Pendulum-v1", "--algo", "ddpg", "--aux", "fsp3", "--seed", "0", "--steps", "300",
            "--eval-every", "150", "--eval-episodes", "1", "--warmup-steps", "100", "--pretrain-steps", "10",
            "--batch-size", "32", "--tracking-uri", uri, "--no-progress", *(f"--plugin={m}" for m in EXAMPLES)]
    assert cli.main(args) == 0, capsys.readouterr().err
    client = MlflowClient(uri)
    run, = client.search_runs([client.get_experiment_by_name("auxrl").experiment_id])
    assert run.info.status == "FINISHED"
    assert run.data.tags["algo"] == "ddpg" and run.data.tags["aux"] == "fsp3"
    labels = run.data.tags["auxrl.plugins"].split(", ")
    assert labels[0] == "examples.kstep_forward sha256:" + plugins.LOADED["examples.kstep_forward"].version[7:]
    assert labels[1] == "examples.ddpg 1.1"
    assert run.data.params["ddpg.lr"] == "0.0003" and "td3.lr" not in run.data.params
    history = client.get_metric_history(run.info.run_id, "eval/return")
    assert [m.step for m in sorted(history, key=lambda m: m.step)] == [0, 150, 300]
    assert all(math.isfinite(m.value) for m in history)
    # Its config.yaml names the plugins: `auxrl run --config` reruns it with no flag but the file's.
    config = client.download_artifacts(run.info.run_id, "config.yaml", str(tmp_path))
    text = Path(config).read_text()
    assert "plugins:\n- examples.kstep_forward\n- examples.ddpg\n" in text and "\nddpg:\n" in text
    assert cli.main(["run", "--config", config, "--tracking-uri", uri, "--no-progress"]) == 0
    again = next(r for r in client.search_runs([run.info.experiment_id]) if r.info.run_id != run.info.run_id)
    assert sorted((m.step, m.value) for m in client.get_metric_history(again.info.run_id, "eval/return")) == \
        sorted((m.step, m.value) for m in history)


def test_a_grid_with_plugins_records_them_and_resumes_only_with_them(tmp_path, local_ray, capsys):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    text = spec_text("plugged", algos="[td3, ddpg]", aux="[none, fsp3]", seeds="[0]",
                     extra="plugins: [examples.kstep_forward]\n")
    path = write_spec(tmp_path, text)
    code = cli.main(["submit", str(path), "--tracking-uri", uri, "--no-progress", "--plugin", "examples.ddpg"])
    assert code == 0, capsys.readouterr().err
    client = MlflowClient(uri)
    _, kids = children(client, "plugged")
    assert len(kids) == 4 and {r.info.status for r in kids} == {"FINISHED"}
    assert {(r.data.tags["algo"], r.data.tags["aux"]) for r in kids} == \
        {("td3", "none"), ("td3", "fsp3"), ("ddpg", "none"), ("ddpg", "fsp3")}
    assert all("examples.kstep_forward sha256:" in r.data.tags["auxrl.plugins"] for r in kids)
    out = capsys.readouterr().out
    assert "ddpg" in out and "fsp3" in out  # the final score table names them like any built-in
    # Resumed without the plugin --plugin gave: refused in one line naming it, before the spec is read.
    assert cli.main(["submit", str(path), "--tracking-uri", uri, "--resume", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == ("auxrl submit: error: grid 'plugged' was started with plugin examples.ddpg (1.1): resume it with "
                   "--plugin examples.ddpg (or list it under plugins: in the spec)")
    # The dry run prices the plugin's agent as its registration says.
    assert cli.main(["submit", str(path), "--dry-run", "--plugin", "examples.ddpg"]) == 0
    assert "ddpg: no rates measured, priced as td3's" in capsys.readouterr().out


def test_auxrl_tune_searches_a_plugin_task_under_a_plugin_agent(tmp_path, monkeypatch, capsys):
    """``auxrl tune --plugin``: the study's trials run on Ray workers, which import the plugins from the job's
    runtime_env; the baseline it runs first, the study and its trials all record the plugins' code."""
    import ray

    monkeypatch.chdir(tmp_path)
    spec = tmp_path / "spec.yaml"
    spec.write_text(textwrap.dedent(f"""\
        name: tp
        grid: {{env: [Pendulum-v1], algo: [ddpg], aux: [fsp3], seed: [0]}}
        train: {{steps: 300, eval_every: 150, eval_episodes: 1, warmup_steps: 100, pretrain_steps: 10, batch_size: 32}}
        ddpg: {{hidden: [32, 32]}}
        tune: {{n_trials: 2, seeds: [0], space: {{units: [4, 8]}}, asha: {{grace_period: 150}}}}
        execution: {{storage_path: {tmp_path / "ray"}}}
        """))
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    try:
        code = cli.main(["tune", str(spec), "--tracking-uri", uri, *(f"--plugin={m}" for m in EXAMPLES)])
    finally:
        ray.shutdown()
    assert code == 0, capsys.readouterr().err
    client = MlflowClient(uri)
    # The study in the spec's experiment; the references it is read against in the tuner's own (tuning_references).
    runs = client.search_runs([e.experiment_id for e in client.search_experiments()
                               if e.name == "tp" or e.name.startswith("tp.tune-references.")])
    kinds = {}
    for run in runs:
        kinds.setdefault(run.data.tags.get("auxrl.kind"), []).append(run)
    assert len(kinds["study"]) == 1 and len(kinds["tuning-trial"]) == 2
    baseline, = (r for r in kinds["trial"] if r.data.tags["aux"] == "none")  # ddpg's baseline, run first
    default, = (r for r in kinds["trial"] if r.data.tags["aux"] == "fsp3")  # the plugin task at default widths
    assert default.info.status == "FINISHED" and default.data.tags["algo"] == "ddpg"
    assert baseline.info.status == "FINISHED" and baseline.data.tags["algo"] == "ddpg"
    for run in [*kinds["study"], *kinds["tuning-trial"], baseline, default]:
        assert run.data.tags["auxrl.plugins"].startswith("examples.kstep_forward sha256:"), run.data.tags
        assert run.data.tags["auxrl.plugins"].endswith(", examples.ddpg 1.1")
    assert {r.data.tags["study"] for r in kinds["tuning-trial"]} == {"tp.Pendulum-v1.ddpg.fsp3"}
    assert all(math.isfinite(r.data.metrics["objective"]) for r in kinds["tuning-trial"])
    assert "units:" in (tmp_path / "tp.best.yaml").read_text()


# --- bad plugins -----------------------------------------------------------------------------------------------
GOOD_TASK = """
from workers.auxiliary import AuxTask, register_task
register_task(AuxTask("{name}", "test task", width=lambda d: {width}, target=lambda b, d: {target}))
"""


def _plugin(tmp_path, name: str, source: str) -> str:
    (tmp_path / f"{name}.py").write_text(textwrap.dedent(source))
    return name


@pytest.mark.parametrize(("source", "message"), [
    (None, "plugin myplug_x: no such module on the Python path or in the current directory"),
    ("raise RuntimeError('no licence for the simulator')",
     "plugin myplug_x: failed to import: RuntimeError: no licence for the simulator"),
    ("import numpy_that_is_not_installed", "plugin myplug_x: failed to import: ModuleNotFoundError: No module named "
     "'numpy_that_is_not_installed'"),
    (GOOD_TASK.format(name="fsp", width="d", target="b.next_obs[:, :d]"),
     "plugin myplug_x: failed to import: ValueError: cannot register auxiliary task 'fsp': a built-in one has that "
     "name; choose another"),
    (GOOD_TASK.format(name="none", width="1", target="b.rew[:, None]"),
     "cannot register auxiliary task 'none': it is the baseline (no OFENet)"),
    ("from workers.agents import register_agent\nfrom workers.td3 import TD3Config\nfrom workers.td3_torch import TD3\n"
     "register_agent('steps', TD3, TD3Config)", "cannot register agent 'steps': a field of"),
])
def test_a_plugin_that_cannot_be_used_is_refused_in_one_line_before_anything_runs(
        tmp_path, monkeypatch, capsys, fresh_registry, source, message):
    monkeypatch.chdir(tmp_path)
    if source is not None:
        _plugin(tmp_path, "myplug_x", source)
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    path = write_spec(tmp_path, spec_text("bad", algos="[td3]", aux="[fsp]", seeds="[0]"))
    for argv in (["submit", str(path), "--tracking-uri", uri], ["run", "--env", "Pendulum-v1", "--algo", "td3",
                 "--aux", "fsp", "--seed", "0", "--steps", "300", "--tracking-uri", uri]):
        assert cli.main([*argv, "--plugin", "myplug_x"]) == 2
        err = capsys.readouterr().err.strip()
        assert message in err and "\n" not in err and "Traceback" not in err, err
        assert err.startswith(f"auxrl {argv[0]}: error: ")
    assert not (tmp_path / "mlflow.db").exists() and not (tmp_path / "ray").exists()  # nothing recorded, no grid


@pytest.mark.parametrize(("width", "target", "message"), [
    ("d", "b.next_obs[:, :1]", "its target has shape (8, 1) for a batch of 8, not (8, 3)"),
    ("1", "b.rew", "its target has shape (8,) for a batch of 8, not (8, 1)"),
    ("1", "b.rew[:, None] / 0 * 0", "its target holds NaN or infinite values"),
    ("1", "b.extras['next_obs_9']", "its target failed on a sampled batch of 8: KeyError: 'next_obs_9'"),
])
def test_a_plugin_task_with_a_bad_target_is_refused_naming_it_before_any_trial(
        tmp_path, monkeypatch, capsys, fresh_registry, width, target, message):
    monkeypatch.chdir(tmp_path)
    _plugin(tmp_path, "myplug_t", GOOD_TASK.format(name="mytask", width=width, target=target))
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    path = write_spec(tmp_path, spec_text("badtarget", algos="[td3]", aux="[fsp+mytask]", seeds="[0]"))
    assert cli.main(["submit", str(path), "--tracking-uri", uri, "--plugin", "myplug_t"]) == 2
    err = capsys.readouterr().err.strip()
    assert "auxiliary task mytask (plugin myplug_t): " + message in err, err
    assert err.startswith("auxrl submit: error: ") and "grid.aux: fsp+mytask on Pendulum-v1" in err
    assert "\n" not in err and not (tmp_path / "mlflow.db").exists()
    run = ["run", "--env", "Pendulum-v1", "--algo", "td3", "--aux", "mytask", "--seed", "0", "--steps", "300",
           "--warmup-steps", "100", "--eval-every", "150", "--tracking-uri", uri, "--plugin", "myplug_t"]
    assert cli.main(run) == 2
    err = capsys.readouterr().err.strip()
    assert "auxiliary task mytask (plugin myplug_t): " + message in err and "\n" not in err, err
    if (tmp_path / "mlflow.db").exists():  # nothing left RUNNING, and no run of a trial that never trained
        client = MlflowClient(uri)
        assert not [r for e in client.search_experiments() for r in client.search_runs([e.experiment_id])]


def test_a_plugins_names_are_valid_everywhere_a_built_in_one_is(tmp_path, monkeypatch, capsys, fresh_registry):
    monkeypatch.chdir(tmp_path)
    _plugin(tmp_path, "myplug_n", GOOD_TASK.format(name="mytask", width="1", target="b.rew[:, None] * 2"))
    with pytest.raises(SystemExit):  # its names are choices where the registry's are: --algo, and flags
        cli.main(["run", "--plugin", "examples.ddpg", "--help"])
    shown = capsys.readouterr().out
    assert "{td3,sac,ddpg}" in shown.replace(" ", "") and "--ddpg-exploration-noise" in shown
    path = write_spec(tmp_path, spec_text("named", algos="[td3]", aux="[none, mytask, 'fsp+0.5*mytask']", seeds="[0]"))
    assert cli.main(["submit", str(path), "--dry-run", "--plugin", "myplug_n"]) == 0
    out = capsys.readouterr().out
    assert "mytask" in out and "fsp+0.5*mytask" in out
    assert TASKS["mytask"].origin == "myplug_n" and TASKS["fsp"].origin == BUILT_IN
    # An unknown task lists the plugin's among the choices.
    bad = write_spec(tmp_path, spec_text("named", algos="[td3]", aux="[mytsk]", seeds="[0]"))
    assert cli.main(["submit", str(bad), "--dry-run", "--plugin", "myplug_n"]) == 2
    err = capsys.readouterr().err
    assert "unknown auxiliary task 'mytsk'" in err and "mytask" in err.split("choose one of")[1], err


def test_a_task_with_a_loss_of_its_own_trains_on_it_and_a_loss_that_is_not_a_scalar_is_refused(
        tmp_path, monkeypatch, capsys, fresh_registry):
    """examples/reward_bins.py: a classification target trained by cross-entropy (not the mean squared error).
    Its aux/loss is that loss, and aux/target_var the same loss of a constant prediction (the batch's mean)."""
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    args = ["run", "--env", "Pendulum-v1", "--algo", "td3", "--aux", "rwbin", "--seed", "0", "--steps", "2000",
            "--eval-every", "1000", "--eval-episodes", "1", "--warmup-steps", "500", "--log-every", "500",
            "--tracking-uri", uri, "--no-progress", "--plugin", "examples.reward_bins"]
    assert cli.main(args) == 0, capsys.readouterr().err
    client = MlflowClient(uri)
    run, = client.search_runs([client.get_experiment_by_name("auxrl").experiment_id])
    loss = [m.value for m in sorted(client.get_metric_history(run.info.run_id, "aux/loss"), key=lambda m: m.step)]
    spread = [m.value for m in client.get_metric_history(run.info.run_id, "aux/target_var")]
    assert loss and all(math.isfinite(v) for v in loss + spread)
    assert loss[-1] < 0.5 * min(spread)  # cross-entropy well below the bins' entropy (the best guess without input)
    monkeypatch.chdir(tmp_path)
    _plugin(tmp_path, "myplug_loss", "import torch\nfrom workers.plugin_api import AuxTask, register_task\n"
            "register_task(AuxTask('vecloss', 'a loss per sample', width=lambda d: 1, target=lambda b, d: "
            "b.rew[:, None], loss=lambda p, t: (p - t).abs()))\n")
    path = write_spec(tmp_path, spec_text("vec", algos="[td3]", aux="[vecloss]", seeds="[0]"))
    assert cli.main(["submit", str(path), "--tracking-uri", uri, "--plugin", "myplug_loss"]) == 2
    err = capsys.readouterr().err.strip()
    assert "auxiliary task vecloss (plugin myplug_loss): its loss must be a 0-d tensor (a mean over the batch), " \
           "not (8, 1)" in err, err
