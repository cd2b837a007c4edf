"""Named settings: where the paper's text, the original OFENet code and the authors' own code differ,
a preset picks one column, and every field stays overridable. docs/fidelity.md decides each point.

``authors``: the authors' public code's settings (MoritzLange/NK_MA_Code at a607bf0: its ``sac.yaml``,
``train.yaml`` and OFENet port) on the protocol the paper's text states. Settings: SAC with a fixed
temperature 0.05, log-std in [-20, 2], orthogonal initialisation, 100 evaluation episodes (TD3: 10; on
FetchSlide every agent gets the env's 100, ``workers.envs.protocol_fields``, under every preset) and
a replay that keeps every step (``buffer_size`` 3M: the code sizes SAC's buffer to the run's steps);
OFENet trained by Adam at 1e-3 with torch's BatchNorm defaults (momentum 0.1, eps 1e-5). Protocol, as
Sect. 5 and Table 1 state it: OFENet and the agent on one shared batch per step, Table 1's OFENet widths
for both agents, actions scaled to the env's bounds. The default of ``experiments/paper.yaml`` and
what every reproduction in the README ran.

``authors-code``: ``authors`` plus the authors' code where it departs from the paper's text: separate
batches for OFENet and the agent, SAC's actions scaled by ``max_action`` 1.0 (0.4 on Humanoid) and
OFENet 6 x 40 for SAC on FetchSlide (the env is missing from ``agent/sac.py``'s list). Not copied: SAC's
episodes reset only at evaluations (a defect, docs/fidelity.md row 6). Where the code has no HER (the
paper's HER runs used a modified Stable-Baselines3 that is not published), HER runs get the same values:
SAC+HER on FetchSlide is 6 x 40 too.

``ota2020``: the original OFENet (Ota et al., 2020, TensorFlow): Adam 3e-4 and Keras' BatchNorm
(momentum 0.99, i.e. torch 0.01, eps 1e-3); SAC with pytorch_sac's auto-tuned temperature from 0.1 and
log-std in [-5, 2], but torch's default initialisation, 10 evaluation episodes. SAC's nets, batch and
learning rates stay the authors' 256 / 256 / 3e-4 here too: pytorch_sac's own defaults (1024-wide nets,
batch 1024, lr 1e-4, orthogonal init) are in no preset (docs/fidelity.md, row 16). These are also the
models' own defaults, so a trial without a preset computes what ``ota2020`` computes.

A preset fills only fields a trial does not set itself: a spec's or a flag's value always wins.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Annotated, Any

from pydantic import AfterValidator, BaseModel

from workers.agents import AGENTS
from workers.envs import PAPER_ALIASES


def parts() -> tuple[str, ...]:
    """The keys of a preset layer that are nested models: OFENet's and each registered agent's block."""
    return ("ofenet", *AGENTS)


def _extend(base: Mapping[str, Any], more: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` with ``more``'s part fields merged in and its conditional layers appended."""
    out = {part: {**base.get(part, {}), **more.get(part, {})} for part in parts() if base.get(part) or more.get(part)}
    out["when"] = [*base.get("when", []), *more.get("when", [])]
    return out


# A preset: part fields ("ofenet" or an agent's name) for every trial, and "when": (condition, layer) pairs whose
# layer (part fields and trial fields) holds for the trials matching every key of the condition (env with
# today's id, algo, her). Later layers win over earlier ones; a trial's own values win over all. What a preset
# sets for one agent is in that agent's registration (``presets``: workers/td3.py, sac.py), applied after
# these layers, with "when" layers of its own.
_AUTHORS: dict[str, Any] = {"ofenet": {"lr": 1e-3, "bn_momentum": 0.1, "bn_eps": 1e-5}}
PRESETS: dict[str, dict[str, Any]] = {
    "authors": _AUTHORS,
    "authors-code": _extend(_AUTHORS, {"ofenet": {"batch": "separate"}}),
    "ota2020": {"ofenet": {"lr": 3e-4, "bn_momentum": 0.01, "bn_eps": 1e-3}},
}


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
    trial = {"env": PAPER_ALIASES.get(out.get("env"), out.get("env")), "algo": out.get("algo"),
             "her": bool(out.get("her", False))}
    agent = AGENTS.get(out.get("algo"))  # a registered agent's own layer for this preset (register_agent)
    layers = []
    for layer in (preset, agent.presets.get(name) if agent is not None else None):
        if layer:
            layers += [layer, *(more for when, more in layer.get("when", [])
                                if all(trial.get(key) == value for key, value in when.items()))]
    nested: dict[str, dict[str, Any]] = {part: {} for part in parts()}
    fields: dict[str, Any] = {}
    for layer in layers:
        for key, value in layer.items():
            if key in nested:
                nested[key].update(value)
            elif key != "when":
                fields[key] = value
    for part, values in nested.items():
        if values:
            given = out.get(part) or {}
            if isinstance(given, BaseModel):
                given = given.model_dump(exclude_unset=True)
            out[part] = {**values, **given}
    for field, value in fields.items():
        out.setdefault(field, value)
    return out
