"""The hyperparameters of OFENet and HER as pydantic models (an agent's are in its registration's module:
workers/td3.py, sac.py).

They are here, apart from the networks they configure, because they import no torch: reading a spec (its
blocks are these models), building the command line's flags and ``auxrl status`` take a fraction of a
second, where importing torch takes 2.5-3.5 s on a 2-core VM. Each implementation imports its model from
here (workers/ofenet.py, her.py).
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from workers.strict import StrictModel, Widths


class OFENetConfig(StrictModel):
    """OFENet hyperparameters; layers/units default to the environment's Table 1 defaults."""

    layers: int | None = Field(None, ge=1, le=64, description="DenseNet blocks per part (None: Table 1 defaults)")
    units: int | None = Field(None, ge=1, le=4096, description="width of each block (None: Table 1 defaults)")
    activation: Literal["swish", "relu", "tanh"] = Field("swish", description="block activation")
    batch_norm: bool = Field(True, description="BatchNorm after each block's Linear")
    # Defaults: the original TF code (Keras BatchNormalization momentum 0.99 == torch 0.01, eps 1e-3;
    # Adam 3e-4). The authors' PyTorch port kept torch's BatchNorm defaults (0.1, 1e-5) and Adam 1e-3:
    # ``preset: authors`` (workers/presets.py).
    bn_momentum: float = Field(0.01, gt=0, le=1, description="torch-style BatchNorm momentum (original: 0.01; "
                               "authors: 0.1)")
    bn_eps: float = Field(1e-3, gt=0, description="BatchNorm epsilon (original: 1e-3; authors: 1e-5)")
    lr: float = Field(3e-4, gt=0, le=1, description="Adam learning rate of the auxiliary loss (original: 3e-4; "
                      "authors: 1e-3)")
    # Sect. 5: "In each iteration OFENet and agent are trained on the same sampled observations". The
    # authors' code samples twice (TD3 with_ofenet/main.py + TD3.py, SAC train.py + agent/sac.py):
    # docs/fidelity.md, row 1.
    batch: Literal["shared", "separate"] = Field(
        "shared", description="batches per training step: shared (OFENet and the agent update on one sampled "
        "batch, paper Sect. 5) or separate (each draws its own, as the authors' code does)")
    predict_goals: bool = Field(
        True, description="on goal envs (FetchSlide) fsp/fsdp predict the whole observation, achieved and desired "
        "goal included (31 dims: the paper's o_t, Table 1, and the authors' code); false: the 'observation' part "
        "only (25 dims)")


class HERConfig(StrictModel):
    """HER relabelling plus the agent settings HER runs use instead of the plain ones.

    Agent defaults follow RL Zoo's Fetch settings where they matter for HER (gamma 0.95, tau
    0.05, lr 1e-3) but keep 256-256 nets and batch 256, which a 2-core machine can train
    (RL Zoo uses 3 x 512 and batch 2048 on a GPU). ``None`` keeps the agent's own value.
    """

    n_sampled_goal: int = Field(4, ge=0, description="relabelled goals per real one ('future' strategy)")
    gamma: float | None = Field(0.95, gt=0, le=1, description="discount of HER runs")
    tau: float | None = Field(0.05, gt=0, le=1, description="Polyak rate of HER runs")
    lr: float | None = Field(1e-3, gt=0, le=1, description="actor/critic learning rate of HER runs")
    hidden: Widths | None = Field(None, description="actor/critic widths of HER runs")
    batch_size: int | None = Field(None, gt=0, description="batch of HER runs (None: the trial's)")

    @property
    def relabel_fraction(self) -> float:
        return self.n_sampled_goal / (self.n_sampled_goal + 1)

    def agent_overrides(self) -> dict:
        return {k: v for k, v in {"gamma": self.gamma, "tau": self.tau, "lr": self.lr,
                                  "hidden": self.hidden}.items() if v is not None}
