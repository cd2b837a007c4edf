"""``TorchAgent``: the base an agent's class derives its checkpoint from, and its action scale. Its state is its
``modules()`` (networks and learned tensors, by name), every optimiser it holds (an attribute that is a
``torch.optim.Optimizer``, by its attribute's name) and its counters (``COUNTERS``): written and read back here,
so an agent names its networks once, in ``modules()``. The keys are those the built-in agents wrote by hand
before (``actor``, ``actor_optimizer``, ``updates``, ...), so their checkpoints load as before."""

from __future__ import annotations

from collections.abc import Mapping
from typing import ClassVar

import torch
from torch import nn


class TorchAgent:
    """What every agent of auxrl's derives its state from; see the module's docstring."""

    COUNTERS: ClassVar[tuple[str, ...]] = ()
    """Integer attributes that are part of its state (TD3's ``updates``: when the delayed actor update is due)."""
    action_scale: float | None = None
    """How the trial maps its actions in [-1, 1] to the env's: None rescales them to the env's bounds; a number
    m scales them by m and clips them to the bounds (SAC's ``max_action``, as the authors' code does)."""

    def modules(self) -> Mapping[str, nn.Module | torch.Tensor]:
        raise NotImplementedError

    def trained(self) -> tuple[str, ...]:
        raise NotImplementedError

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        """Its optimisers, by attribute name (sorted)."""
        return {name: value for name, value in sorted(vars(self).items())
                if isinstance(value, torch.optim.Optimizer)}

    def state_dict(self) -> dict:
        state: dict = {name: module.state_dict() if isinstance(module, nn.Module) else module.detach().clone()
                       for name, module in self.modules().items()}
        state.update({name: optimizer.state_dict() for name, optimizer in self.optimizers().items()})
        state.update({name: int(getattr(self, name)) for name in self.COUNTERS})
        return state

    def load_state_dict(self, state: dict) -> None:
        for name, module in self.modules().items():
            if isinstance(module, nn.Module):
                module.load_state_dict(state[name])
            else:
                with torch.no_grad():
                    module.copy_(state[name])
        for name, optimizer in self.optimizers().items():
            optimizer.load_state_dict(state[name])
        for name in self.COUNTERS:
            setattr(self, name, int(state[name]))
