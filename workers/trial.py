"""One trial end to end: warm-up, OFENet pre-training, decoupled updates, evaluation, checkpoints.

Protocol (paper Sect. 5): a random policy fills the buffer for ``warmup`` steps; OFENet is
pre-trained on that data; then every environment step does one OFENet update on its auxiliary
loss (agent frozen) and one agent update (OFENet frozen) on the same sampled batch (``ofenet.batch:
separate``: a batch each, as the authors' code; docs/fidelity.md). Steps are
environment steps, warm-up included; only agent updates count as training steps, so one
environment step is one training step. Evaluations run at step 0, every ``eval_every`` steps
and at the last step.

Three rooms: this loop; its evaluation (workers.evaluation: episodes stepped together); its
checkpoint state (workers.trial_checkpoints: resuming is exact, the episode in progress replayed). The
learners own their targets and losses (workers.learners, workers.ofenet.AuxLearner).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from workers.agents import Agent
from workers.auxiliary import check_objective, parse_objective, probe_batch
from workers.config import TrialConfig, checkpoint_due
from workers.device import choose_precision, hardware, resolve_device, update_context
from workers.envs import make_env
from workers.evaluation import Evaluation, Evaluator
from workers.guards import check_array, check_metrics, check_parameters
from workers.her import HerReplayBuffer
from workers.learners import build_learners
from workers.ofenet import AuxLearner, Features, OFENet
from workers.records import AUX_LOSS, RATE, MachineParams
from workers.replay import Need, ReplayBuffer
from workers.seeding import SeedStream, reset_seed
from workers.tallies import Tally
from workers.trial_checkpoints import CHECKPOINT_FILE, SEGMENTS, EpisodeState, TrialCheckpoints

log = logging.getLogger(__name__)

MetricsSink = Callable[[int, dict[str, float]], None]
"""Receives (env step, metrics) for every train/aux/time report and every evaluation."""


class Trial(TrialCheckpoints):
    """One trial: built from its config and run to its last step; saved and restored by its checkpoint
    half (workers.trial_checkpoints.TrialCheckpoints)."""

    def __init__(self, cfg: TrialConfig):
        self.cfg = cfg
        torch.set_num_threads(cfg.threads)
        self.device = resolve_device(cfg.device)
        torch.manual_seed(cfg.seed)
        self.env, self.info = make_env(cfg.env, cfg.make_kwargs)
        if cfg.score_name != "return" and not self.info.goal_env:
            self.env.close()
            raise ValueError(f"score {cfg.score_name}: {cfg.env} reports no success; score it by return")
        self.rng = np.random.default_rng(reset_seed(cfg.seed, SeedStream.WARMUP_ACTIONS))
        space = self.env.action_space
        self.act_low, self.act_high = space.low.astype(np.float32), space.high.astype(np.float32)
        self.act_scale = ((space.high - space.low) / 2).astype(np.float32)

        info = self.info
        self.target_dim = cfg.target_dim(info)
        """Leading observation entries fsp/fsdp predict (workers.config.TrialConfig.target_dim)."""
        needs: tuple[Need, ...] = ()
        if cfg.uses_ofenet:
            objective = parse_objective(cfg.aux)
            try:
                check_objective(objective, info.obs_dim, info.act_dim, self.target_dim, batch_size=cfg.batch,
                                device=self.device)
            except ValueError:
                self.env.close()
                raise
            needs = objective.needs
        self.learners = build_learners(cfg, info.obs_dim, info.act_dim, self.target_dim, self.device)
        self.ofenet: OFENet | None = self.learners.ofenet
        self.aux_learner: AuxLearner | None = self.learners.aux_learner
        self._agent_draws_own_batch = self.aux_learner is None or cfg.ofenet.batch == "separate"
        """Decided once, not per training step: the baseline always, OFENet agents under ``ofenet.batch: separate``."""
        self.features: Features = self.learners.features
        self.agent: Agent = self.learners.agent
        self.max_action: float | None = self.agent.action_scale
        """None: agent actions in [-1, 1] are rescaled to the env's bounds; m: scaled by m and clipped (the
        agent's ``action_scale``: SAC's ``max_action``, the authors' code)."""
        capacity = min(cfg.buffer_size, cfg.steps)  # nothing beyond what the trial can fill
        replay_seed = reset_seed(cfg.seed, SeedStream.REPLAY)
        if cfg.her:
            if not info.goal_env:
                raise ValueError(f"her: {cfg.env} has no goals (HER needs a dict observation with "
                                 "observation/achieved_goal/desired_goal, e.g. FetchSlideDense-v4)")
            self.buffer: ReplayBuffer | HerReplayBuffer = HerReplayBuffer(
                info.obs_dim, info.act_dim, capacity, seed=replay_seed, key_dims=self.env.key_dims,
                compute_reward=self.env.unwrapped.compute_reward, cfg=cfg.her_config, device=self.device,
                needs=needs)
        else:
            self.buffer = ReplayBuffer(info.obs_dim, info.act_dim, capacity, seed=replay_seed, device=self.device,
                                       needs=needs)

        self.precision, fallback = choose_precision(
            cfg.precision, self.device, self.learners,
            lambda: probe_batch(info.obs_dim, info.act_dim, cfg.batch, needs, self.device))
        self._update_context = update_context(self.precision, self.device)
        self.run_params: dict[str, str] = MachineParams(precision_used=self.precision,
                                                        **hardware(self.device)).to_params()
        """What chose how this trial computes (params of its run): precision used, CPU model and ISA."""
        self.run_tags: dict[str, str] = {"precision_fallback": fallback} if fallback else {}

        self.step = 0
        self.last_checkpoint = 0
        """The env step of the checkpoint this trial last saved or was restored from (0: none)."""
        self.pretrained = False
        self.curve: list[Evaluation] = []
        self.episode = EpisodeState()
        self.tally = Tally(eager=self.device.type != "cuda")
        """The training metrics since the last report (on a GPU kept there: no host sync per step)."""
        self.obs = self.reset_episode()
        self.evaluator = Evaluator(cfg, self.to_env_action)

    def modules(self) -> dict[str, torch.nn.Module | torch.Tensor]:
        """Every network and learned tensor of the trial (what a parameter check walks)."""
        return self.learners.modules()

    def reset_episode(self) -> np.ndarray:
        obs, _ = self.env.reset(seed=reset_seed(self.cfg.seed, SeedStream.TRAIN_RESET, self.episode.index))
        return obs

    def to_env_action(self, action: np.ndarray) -> np.ndarray:
        if self.max_action is None:
            return self.act_low + (action + 1.0) * self.act_scale
        return np.clip(action * self.max_action, self.act_low, self.act_high)

    def _random_action(self) -> np.ndarray:
        """The warm-up's action, uniform over the env's bounds whatever the agent's scale (the authors'
        ``env.action_space.sample()``), in the agent's units (as the buffer stores actions)."""
        if self.max_action is None:
            return self.rng.uniform(-1.0, 1.0, size=self.info.act_dim).astype(np.float32)
        return (self.rng.uniform(self.act_low, self.act_high) / self.max_action).astype(np.float32)

    def _pretrain(self) -> dict[str, float]:
        """OFENet pre-training on the warm-up data (reference code: one update per warm-up step)."""
        losses = Tally(eager=False)  # read once, at the end
        for _ in range(self.cfg.pretrain):
            loss = self.aux_learner.learn(self.buffer.sample(self.cfg.batch))[AUX_LOSS]
            losses.add(self.step, {"aux/pretrain_loss": loss})
        return losses.drain(self.step)

    def _env_step(self) -> None:
        if self.step < self.cfg.warmup:
            action = self._random_action()
        else:
            action = self.agent.act(self.obs, deterministic=False)
            check_array(self.step + 1, "action", action)  # before the simulator sees it
        next_obs, reward, terminated, truncated, _ = self.env.step(self.to_env_action(action))
        check_array(self.step + 1, "env reward", reward)
        check_array(self.step + 1, "env observation", next_obs)
        self.buffer.add(self.obs, action, reward, next_obs, terminated, truncated)
        self.episode.actions.append(action)
        self.episode.ret += float(reward)
        if terminated or truncated:
            self.tally.add(self.step, {"train/episode_return": self.episode.ret})
            self.episode = EpisodeState(index=self.episode.index + 1)
            next_obs = self.reset_episode()
        self.obs = next_obs

    def _train_step(self) -> None:
        """One OFENet update (agent frozen), then one agent update (OFENet frozen): on one batch
        (``ofenet.batch: shared``, Sect. 5) or on one batch each, OFENet's drawn first (``separate``,
        the authors' code). The baseline draws one batch either way."""
        aux_batch = self.buffer.sample(self.cfg.batch) if self.aux_learner is not None else None
        agent_batch = self.buffer.sample(self.cfg.batch) if self._agent_draws_own_batch else aux_batch
        with self._update_context():
            if aux_batch is not None:
                self.tally.add(self.step, self.aux_learner.learn(aux_batch))
            self.tally.add(self.step, self.agent.update(agent_batch))

    def evaluate(self) -> Evaluation:
        """The agent's deterministic policy evaluated now (workers.evaluation)."""
        return self.evaluator.evaluate(self.step, self.agent.policy)

    def run(self, sink: MetricsSink | None = None, *, progress: bool = True,
            on_evaluation: Callable[[Trial, Evaluation], None] | None = None,
            before_checkpoint: Callable[[], None] | None = None,
            until: int | None = None) -> list[Evaluation]:
        """Train until ``cfg.steps`` (or ``until``, to advance several trials in lockstep); returns
        the evaluation curve so far (also of earlier, resumed parts). With a ``cfg.checkpoint_dir`` it
        saves a checkpoint where workers.config.checkpoint_due says, after ``before_checkpoint()``."""
        cfg = self.cfg
        stop = cfg.steps if until is None else min(until, cfg.steps)
        emit = sink or (lambda step, metrics: None)

        def record_evaluation() -> None:
            evaluation = self.evaluate()
            check_metrics(self.step, evaluation.metrics())
            self.curve.append(evaluation)
            emit(self.step, evaluation.metrics())
            bar.set_postfix_str(f"eval {evaluation.ret:.1f}", refresh=False)
            if on_evaluation:
                on_evaluation(self, evaluation)

        bar = tqdm(total=cfg.steps, initial=self.step, desc=cfg.run_name, unit="step", disable=not progress,
                   mininterval=1.0, smoothing=0.05, dynamic_ncols=True)
        if not self.curve:  # (what "auto" chose is the run's precision_used param, not a metric to plot against)
            record_evaluation()
        start_training = max(cfg.warmup, 1)
        tick, tick_step = time.perf_counter(), self.step
        while self.step < stop:
            self._env_step()
            self.step += 1
            if self.step >= start_training:
                if not self.pretrained:
                    if self.aux_learner is not None:
                        emit(self.step, self._pretrain())
                    self.pretrained = True
                self._train_step()
            if self.step % 100 == 0:
                bar.update(self.step - bar.n)
            if self.step % cfg.log_every == 0:
                check_parameters(self.step, self.modules())
                now = time.perf_counter()
                metrics = self.tally.drain(self.step)
                if tick_step >= cfg.warmup:  # a training rate only: the interval holds no warm-up step
                    metrics[RATE] = (self.step - tick_step) / max(now - tick, 1e-9)
                tick, tick_step = now, self.step
                emit(self.step, metrics)
            if self.step % cfg.eval_every == 0 or self.step == cfg.steps:
                record_evaluation()
            if cfg.checkpoint_dir and checkpoint_due(self.step, self.last_checkpoint, cfg.checkpoint_every, cfg.steps):
                if before_checkpoint:
                    before_checkpoint()
                self.save(Path(cfg.checkpoint_dir) / CHECKPOINT_FILE, segments=Path(cfg.checkpoint_dir) / SEGMENTS)
        bar.update(self.step - bar.n)
        bar.close()
        return self.curve

    def close(self) -> None:
        self.env.close()
        self.evaluator.close()


def run_trial(cfg: TrialConfig, sink: MetricsSink | None = None, *, progress: bool = True) -> list[Evaluation]:
    """Build, run and close one trial (no tracking: for tests and benchmarks)."""
    trial = Trial(cfg)
    try:
        return trial.run(sink, progress=progress)
    finally:
        trial.close()
