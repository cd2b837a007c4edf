"""Small network pieces shared by TD3 and SAC."""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F


def mlp(in_dim: int, hidden: tuple[int, ...], out_dim: int) -> nn.Sequential:
    """ReLU MLP, as in Fujimoto's TD3 and the SAC implementations the paper used."""
    layers: list[nn.Module] = []
    for width in hidden:
        layers += [nn.Linear(in_dim, width), nn.ReLU()]
        in_dim = width
    layers.append(nn.Linear(in_dim, out_dim))
    return nn.Sequential(*layers)


def orthogonal_init(module: nn.Module) -> None:
    """Orthogonal weights and zero biases for a Linear layer (``module.apply(orthogonal_init)``), as
    pytorch_sac and the authors' SAC initialise."""
    if isinstance(module, nn.Linear):
        nn.init.orthogonal_(module.weight)
        nn.init.zeros_(module.bias)


class TwinQ(nn.Module):
    """Two independent Q heads on the same (state-action) features (clipped double Q)."""

    def __init__(self, in_dim: int, hidden: tuple[int, ...]):
        super().__init__()
        self.q1 = mlp(in_dim, hidden, 1)
        self.q2 = mlp(in_dim, hidden, 1)

    def forward(self, z_oa: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        z_oa = autocast_once(z_oa)
        return self.q1(z_oa).squeeze(-1), self.q2(z_oa).squeeze(-1)


def autocast_once(x: torch.Tensor) -> torch.Tensor:
    """``x`` in autocast's dtype (bf16 inside the updates' region) for networks that read it more
    than once or from a strided view; as it is where autocast is off.

    Autocast casts a Linear's fp32 input at every call, so both heads of a ``TwinQ`` cast the same
    features. And a batch's half of a features-major pair (``Features.z_oa_pair``) is a (batch,
    features) view with column stride 2 x batch: ``to`` cannot keep that layout and copied it
    transposed, element by element. Cast here through its transpose, rows of contiguous memory, it
    is one contiguous copy, and the result is a transposed view a matmul reads as it is. (Weights
    are still cast by autocast: a trainable one once until its optimiser steps, a target network's
    at every call.)
    """
    device = x.device.type
    if not torch.is_autocast_enabled(device) or x.dim() != 2:
        return x
    return x.T.to(torch.get_autocast_dtype(device)).T


def critic_step(critic: TwinQ, optimizer: torch.optim.Optimizer, z_oa: torch.Tensor,
                target_q: torch.Tensor) -> dict[str, torch.Tensor]:
    """One clipped-double-Q critic update (both heads regress the same target), shared by TD3
    and SAC; returns its metrics."""
    q1, q2 = critic(z_oa)
    loss = F.mse_loss(q1, target_q) + F.mse_loss(q2, target_q)
    optimizer.zero_grad(set_to_none=True)
    backward(loss)
    optimizer.step()
    return {"train/critic_loss": loss.detach(), "train/q": q1.detach().mean()}


def backward(loss: torch.Tensor, inputs: list[torch.Tensor] | None = None) -> None:
    """``loss.backward(inputs=...)`` with autocast off, the only way the updates call backward.

    The autograd engine runs a backward under the autocast state of the thread that calls it, so a
    backward inside the updates' bf16 region recast every fp32 gradient matmul to bf16: OFENet's
    fp32 forward (``OFENet._fp32``) got gradients computed in bf16 (0.3% off for one Linear), with
    two casts per matmul (OFENet's update took 10.7 ms instead of 8.4 on an Intel Xeon with AMX).
    With autocast off every backward op runs in its forward's dtype: bf16 where autocast made the
    forward bf16, fp32 elsewhere (PyTorch's AMP notes: "backward passes under autocast are not
    recommended")."""
    with torch.autocast(loss.device.type, enabled=False):
        loss.backward(inputs=inputs)


def adam(params, lr: float) -> torch.optim.Adam:
    """Adam with the fused kernel (CPU and CUDA): one kernel per step instead of ~10 per tensor,
    which matters because these small-network updates are dispatch-bound.

    After every step the autocast cast cache is dropped. Inside one bf16 autocast region (a
    training step) autocast casts each trainable weight once and reuses that bf16 copy; a weight
    this step has just changed would otherwise be read at its old value by the rest of the step
    (the TD3 actor's loss through the critic it follows, the agent's features through the OFENet
    just trained). fp32 has no cache: the hook costs nothing there."""
    optimizer = torch.optim.Adam(params, lr=lr, fused=True)
    optimizer.register_step_post_hook(_fresh_casts)
    return optimizer


def _fresh_casts(*_args) -> None:
    torch.clear_autocast_cache()


@torch.no_grad()
def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """Polyak averaging: target <- (1 - tau) * target + tau * source."""
    torch._foreach_lerp_(list(target.parameters()), list(source.parameters()), tau)
