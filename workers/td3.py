"""TD3 as auxrl knows it before any network is built: its hyperparameters, its presets' layers, its plot style,
and its registration, at the foot, as a plugin's is (workers/agents.py, the registry as auxrl reads it, imports
this module).

Torch-free, so that a spec is read without importing torch; the networks and the update are in
``td3_torch.py``, imported when the first agent is built. Its measured rates are its rows in
benchmarks/results/rates.json (orchestrator/rules/costs.py reads them).
"""

from __future__ import annotations

from pydantic import Field

from workers.agent_registry import AgentStyle, register_agent
from workers.strict import StrictModel, Widths


class TD3Config(StrictModel):
    hidden: Widths = Field((256, 256), min_length=1, description="actor and critic hidden widths")
    lr: float = Field(3e-4, gt=0, le=1, description="Adam learning rate of actor and critic")
    gamma: float = Field(0.99, gt=0, le=1, description="discount factor")
    tau: float = Field(0.005, gt=0, le=1, description="Polyak rate of the target networks")
    exploration_noise: float = Field(0.1, ge=0, description="Gaussian action noise std (x max_action)")
    policy_noise: float = Field(0.2, ge=0, description="target policy smoothing noise std (x max_action)")
    noise_clip: float = Field(0.5, ge=0, description="clip of the target policy noise (x max_action)")
    policy_freq: int = Field(2, ge=1, description="actor and target updates every N critic updates")


# Per preset, TD3's own layer (workers/presets.py says what each preset is): both publications evaluate TD3 on 10
# episodes (Fujimoto's code; the authors' with_ofenet/main.py); FetchSlide keeps the env's 100 under every preset
# (workers.envs.protocol_fields).
PRESETS = {"authors": {"eval_episodes": 10}, "authors-code": {"eval_episodes": 10}, "ota2020": {"eval_episodes": 10}}

# Its block is part of every spec's and trial's dump, given or not: the digests of grids started before agents
# were a registry hold it.
register_agent("td3", "workers.td3_torch:TD3", TD3Config, style=AgentStyle("-", "o", -1), presets=PRESETS,
               always_dumped=True, rank=0)
