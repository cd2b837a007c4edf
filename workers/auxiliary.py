"""Auxiliary tasks of the paper (Sect. 3): what OFENet predicts from (o_t, a_t).

``none`` is the baseline: no OFENet, the agent sees raw observations.
"""

from __future__ import annotations

import torch

from workers.replay import Batch

AUX_TASKS: tuple[str, ...] = ("none", "rwp", "fsp", "fsdp")

# Sect. 3 gives the reason each of these cannot work with OFENet feeding an actor-critic agent.
REFUSED_TASKS: dict[str, str] = {
    "sr": "state reconstruction is meaningless with OFENet: its DenseNet concatenation already "
    "puts o_t (and a_t) raw into the representation, so reconstruction only learns to copy them "
    "(paper Sect. 3)",
    "inv": "the inverse dynamics task puts o_{t+1} into the critic's input, so the critic's gradient "
    "would have to pass through the (non-differentiable) environment to reach the actor "
    "(paper Sect. 3, Fig. 2)",
}


class AuxTaskError(ValueError):
    pass


def check_task(task: str) -> str:
    if task in REFUSED_TASKS:
        raise AuxTaskError(f"auxiliary task {task!r} is refused: {REFUSED_TASKS[task]}")
    if task not in AUX_TASKS:
        raise AuxTaskError(f"unknown auxiliary task {task!r}; choose one of {', '.join(AUX_TASKS)}")
    return task


def target_size(task: str, target_dim: int) -> int:
    """Output width of OFENet's prediction head."""
    return 1 if task == "rwp" else target_dim


def aux_target(task: str, batch: Batch, target_dim: int) -> torch.Tensor:
    """The prediction target of ``task`` for each transition of ``batch``."""
    if task == "rwp":
        return batch.rew.unsqueeze(-1)
    if task == "fsp":
        return batch.next_obs[:, :target_dim]
    if task == "fsdp":
        return batch.next_obs[:, :target_dim] - batch.obs[:, :target_dim]
    raise AuxTaskError(f"auxiliary task {task!r} has no prediction target")
