"""An auxiliary task the paper does not have: k-step forward state prediction, OFENet predicting o_{t+3}
from (o_t, a_t) (fsp is the k = 1 case). Its target needs three observations beyond the batch's own
(``NextObs(3)``): the replay buffer puts them in ``batch.extras``. Where the episode ends before t + 3, the
target is the episode's last observation (the buffer repeats it), so every transition has a target.

    auxrl run --plugin examples.kstep_forward --env Pendulum-v1 --algo td3 --aux fsp3 --seed 0 --steps 8000
"""

from __future__ import annotations

import torch

from workers.plugin_api import AuxTask, Batch, NextObs, register_task

K = 3
AHEAD = NextObs(K)


def target(batch: Batch, target_dim: int) -> torch.Tensor:
    """o_{t+K}'s predicted slice (the env's target_dim leading entries, as fsp predicts)."""
    return batch.extras[AHEAD.key][:, K - 1, :target_dim]


register_task(AuxTask(f"fsp{K}", f"{K}-step forward state prediction: o_{{t+{K}}}", width=lambda target_dim: target_dim,
                      target=target, color="#ff7f0e", needs=(AHEAD,)))
