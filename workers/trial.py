"""One trial end to end: warm-up, OFENet pre-training, decoupled updates, evaluation, checkpoints.

Protocol (paper Sect. 5): a random policy fills the buffer for ``warmup`` steps; OFENet is
pre-trained on that data; then every environment step does one OFENet update on its auxiliary
loss (agent frozen) and one agent update (OFENet frozen) on the same sampled batch (``ofenet.batch:
separate``: a batch each, as the authors' code; docs/fidelity.md). Steps are
environment steps, warm-up included; only agent updates count as training steps, so one
environment step is one training step. Evaluations run at step 0, every ``eval_every`` steps
and at the last step.

Resuming is exact: a checkpoint holds networks, targets, optimisers, temperature, OFENet, the
buffer, every RNG and counter, and the actions of the episode in progress, which are replayed
on a freshly reset environment (reset seeds are derived from (seed, episode index)), so the
environment is back in the same state without pickling simulator internals.
"""

from __future__ import annotations

import enum
import logging
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from workers.agents import Agent
from workers.auxiliary import check_objective, parse_objective, probe_batch
from workers.config import TrialConfig, checkpoint_due
from workers.device import choose_precision, hardware, resolve_device, update_context
from workers.envs import make_env
from workers.guards import check_array, check_metrics, check_parameters
from workers.her import HerReplayBuffer
from workers.learners import build_learners
from workers.ofenet import AuxLearner, Features, OFENet
from workers.replay import Need, ReplayBuffer, SegmentLog, save_atomically

log = logging.getLogger(__name__)

CHECKPOINT_FILE = "checkpoint.pt"
SEGMENTS = "replay"  # beside a trial's own checkpoint: the buffer's append-only segments (workers/replay.py)


EVAL_BATCH = 20  # evaluation episodes stepped together (environments kept for it)


class SeedStream(enum.IntEnum):
    """The independent random streams one ``seed`` feeds (``reset_seed(seed, stream, ...)``)."""

    TRAIN_RESET = 0  # training episode resets (and the episode index)
    EVAL_RESET = 1  # evaluation resets: apart from training, so evaluation never shifts training
    WARMUP_ACTIONS = 2  # the random policy of the warm-up
    REPLAY = 3  # replay sampling (and HER's relabelling)

MetricsSink = Callable[[int, dict[str, float]], None]
"""Receives (env step, metrics) for every train/aux/time report and every evaluation."""


def reset_seed(seed: int, *stream: int) -> int:
    return int(np.random.SeedSequence([seed, *stream]).generate_state(1)[0])


@dataclass
class Evaluation:
    step: int
    ret: float
    success_rate: float | None
    """Fraction of episodes whose last step reports is_success (goal envs)."""
    length: float
    success_any: float | None = None
    """Fraction of episodes with is_success at any step."""

    def metrics(self) -> dict[str, float]:
        out = {"eval/return": self.ret, "eval/episode_length": self.length}
        if self.success_rate is not None:
            out["eval/success_rate"] = self.success_rate
            out["eval/success_any"] = self.success_any
        return out


@dataclass
class EpisodeState:
    """The training episode in progress, enough to rebuild the environment's state."""

    index: int = 0
    actions: list[np.ndarray] = field(default_factory=list)
    ret: float = 0.0


class Trial:
    def __init__(self, cfg: TrialConfig):
        self.cfg = cfg
        torch.set_num_threads(cfg.threads)
        self.device = resolve_device(cfg.device)
        torch.manual_seed(cfg.seed)
        self.env, self.info = make_env(cfg.env, cfg.make_kwargs)
        if cfg.score_name != "return" and not self.info.goal_env:
            self.env.close()
            raise ValueError(f"score {cfg.score_name}: {cfg.env} reports no success; score it by return")
        self.eval_envs: list = []  # made at the first evaluation, EVAL_BATCH at most
        self.rng = np.random.default_rng(reset_seed(cfg.seed, SeedStream.WARMUP_ACTIONS))
        space = self.env.action_space
        self.act_low, self.act_high = space.low.astype(np.float32), space.high.astype(np.float32)
        self.act_scale = ((space.high - space.low) / 2).astype(np.float32)
        self.max_action: float | None = getattr(cfg.agent_config(), "max_action", None)
        """None: agent actions in [-1, 1] are rescaled to the env's bounds; m: scaled by m and clipped (SAC's
        ``max_action``, the authors' code)."""

        info = self.info
        self.target_dim = cfg.target_dim(info)
        """Leading observation entries fsp/fsdp predict (workers.config.TrialConfig.target_dim)."""
        needs: tuple[Need, ...] = ()
        if cfg.uses_ofenet:
            objective = parse_objective(cfg.aux)
            try:
                check_objective(objective, info.obs_dim, info.act_dim, self.target_dim)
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
        self.run_params: dict[str, str] = {"precision_used": self.precision, **hardware(self.device)}
        """What chose how this trial computes (params of its run): precision used, CPU model and ISA."""
        self.run_tags: dict[str, str] = {"precision_fallback": fallback} if fallback else {}

        self.step = 0
        self.last_checkpoint = 0
        """The env step of the checkpoint this trial last saved or was restored from (0: none)."""
        self.pretrained = False
        self.curve: list[Evaluation] = []
        self.episode = EpisodeState()
        self._sums: dict[str, float] = {}
        self._counts: dict[str, int] = {}
        self.obs = self._reset_episode()

    def modules(self) -> dict[str, torch.nn.Module | torch.Tensor]:
        """Every network and learned tensor of the trial (what a parameter check walks)."""
        return self.learners.modules()

    def _reset_episode(self) -> np.ndarray:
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

    def _accumulate(self, metrics: dict[str, float]) -> None:
        check_metrics(self.step, metrics)
        for k, v in metrics.items():
            self._sums[k] = self._sums.get(k, 0.0) + v
            self._counts[k] = self._counts.get(k, 0) + 1

    def _drain(self) -> dict[str, float]:
        out = {k: self._sums[k] / self._counts[k] for k in self._sums}
        self._sums, self._counts = {}, {}
        return out

    def _pretrain(self) -> dict[str, float]:
        """OFENet pre-training on the warm-up data (reference code: one update per warm-up step)."""
        losses = [self.aux_learner.learn(self.buffer.sample(self.cfg.batch))["aux/loss"]
                  for _ in range(self.cfg.pretrain)]
        metrics = {"aux/pretrain_loss": float(np.mean(losses))} if losses else {}
        check_metrics(self.step, metrics)
        return metrics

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
            self._accumulate({"train/episode_return": self.episode.ret})
            self.episode = EpisodeState(index=self.episode.index + 1)
            next_obs = self._reset_episode()
        self.obs = next_obs

    def _train_step(self) -> None:
        """One OFENet update (agent frozen), then one agent update (OFENet frozen): on one batch
        (``ofenet.batch: shared``, Sect. 5) or on one batch each, OFENet's drawn first (``separate``,
        the authors' code). The baseline draws one batch either way."""
        aux_batch = self.buffer.sample(self.cfg.batch) if self.aux_learner is not None else None
        agent_batch = self.buffer.sample(self.cfg.batch) if self._agent_draws_own_batch else aux_batch
        with self._update_context():
            if aux_batch is not None:
                self._accumulate(self.aux_learner.learn(aux_batch))
            self._accumulate(self.agent.update(agent_batch))

    def evaluate(self) -> Evaluation:
        """``eval_episodes`` deterministic episodes, up to EVAL_BATCH of them stepping together with
        one batched actor forward per step. Episode ``ep`` resets from the same seed, and its
        return is summed in the same order, as one-at-a-time evaluation would."""
        n = self.cfg.eval_episodes
        while len(self.eval_envs) < min(n, EVAL_BATCH):
            self.eval_envs.append(make_env(self.cfg.env, self.cfg.make_kwargs)[0])
        episodes = [result for first in range(0, n, EVAL_BATCH)
                    for result in self._evaluate_together(range(first, min(first + EVAL_BATCH, n)))]
        returns, lengths, last, anywhere = zip(*episodes, strict=True)
        goal = last[0] is not None  # is_success reported: scored at the last step (paper Sect. 4.3)
        return Evaluation(
            step=self.step, ret=float(np.mean(returns)), length=float(np.mean(lengths)),
            success_rate=float(np.mean(last)) if goal else None,
            success_any=float(np.mean(anywhere)) if goal else None,
        )

    def _evaluate_together(self, episodes: range) -> list[tuple[float, int, float | None, float]]:
        """(return, length, success at the last step or None, success at any step) per episode."""
        envs = self.eval_envs[:len(episodes)]
        obs = [env.reset(seed=reset_seed(self.cfg.seed, SeedStream.EVAL_RESET, ep))[0]
               for env, ep in zip(envs, episodes, strict=True)]
        ret, length = [0.0] * len(envs), [0] * len(envs)
        last: list[float | None] = [None] * len(envs)
        anywhere = [False] * len(envs)
        active = list(range(len(envs)))
        while active:
            actions = self.agent.policy(np.stack([obs[i] for i in active]))
            check_array(self.step, "evaluation action", actions)
            running = []
            for i, action in zip(active, actions, strict=True):
                obs[i], reward, terminated, truncated, info = envs[i].step(self.to_env_action(action))
                ret[i] += float(reward)
                length[i] += 1
                anywhere[i] = anywhere[i] or bool(info.get("is_success", False))
                if terminated or truncated:
                    last[i] = float(info["is_success"]) if "is_success" in info else None
                else:
                    running.append(i)
            active = running
        return [(ret[i], length[i], last[i], float(anywhere[i])) for i in range(len(envs))]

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
                metrics = self._drain()
                if tick_step >= cfg.warmup:  # a training rate only: the interval holds no warm-up step
                    metrics["time/steps_per_sec"] = (self.step - tick_step) / max(now - tick, 1e-9)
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

    def state_dict(self, segments: SegmentLog | None = None) -> dict:
        """The whole trial state; with ``segments`` the buffer's transitions go to that log (only those
        added since its last checkpoint) and the state names the segments it needs."""
        return {
            "config": self.cfg.model_dump(mode="json"),
            "step": self.step,
            "pretrained": self.pretrained,
            "curve": [vars(e) for e in self.curve],
            "episode": {"index": self.episode.index, "ret": self.episode.ret,
                        "actions": np.asarray(self.episode.actions, dtype=np.float32)},
            "obs": self.obs,
            "metric_sums": (dict(self._sums), dict(self._counts)),
            "agent": self.agent.state_dict(),
            "aux": self.aux_learner.state_dict() if self.aux_learner else None,
            "buffer": self.buffer.state_dict(segments),
            "rng": {"numpy": self.rng.bit_generator.state, "torch": torch.get_rng_state(),
                    "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None},
        }

    def load_state_dict(self, state: dict, segments: SegmentLog | None = None) -> None:
        saved = TrialConfig.model_validate(state["config"])
        for key in ("env", "algo", "aux", "seed"):
            if getattr(saved, key) != getattr(self.cfg, key):
                raise ValueError(f"checkpoint is of another trial: {key} {getattr(saved, key)!r} "
                                 f"!= {getattr(self.cfg, key)!r}")
        self.step, self.pretrained = int(state["step"]), bool(state["pretrained"])
        self.curve = [Evaluation(**e) for e in state["curve"]]
        self._sums, self._counts = (dict(d) for d in state["metric_sums"])
        self.agent.load_state_dict(state["agent"])
        if self.aux_learner is not None:
            self.aux_learner.load_state_dict(state["aux"])
        self.buffer.load_state_dict(state["buffer"], segments)
        rng = state["rng"]
        self.rng.bit_generator.state = rng["numpy"]
        torch.set_rng_state(rng["torch"])
        if rng["cuda"] is not None and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(rng["cuda"])
        self._restore_episode(state["episode"], state["obs"])

    def _restore_episode(self, episode: dict, obs: np.ndarray) -> None:
        self.episode = EpisodeState(index=int(episode["index"]), ret=float(episode["ret"]))
        self.obs = self._reset_episode()
        for action in episode["actions"]:
            self.obs, *_ = self.env.step(self.to_env_action(action))
            self.episode.actions.append(action)
        if not np.allclose(self.obs, obs, atol=1e-5):
            log.warning("replaying the episode in progress did not reproduce its observation: "
                        "the environment is not deterministic; the resumed run continues from here")

    def save(self, path: str | os.PathLike, *, segments: str | os.PathLike | None = None) -> Path:
        """Write the whole trial state atomically (a crash mid-write leaves the last one intact). With
        ``segments`` (a directory that outlives the checkpoint) the buffer is written there in
        append-only segments: each checkpoint adds only the transitions since the previous one."""
        check_parameters(self.step, self.modules())  # a checkpoint never holds a diverged trial
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        save_atomically(self.state_dict(SegmentLog(segments) if segments else None), path, "checkpoint")
        self.last_checkpoint = self.step
        return path

    def load(self, path: str | os.PathLike, *, segments: str | os.PathLike | None = None) -> None:
        """Restore a checkpoint; a segmented one reads its buffer from ``segments`` (default: the
        ``replay`` directory beside the checkpoint file, where ``run`` puts it)."""
        state = torch.load(path, map_location=self.device, weights_only=False)
        where = Path(segments) if segments else Path(path).parent / SEGMENTS
        self.load_state_dict(state, SegmentLog(where))
        self.last_checkpoint = self.step

    @staticmethod
    def checkpoint_step(path: str | os.PathLike) -> int:
        """The env step a checkpoint file was taken at (read without building a trial; any error of
        an unreadable file is raised)."""
        return int(torch.load(path, map_location="cpu", weights_only=False, mmap=True)["step"])

    def close(self) -> None:
        self.env.close()
        for env in self.eval_envs:
            env.close()


def run_trial(cfg: TrialConfig, sink: MetricsSink | None = None, *, progress: bool = True) -> list[Evaluation]:
    """Build, run and close one trial (no tracking: for tests and benchmarks)."""
    trial = Trial(cfg)
    try:
        return trial.run(sink, progress=progress)
    finally:
        trial.close()
