"""A task with a loss of its own: reward classification. OFENet predicts which of four bins Pendulum's reward
falls in (edges -8, -2, -0.5: from swinging at the bottom to balancing at the top), trained by cross-entropy on
its four logits instead of the mean squared error every built-in task uses. A classification (or contrastive)
target brings its loss this way.

    auxrl run --plugin examples.reward_bins --env Pendulum-v1 --algo td3 --aux rwbin --seed 0 --steps 8000
"""

from __future__ import annotations

import torch
from torch.nn import functional as F

from workers.plugin_api import AuxTask, Batch, register_task

__version__ = "1.0"

EDGES = (-8.0, -2.0, -0.5)  # Pendulum's reward is in [-16.3, 0]


def reward_bin(batch: Batch, target_dim: int) -> torch.Tensor:
    """The reward's bin, one-hot: (batch, 4), in the batch's dtype and on its device."""
    edges = torch.tensor(EDGES, dtype=batch.rew.dtype, device=batch.rew.device)
    return F.one_hot(torch.bucketize(batch.rew, edges), len(EDGES) + 1).to(batch.rew.dtype)


def cross_entropy(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """The mean cross-entropy of the predicted logits against the one-hot (or soft) target."""
    return F.cross_entropy(logits.float(), target.float())


def class_frequencies(target: torch.Tensor) -> torch.Tensor:
    """The best guess that ignores the input: the log of each bin's frequency in the batch, as logits (its
    cross-entropy is the bins' entropy, the yardstick aux/target_var)."""
    return target.float().mean(dim=0, keepdim=True).clamp_min(1e-6).log()


register_task(AuxTask("rwbin", "reward bin classification: which of 4 reward bins r_t falls in",
                      width=lambda target_dim: len(EDGES) + 1, target=reward_bin, color="#e377c2",
                      loss=cross_entropy, constant=class_frequencies))
