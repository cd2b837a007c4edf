"""A trial's checkpoint state: what it holds, written atomically, and read back into a built trial.

A checkpoint holds networks, targets, optimisers, temperature, OFENet, the buffer, every RNG and
counter, and the actions of the episode in progress, which are replayed on a freshly reset
environment (reset seeds are derived from (seed, episode index)), so the environment is back in
the same state without pickling simulator internals. With a ``segments`` directory (one that
outlives the checkpoint) the buffer goes there in append-only segments (workers/replay.py): each
checkpoint adds only the transitions since the previous one.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from workers.config import TrialConfig
from workers.evaluation import Evaluation
from workers.guards import check_parameters
from workers.replay import SegmentLog, save_atomically

log = logging.getLogger(__name__)

CHECKPOINT_FILE = "checkpoint.pt"
SEGMENTS = "replay"  # beside a trial's own checkpoint: the buffer's append-only segments (workers/replay.py)


@dataclass
class EpisodeState:
    """The training episode in progress, enough to rebuild the environment's state."""

    index: int = 0
    actions: list[np.ndarray] = field(default_factory=list)
    ret: float = 0.0


class TrialCheckpoints:
    """The checkpoint half of workers.trial.Trial (a mixin): its state as a dict, saved atomically, read back.
    It reads and sets the trial's cfg, step, pretrained, curve, episode, obs, tally, agent, aux
    learner, buffer, rng, env and device, and keeps ``last_checkpoint``."""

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
            "metric_sums": self.tally.state(),
            "agent": self.agent.state_dict(),
            "aux": self.aux_learner.state_dict() if self.aux_learner else None,
            "buffer": self.buffer.state_dict(segments),
            "rng": {"numpy": self.rng.bit_generator.state, "torch": torch.get_rng_state(),
                    "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None},
        }

    def load_state_dict(self, state: dict, segments: SegmentLog | None = None) -> None:
        """Put ``state`` (of the same env, algo, aux and seed) into this trial, built from its config."""
        saved = TrialConfig.model_validate(state["config"])
        for key in ("env", "algo", "aux", "seed"):
            if getattr(saved, key) != getattr(self.cfg, key):
                raise ValueError(f"checkpoint is of another trial: {key} {getattr(saved, key)!r} "
                                 f"!= {getattr(self.cfg, key)!r}")
        self.step, self.pretrained = int(state["step"]), bool(state["pretrained"])
        self.curve = [Evaluation(**e) for e in state["curve"]]
        self.tally.load(state["metric_sums"])
        self.agent.load_state_dict(state["agent"])
        if self.aux_learner is not None:
            self.aux_learner.load_state_dict(state["aux"])
        self.buffer.load_state_dict(state["buffer"], segments)
        rng = state["rng"]
        self.rng.bit_generator.state = rng["numpy"]
        torch.set_rng_state(rng["torch"])
        if rng["cuda"] is not None and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(rng["cuda"])
        self._replay_episode(state["episode"], state["obs"])

    def _replay_episode(self, episode: dict, obs: np.ndarray) -> None:
        self.episode = EpisodeState(index=int(episode["index"]), ret=float(episode["ret"]))
        self.obs = self.reset_episode()
        for action in episode["actions"]:
            self.obs, *_ = self.env.step(self.to_env_action(action))
            self.episode.actions.append(action)
        if not np.allclose(self.obs, obs, atol=1e-5):
            log.warning("replaying the episode in progress did not reproduce its observation: "
                        "the environment is not deterministic; the resumed run continues from here")

    def save(self, path: str | os.PathLike, *, segments: str | os.PathLike | None = None) -> Path:
        """Write the whole trial state atomically (a crash mid-write leaves the last one intact); with
        ``segments`` the buffer goes there in append-only segments."""
        check_parameters(self.step, self.modules())  # a checkpoint never holds a diverged trial
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        save_atomically(self.state_dict(SegmentLog(segments) if segments else None), path, "checkpoint")
        self.last_checkpoint = self.step
        return path

    def load(self, path: str | os.PathLike, *, segments: str | os.PathLike | None = None) -> None:
        """Restore a checkpoint; a segmented one reads its buffer from ``segments`` (default: the
        ``replay`` directory beside the checkpoint file, where ``Trial.run`` puts it)."""
        state = torch.load(path, map_location=self.device, weights_only=False)
        where = Path(segments) if segments else Path(path).parent / SEGMENTS
        self.load_state_dict(state, SegmentLog(where))
        self.last_checkpoint = self.step

    @staticmethod
    def checkpoint_step(path: str | os.PathLike) -> int:
        """The env step a checkpoint file was taken at (read without building a trial; any error of
        an unreadable file is raised)."""
        return int(torch.load(path, map_location="cpu", weights_only=False, mmap=True)["step"])
