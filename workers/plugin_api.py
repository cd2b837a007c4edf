"""Everything a plugin imports, in one public module: what it registers (``register_task`` with ``AuxTask`` and
what a target may need: ``NextObs``, ``NextRewards``, ``NextActions``, ``NextDones``, ``KStepReturn``;
``register_agent`` with ``AgentStyle``), what an agent derives from (``TorchAgent``: its checkpoint
and action scale from its ``modules()``; ``StrictModel`` and ``Widths`` for its config), what it computes on
(``Batch``; ``Features``: the observations or OFENet's features the agent reads) and the network helpers the
built-in agents use. The names here are kept stable across versions; the modules behind them may move.

    from workers.plugin_api import AuxTask, register_task
"""

from __future__ import annotations

from workers.agents import AgentStyle, register_agent
from workers.auxiliary import AuxTask, register_task
from workers.nets import TwinQ, adam, autocast_once, backward, critic_step, mlp, soft_update
from workers.ofenet import Features
from workers.replay import Batch, KStepReturn, NextActions, NextDones, NextObs, NextRewards
from workers.strict import StrictModel, Widths
from workers.torch_agent import TorchAgent

__all__ = ["AgentStyle", "AuxTask", "Batch", "Features", "KStepReturn", "NextActions", "NextDones", "NextObs",
           "NextRewards", "StrictModel", "TorchAgent", "TwinQ", "Widths",
           "adam", "autocast_once", "backward", "critic_step", "mlp", "register_agent", "register_task",
           "soft_update"]
