"""The ``tune:`` block of a spec: what ``auxrl tune`` searches (OFENet's widths and learning rate), by which
objective, with which scheduler."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, ValidationError, field_validator, model_validator

from workers.hyperparams import OFENetConfig
from workers.strict import StrictModel


class _Strict(StrictModel):
    """A spec block: workers.strict's rule (no unknown key, finite numbers, no booleans as numbers)."""


class Range(_Strict):
    low: float
    high: float
    log: bool = False

    @model_validator(mode="after")
    def _ordered(self) -> Range:
        if not self.low < self.high:
            raise ValueError(f"low ({self.low}) must be below high ({self.high})")
        if self.log and self.low <= 0:
            raise ValueError("a log range needs low > 0")
        return self


TUNABLE = {"layers": int, "units": int, "lr": float}
"""OFENet's fields a study searches; their bounds are OFENetConfig's own (``_within_the_model``)."""
MAX_TRIALS = 10_000
"""Optuna trials per study at most: beyond, no search on one machine or a lab's cluster ends."""


def _within_the_model(name: str, value: float) -> None:
    """A ValueError where OFENetConfig itself would refuse ``value`` for ``name`` (its own bounds, one rule)."""
    try:
        OFENetConfig.model_validate({name: int(value) if TUNABLE[name] is int else float(value)})
    except ValidationError as err:
        reason = err.errors()[0]["msg"]
        raise ValueError(f"{name}: {value:g} is outside what ofenet.{name} takes ({reason})") from None


class AshaSpec(_Strict):
    grace_period: int | None = Field(None, gt=0, description="env steps before a trial may be stopped "
                                     "(default: a quarter of the trial's steps)")
    reduction_factor: float = Field(3.0, gt=1, description="ASHA's halving rate")


class TuneSpec(_Strict):
    """``auxrl tune``: Optuna search over OFENet widths per env x algo x task cell."""

    n_trials: int = Field(gt=0, le=MAX_TRIALS, description="Optuna trials per study (per cell); --resume adds as "
                          "many again")
    seeds: list[int] = Field([0], min_length=1, description="seeds run inside each trial and averaged")
    space: dict[str, list | Range] = Field(min_length=1, description="layers, units, lr: a list = choices, "
                                           "a mapping {low, high, log} = a range")
    objective: Literal["auc", "final"] = Field("auc", description="auc: area under the seed-mean curve normalised "
                                               "by the cell's baseline (auxrl tune runs it first, tune.seeds, where "
                                               "the experiment has none; a degenerate one falls back to final, said "
                                               "in the output); final: mean of the last last_k evaluations")
    last_k: int = Field(3, gt=0, description="evaluations averaged by the 'final' objective")
    storage: str | None = Field(None, description="Optuna storage: an RDB URL, or None for a JournalStorage file "
                                "under the Tune storage path")
    asha: AshaSpec = Field(default_factory=AshaSpec)
    max_concurrent: int = Field(0, ge=0, description="trials at once per study (0: as resources allow)")

    @field_validator("space")
    @classmethod
    def _space(cls, space: dict) -> dict:
        for name, dist in space.items():
            if name not in TUNABLE:
                raise ValueError(f"{name}: not tunable; choose from {', '.join(TUNABLE)}")
            kind = TUNABLE[name]
            if isinstance(dist, list):
                if not dist:
                    raise ValueError(f"{name}: an empty list of choices")
                if any(not isinstance(v, int | float) or isinstance(v, bool) or v <= 0 for v in dist):
                    raise ValueError(f"{name}: choices must be positive numbers")
                if kind is int and any(float(v) != int(v) for v in dist):
                    raise ValueError(f"{name}: choices must be whole numbers")
            elif kind is int and (dist.low < 1 or dist.low != int(dist.low) or dist.high != int(dist.high)):
                raise ValueError(f"{name}: an integer range needs whole bounds >= 1")
            for value in dist if isinstance(dist, list) else (dist.low, dist.high):
                _within_the_model(name, value)
        return space
