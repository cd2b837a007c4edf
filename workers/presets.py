"""Named agent/OFENet settings: where the paper's text, the original OFENet code and the authors'
own code differ, a preset picks one column, and every field stays overridable.

``authors``: the authors' public PyTorch code (MoritzLange/NK_MA_Code, its ``sac.yaml`` and OFENet
port), i.e. what made the paper's figures: SAC with a fixed temperature 0.05, log-std in [-20, 2],
orthogonal initialisation and 100 evaluation episodes (TD3: 10); OFENet trained by Adam at 1e-3
with torch's BatchNorm defaults (momentum 0.1, eps 1e-5).

``ota2020``: the original OFENet (Ota et al., 2020, TensorFlow): Adam 3e-4 and Keras' BatchNorm
(momentum 0.99, i.e. torch 0.01, eps 1e-3); SAC with an auto-tuned temperature from 0.1 and
log-std in [-5, 2] (pytorch_sac), torch's default initialisation, 10 evaluation episodes. These are
also the models' own defaults, so a trial without a preset computes what ``ota2020`` computes.

A preset fills only fields a trial does not set itself: a spec's or a flag's value always wins.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Annotated, Any

from pydantic import AfterValidator, BaseModel

# name -> {"ofenet"/"td3"/"sac": agent or OFENet fields, "by_algo": {algo: trial fields of that algo's trials}}
PRESETS: dict[str, dict[str, Any]] = {
    "authors": {
        "ofenet": {"lr": 1e-3, "bn_momentum": 0.1, "bn_eps": 1e-5},
        "sac": {"autotune": False, "init_alpha": 0.05, "log_std_min": -20.0, "log_std_max": 2.0, "init": "orthogonal"},
        "by_algo": {"td3": {"eval_episodes": 10}, "sac": {"eval_episodes": 100}},
    },
    "ota2020": {
        "ofenet": {"lr": 3e-4, "bn_momentum": 0.01, "bn_eps": 1e-3},
        "sac": {"autotune": True, "init_alpha": 0.1, "log_std_min": -5.0, "log_std_max": 2.0, "init": "torch"},
        "by_algo": {"td3": {"eval_episodes": 10}, "sac": {"eval_episodes": 10}},
    },
}
PARTS = ("ofenet", "td3", "sac")


def check_preset(name: str) -> str:
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose from {', '.join(PRESETS)}")
    return name


PresetName = Annotated[str, AfterValidator(check_preset)]
PRESET_HELP = (f"named settings ({', '.join(PRESETS)}; workers/presets.py) filling every field not set; without "
               "one the models' defaults (= ota2020) hold; recorded as the run's preset param and tag")
"""A preset's name as a field type: validated wherever a preset can be chosen (trial, spec, override)."""


def apply_preset(data: Mapping[str, Any]) -> dict[str, Any]:
    """A trial's fields with its preset's values filled in wherever the trial sets none."""
    out = dict(data)
    name = out.get("preset")
    if not name:
        return out
    preset = PRESETS[check_preset(name)]
    for part in PARTS:
        given = out.get(part) or {}
        if isinstance(given, BaseModel):
            given = given.model_dump(exclude_unset=True)
        if preset.get(part):
            out[part] = {**preset[part], **given}
    for field, value in preset.get("by_algo", {}).get(out.get("algo"), {}).items():
        out.setdefault(field, value)
    return out
