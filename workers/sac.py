"""SAC as auxrl knows it before any network is built: its hyperparameters, its presets' layers, its plot style,
the fields its digests leave out at their defaults, and its registration, at the foot, as a plugin's is
(workers/agents.py, the registry as auxrl reads it, imports this module).

Torch-free, so that a spec is read without importing torch; the networks and the update are in
``sac_torch.py``, imported when the first agent is built. Its measured rates are its rows in
benchmarks/results/rates.json (orchestrator/rules/costs.py reads them).
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from workers.agent_registry import AgentStyle, register_agent
from workers.strict import StrictModel, Widths


class SACConfig(StrictModel):
    hidden: Widths = Field((256, 256), min_length=1, description="actor and critic hidden widths")
    lr: float = Field(3e-4, gt=0, le=1, description="Adam learning rate of actor and critic")
    alpha_lr: float = Field(3e-4, gt=0, le=1, description="Adam learning rate of the temperature")
    gamma: float = Field(0.99, gt=0, le=1, description="discount factor")
    tau: float = Field(0.005, gt=0, le=1, description="Polyak rate of the target critic")
    init_alpha: float = Field(0.1, gt=0, le=1e3, description="initial temperature, the fixed one when autotune is off "
                              "(pytorch_sac: 0.1; authors: 0.05)")
    autotune: bool = Field(True, description="learn the temperature towards target entropy -dim(a) (authors: false)")
    # Bounded so that exp(log_std) stays a usable std in fp32 and bf16 (e^10 = 22,026; e^-30 = 9e-14).
    log_std_min: float = Field(-5.0, ge=-30, le=10, description="lower bound of the actor's log-std (pytorch_sac: "
                               "-5; authors: -20)")
    log_std_max: float = Field(2.0, ge=-30, le=10, description="upper bound of the actor's log-std")
    init: Literal["torch", "orthogonal"] = Field("torch", description="weights of actor and critics: torch's default "
                                                 "or orthogonal with zero biases (pytorch_sac, authors)")
    actor_freq: int = Field(1, ge=1, description="actor and temperature updates every N critic updates")
    target_freq: int = Field(1, ge=1, description="target critic updates every N critic updates")
    # The authors' agent/sac.py multiplies the tanh action by max_action = 1.0 (0.4 on Humanoid) and clamps
    # it to the env's range: Pendulum's torque reaches +-1 of +-2 (docs/fidelity.md, row 5).
    max_action: float | None = Field(None, gt=0, description="None: the actor's [-1, 1] action is rescaled to "
                                     "the env's bounds; a number m: the env gets m times it, clipped to the bounds "
                                     "(the authors' code: 1.0, Humanoid 0.4)")

    @model_validator(mode="after")
    def _log_std_bounds_ordered(self) -> SACConfig:
        if self.log_std_min >= self.log_std_max:
            raise ValueError(f"log_std_min ({self.log_std_min}) must be below log_std_max ({self.log_std_max})")
        return self


# Per preset, SAC's own layer (workers/presets.py says what each preset is, docs/fidelity.md decides each point):
# its block's fields, trial fields, and "when" layers for the trials of an env (or her) they name.
_AUTHORS = {"sac": {"autotune": False, "init_alpha": 0.05, "log_std_min": -20.0, "log_std_max": 2.0,
                    "init": "orthogonal"},
            # the authors' train.yaml: replay_buffer_capacity: ${num_train_steps}; 3M covers the paper's longest run
            # (Humanoid), capacity is min(buffer_size, steps) (docs/fidelity.md, row 7)
            "eval_episodes": 100, "buffer_size": 3_000_000}
PRESETS = {
    "authors": _AUTHORS,
    # agent/sac.py scales the tanh action by max_action (0.4 on Humanoid) and has no FetchSlide in its list of
    # OFENet sizes: 6 x 40 (HER runs too: the code has no HER, so they get the same values)
    "authors-code": {**_AUTHORS, "sac": {**_AUTHORS["sac"], "max_action": 1.0},
                     "when": [({"env": "Humanoid-v5"}, {"sac": {"max_action": 0.4}}),
                              ({"env": "FetchSlideDense-v4"}, {"ofenet": {"layers": 6, "units": 40}})]},
    "ota2020": {"sac": {"autotune": True, "init_alpha": 0.1, "log_std_min": -5.0, "log_std_max": 2.0, "init": "torch"},
                "eval_episodes": 10},
}

# Its block is part of every spec's and trial's dump, given or not (the digests of grids started before agents were
# a registry hold it); max_action came after grids became resumable, so a digest leaves it out at its default.
register_agent("sac", "workers.sac_torch:SAC", SACConfig, style=AgentStyle(":", "s", 1, hollow=True),
               presets=PRESETS, always_dumped=True, added_fields=("max_action",), rank=1)
