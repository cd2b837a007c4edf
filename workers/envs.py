"""Environments: the paper's ids on today's gymnasium stack, goal-env flattening and per-env facts.

The paper ran mujoco-py ``-v2`` ids; gymnasium 1.x only ships the ``mujoco``-binding ``-v5``
ones (and gymnasium-robotics ``FetchSlideDense-v4``), so the paper's ids are accepted as
aliases and the substitution is logged.
"""

from __future__ import annotations

import contextlib
import difflib
import functools
import importlib
import io
import json
import logging
import sys
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

log = logging.getLogger(__name__)

PAPER_ALIASES: dict[str, str] = {
    "Hopper-v2": "Hopper-v5",
    "HalfCheetah-v2": "HalfCheetah-v5",
    "Humanoid-v2": "Humanoid-v5",
    "FetchSlideDense-v1": "FetchSlideDense-v4",
}

# Goal envs are flattened in this order (paper Table 1: 25 + 3 + 3 = 31 dims for FetchSlideDense).
GOAL_KEYS = ("observation", "achieved_goal", "desired_goal")


@dataclass(frozen=True, kw_only=True)
class EnvDefaults:
    """What the paper fixes per environment."""

    layers: int
    """OFENet MLP-DenseNet blocks per part (Table 1)."""
    units: int
    """Width of each block (Table 1)."""
    warmup_steps: int
    """Random-policy steps before training (Sect. 5: 1,000 for Pendulum, 10,000 otherwise)."""
    target_dim: int | None
    """Leading observation entries predicted by fsp/fsdp; None = the whole observation."""
    make_kwargs: Mapping[str, Any] = field(default_factory=dict)
    """Keyword arguments of ``gymnasium.make`` that give the paper's observation (Table 1)."""
    score: str = "return"
    """What runs are scored by (SE80, normalised max return): return, success_any, success_rate."""
    eval_episodes: int | None = None
    """Episodes per evaluation where the paper fixes them for the env (it wins over a preset's per-agent
    count; a trial's own value wins over it); None: the preset's or the model's."""


# Humanoid: Table 1's dim(o) = 292 is the v2 observation without its contact forces (cfrc_ext); the
# same observation on v5 is 270 dims (348 with the contact forces, gymnasium's default). target_dim
# 270 keeps fsp/fsdp on that part when a spec turns the contact forces back on (env_kwargs).
# FetchSlide is scored, as the authors did, by success at any step of the episode (success_any), over 100
# evaluation episodes ("in how many cases out of 100", Sect. 5; the authors' code too), for every agent and preset.
# FetchSlide's fsp/fsdp predict all 31 dims (the paper's o_t, Table 1; the authors' misc.py target 31);
# ofenet.predict_goals false keeps them to the 25-dim 'observation' part (docs/fidelity.md, row 2).
ENV_DEFAULTS: dict[str, EnvDefaults] = {
    "Pendulum-v1": EnvDefaults(layers=2, units=10, warmup_steps=1_000, target_dim=None),
    "Hopper-v5": EnvDefaults(layers=6, units=40, warmup_steps=10_000, target_dim=None),
    "HalfCheetah-v5": EnvDefaults(layers=8, units=30, warmup_steps=10_000, target_dim=None),
    "Humanoid-v5": EnvDefaults(layers=8, units=30, warmup_steps=10_000, target_dim=270,
                             make_kwargs={"include_cfrc_ext_in_observation": False}),
    "FetchSlideDense-v4": EnvDefaults(layers=8, units=30, warmup_steps=10_000, target_dim=None, score="success_any",
                                         eval_episodes=100),
}
FALLBACK_DEFAULTS = EnvDefaults(layers=8, units=30, warmup_steps=10_000, target_dim=None)


class UnknownEnvError(ValueError):
    """The id is neither a paper alias nor a registered gymnasium id."""


def _register_robotics() -> None:
    try:
        # Its import prints a notice about Adroit reward versions (envs we never use).
        with contextlib.redirect_stderr(io.StringIO()):
            import gymnasium_robotics  # registers the Fetch envs
        gym.register_envs(gymnasium_robotics)
    except ImportError:  # pragma: no cover - gymnasium-robotics is a project dependency
        pass


def registered_ids() -> list[str]:
    _register_robotics()
    return sorted(gym.registry.keys())


def _raised_at(err: BaseException, module: str) -> str:
    """' (at FILE:LINE)' of the innermost frame of ``err``'s traceback in the module's own files, if any."""
    frames = []
    tb = err.__traceback__
    while tb is not None:
        frames.append(tb.tb_frame.f_code.co_filename + f":{tb.tb_lineno}")
        tb = tb.tb_next
    top = module.split(".")[0]
    own = [f for f in frames if f"/{top}" in f or f.startswith(top)]
    return f" (at {own[-1]})" if own else ""


def resolve_env_id(env_id: str) -> str:
    """Map a paper id to today's id; raise UnknownEnvError listing the known ids otherwise.

    ``package.module:EnvName-v0`` (gymnasium's own syntax) imports the module, which registers
    a custom environment, in every process that builds it.
    """
    if ":" in env_id:
        module, _, name = env_id.partition(":")
        from workers.plugins import refuses_imports

        if module not in sys.modules and refuses_imports():
            raise UnknownEnvError(f"environment {env_id[:200]!r}: its module {module[:100]!r} is named by the data "
                                  "being read, so not imported (auxrl runs no code from data); pass --plugin "
                                  f"{module[:100]} to trust it")
        try:
            importlib.import_module(module)
        except ImportError as err:
            raise UnknownEnvError(f"environment {env_id!r}: cannot import module {module!r} ({err})") from None
        except (Exception, SystemExit) as err:  # the module itself raises on import: said as such, no traceback
            where = _raised_at(err, module)
            raise UnknownEnvError(f"environment {env_id!r}: importing module {module!r} raised "
                                  f"{type(err).__name__}: {str(err).strip()[:200]}{where}") from None
        if name not in gym.registry:
            raise UnknownEnvError(f"environment {env_id!r}: module {module!r} registers no {name!r}")
        return env_id
    resolved = PAPER_ALIASES.get(env_id, env_id)
    known = registered_ids()
    if resolved not in known:
        close = difflib.get_close_matches(env_id, known + list(PAPER_ALIASES), n=3, cutoff=0.6)
        hint = f" Did you mean: {', '.join(close)}?" if close else ""
        paper = ", ".join([*ENV_DEFAULTS, *PAPER_ALIASES])
        raise UnknownEnvError(
            f"unknown environment {env_id!r}.{hint} The paper's environments are: {paper}; "
            f"any of the {len(known)} registered gymnasium ids works too (`auxrl envs` lists them)."
        )
    return resolved


@dataclass(frozen=True)
class CatalogueEntry:
    env_id: str
    family: str
    """Where the env comes from: gymnasium's mujoco, classic_control, box2d; robotics' fetch, maze, ..."""
    usable: bool
    why_not: str = ""
    """For an env TD3/SAC cannot run: 'discrete actions' or why it cannot be built here."""


def family_of(env_id: str) -> str:
    entry = str(gym.spec(env_id).entry_point)
    module = entry.split(":")[0].split(".")
    if module[0] == "gymnasium_robotics":
        return "robotics " + (module[2] if len(module) > 2 else "")
    return module[2] if module[:2] == ["gymnasium", "envs"] and len(module) > 2 else module[0]


def catalogue() -> list[CatalogueEntry]:
    """Every registered id, built once (a few seconds in all): whether TD3/SAC can run it, and why not."""
    out = []
    for env_id in registered_ids():
        try:
            with contextlib.redirect_stderr(io.StringIO()), warnings.catch_warnings():
                warnings.simplefilter("ignore")
                env = gym.make(env_id)
                continuous = isinstance(env.action_space, gym.spaces.Box)
                env.close()
            why = "" if continuous else "discrete actions"
        except Exception as err:
            why = f"cannot be built here ({type(err).__name__})"
        out.append(CatalogueEntry(env_id, family_of(env_id), not why, why))
    return out


def defaults_for(env_id: str) -> EnvDefaults:
    return ENV_DEFAULTS.get(resolve_env_id(env_id), FALLBACK_DEFAULTS)


def protocol_fields(env_id: Any) -> dict[str, Any]:
    """The trial fields the paper fixes for this env whatever the agent or preset (FetchSlide: 100 evaluation
    episodes); empty for an env without any, or an id that is not one (its validation says why)."""
    defaults = ENV_DEFAULTS.get(PAPER_ALIASES.get(env_id, env_id)) if isinstance(env_id, str) else None
    if defaults is None or defaults.eval_episodes is None:
        return {}
    return {"eval_episodes": defaults.eval_episodes}


class FlattenGoalObservation(gym.ObservationWrapper):
    """Concatenates a goal env's dict observation into one float32 vector (GOAL_KEYS order)."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        spaces = env.observation_space.spaces
        self.key_dims = {key: int(np.prod(spaces[key].shape)) for key in GOAL_KEYS}
        total = sum(self.key_dims.values())
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(total,), dtype=np.float32)

    def observation(self, observation: dict) -> np.ndarray:
        return np.concatenate([np.asarray(observation[k], dtype=np.float32).ravel() for k in GOAL_KEYS])


class Float32Observation(gym.ObservationWrapper):
    def __init__(self, env: gym.Env):
        super().__init__(env)
        space = env.observation_space
        self.observation_space = gym.spaces.Box(
            space.low.astype(np.float32), space.high.astype(np.float32), dtype=np.float32
        )

    def observation(self, observation: np.ndarray) -> np.ndarray:
        return np.asarray(observation, dtype=np.float32)


def is_goal_space(space: gym.Space) -> bool:
    return isinstance(space, gym.spaces.Dict) and all(k in space.spaces for k in GOAL_KEYS)


@dataclass(frozen=True, kw_only=True)
class EnvInfo:
    env_id: str
    """The id actually built (after alias resolution)."""
    obs_dim: int
    act_dim: int
    target_dim: int
    """Leading observation entries that fsp/fsdp predict (goals included on a goal env)."""
    goal_env: bool
    defaults: EnvDefaults
    observation_part: int | None = None
    """A goal env's 'observation' part (its leading entries, GOAL_KEYS order) without the goals; None elsewhere."""

    def predicted_dim(self, *, goals: bool = True) -> int:
        """Leading entries fsp/fsdp predict: ``target_dim``; on a goal env without ``goals`` its
        'observation' part only (``ofenet.predict_goals: false``)."""
        return self.target_dim if goals or self.observation_part is None else self.observation_part


def make_env(env_id: str, kwargs: Mapping[str, Any] | None = None) -> tuple[gym.Env, EnvInfo]:
    """Build ``env_id`` (paper ids accepted) with a flat float32 Box observation; ``kwargs`` go to
    ``gymnasium.make`` (None: the env's default ones, e.g. Humanoid without contact forces)."""
    resolved = resolve_env_id(env_id)
    if resolved != env_id:
        log.info("environment %s is not on today's stack: using %s instead", env_id, resolved)
    defaults = ENV_DEFAULTS.get(resolved, FALLBACK_DEFAULTS)
    env = gym.make(resolved, **(defaults.make_kwargs if kwargs is None else kwargs))
    if not isinstance(env.action_space, gym.spaces.Box):
        env.close()
        raise UnknownEnvError(f"environment {env_id!r} has a {type(env.action_space).__name__} action "
                              "space; TD3 and SAC need a continuous (Box) one")
    goal_env = is_goal_space(env.observation_space)
    if goal_env:
        env = FlattenGoalObservation(env)
    elif isinstance(env.observation_space, gym.spaces.Box):
        env = Float32Observation(env)
    else:
        env.close()
        raise UnknownEnvError(f"environment {env_id!r} has an unsupported observation space "
                              f"{env.observation_space}")
    obs_dim = int(env.observation_space.shape[0])
    info = EnvInfo(
        env_id=resolved,
        obs_dim=obs_dim,
        act_dim=int(env.action_space.shape[0]),
        target_dim=min(defaults.target_dim or obs_dim, obs_dim),
        goal_env=goal_env,
        defaults=defaults,
        observation_part=env.key_dims["observation"] if goal_env else None,
    )
    return env, info


def env_info(env_id: str, kwargs: Mapping[str, Any] | None = None) -> EnvInfo:
    """What building ``env_id`` gives (dims, goal env), built once per process and id x kwargs: the
    spec check and the memory estimate both ask."""
    return _env_info(env_id, json.dumps(kwargs, sort_keys=True) if kwargs is not None else None)


@functools.cache
def _env_info(env_id: str, kwargs_json: str | None) -> EnvInfo:
    env, info = make_env(env_id, None if kwargs_json is None else json.loads(kwargs_json))
    env.close()
    return info
