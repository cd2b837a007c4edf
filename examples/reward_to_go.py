"""An auxiliary task the paper does not have: OFENet predicting the reward-to-go, the discounted sum of the next
10 rewards r_t + 0.9 r_{t+1} + ... + 0.9^9 r_{t+9} from (o_t, a_t), rwp's many-step cousin. Its target needs
``KStepReturn(10, 0.9)``: the replay buffer sums the rewards of each sampled transition's episode, cut where the
episode ends (under HER, the rewards of the relabelled goal). A sum the buffer's newest step cut short is still
a target (the rewards so far); ``extras[key + "_valid"]`` says which are whole.

    auxrl run --plugin examples.reward_to_go --env Pendulum-v1 --algo td3 --aux rtg10 --seed 0 --steps 5000
"""

from __future__ import annotations

import torch

from workers.plugin_api import AuxTask, Batch, KStepReturn, register_task

TO_GO = KStepReturn(10, 0.9)


def target(batch: Batch, target_dim: int) -> torch.Tensor:
    """The reward-to-go as a (batch, 1) target; not scaled (OFENet's MSE sees the env's own reward units)."""
    return batch.extras[TO_GO.key][:, None]


register_task(AuxTask("rtg10", "reward-to-go over 10 steps (gamma 0.9)", width=lambda target_dim: 1, target=target,
                      color="#8c564b", needs=(TO_GO,)))
