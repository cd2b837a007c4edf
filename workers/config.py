"""Configuration of one trial: data, validated at load time, with derived values as properties."""

from __future__ import annotations

import typing
from collections.abc import Mapping
from typing import Any, Literal

from pydantic import BaseModel, Field, ValidationError, field_validator, model_validator

from workers.agents import AgentBlocks, check_algo
from workers.auxiliary import check_task
from workers.envs import EnvDefaults, EnvInfo, defaults_for, protocol_fields, resolve_env_id
from workers.hyperparams import HERConfig, OFENetConfig
from workers.plugins import PLUGINS_HELP, load_plugins
from workers.presets import PRESET_HELP, PresetName, apply_preset
from workers.records import EVAL_PREFIX, CellKey
from workers.strict import unknown_key

# What a run can be scored by (SE80, normalised max return, the report, the tuner) -> its metric.
ScoreName = Literal["return", "success_any", "success_rate"]
SCORES = {name: f"{EVAL_PREFIX}{name}" for name in typing.get_args(ScoreName)}
SCORE_HELP = ("what SE80, normalised max return, the report and the tuner use: return, success_any (success at any "
              "step of an evaluation episode) or success_rate (at its last step); default: success_any on "
              "FetchSlide, else return")


MAX_SEED = 2**32 - 1  # what every seeded library takes (numpy's legacy seeding, gymnasium spaces, Ray's int64)


def checkpoint_interval(cfg: TrialConfig, every: int | None = None) -> int:
    """Env steps between a trial's checkpoints: ``every`` (a grid's execution.checkpoint_every), else the
    trial's own checkpoint_every, else every evaluation. The one rule for auxrl run, grids and costs."""
    return int(every or cfg.checkpoint_every or cfg.eval_every)


def checkpoint_due(step: int, last: int, every: int | None, total: int) -> bool:
    """Whether a trial at env step ``step`` saves a checkpoint now: ``every`` env steps (the interval of
    checkpoint_interval) have passed since its last one (at step ``last``: the checkpoint it resumed
    from, 0 afresh), or it reached its last step ``total``; never at step 0, never without ``every``.
    The one rule of auxrl run (asked at every step) and of grids (asked at each evaluation: a
    checkpoint rides on a report)."""
    return bool(every) and step > 0 and (step - last >= every or step >= total)


class TrialConfig(AgentBlocks):
    """One (env, algo, aux, seed) trial with everything it needs to run. Each registered agent's
    hyperparameters are a block under its name (``td3:``, ``sac:``; workers.agents.AgentBlocks)."""

    BLOCKS_AFTER = "ofenet"

    env: str = Field(description="gymnasium id; the paper's -v2/-v1 ids are accepted as aliases")
    algo: str = Field(description="the agent: a registered one (built in: the paper's two; a plugin may add more)")
    aux: str = Field(description="auxiliary task: none (baseline, raw observations), rwp, fsp, fsdp, or a weighted "
                     "combination such as fsp+rwp or fsp+0.5*rwp (stored in one canonical spelling)")
    seed: int = Field(ge=0, le=MAX_SEED, description="seeds torch, numpy, the envs and the replay buffer "
                      "(0 to 2^32 - 1)")
    her: bool = Field(False, description="hindsight experience replay (goal envs only)")
    her_config: HERConfig = Field(default_factory=HERConfig, description="relabelling and agent settings of HER runs")
    preset: PresetName | None = Field(None, description=PRESET_HELP)
    score: ScoreName | None = Field(None, description=SCORE_HELP)
    env_kwargs: dict[str, Any] | None = Field(None, description="keyword arguments of gymnasium.make (None: the "
                                              "paper's observation, e.g. Humanoid without contact forces)")
    steps: int = Field(gt=0, description="total environment steps, warm-up included")
    eval_every: int = Field(10_000, gt=0, description="environment steps between evaluations")
    eval_episodes: int = Field(10, gt=0, description="deterministic episodes per evaluation")
    warmup_steps: int | None = Field(None, ge=0, description="random-policy steps (None: 1,000 Pendulum, else 10,000)")
    pretrain_steps: int | None = Field(None, ge=0, description="OFENet updates on warm-up data (None: = warm-up steps)")
    batch_size: int = Field(256, gt=0, description="transitions per update (ofenet.batch: whether OFENet and the "
                            "agent share one)")
    # 1M transitions as the authors' TD3 (Fujimoto's) and SB3 keep; the authors' SAC keeps every step
    # (train.yaml), which preset authors sets (3M: Humanoid's 3.5 GB; docs/fidelity.md, row 7).
    buffer_size: int = Field(1_000_000, gt=0, description="replay capacity in transitions (the oldest are "
                             "overwritten); memory is allocated for min(buffer_size, steps)")
    log_every: int = Field(1_000, gt=0, description="environment steps between train/aux metric reports")
    checkpoint_every: int | None = Field(None, gt=0, description="environment steps between checkpoints")
    checkpoint_dir: str | None = Field(None, description="where checkpoints go (needed by checkpoint_every)")
    device: str = Field("auto", description="auto (CUDA when present), cpu, cuda or cuda:N")
    threads: int = Field(1, gt=0, description="torch intra-op threads")
    # auto by default: benchmarks/learning_precision.py shows bf16 learning as fp32 does (Pendulum TD3/SAC
    # none/fsp, HalfCheetah TD3 fsp; README "Benchmarks") at 1.7-1.8x the OFENet training speed.
    precision: Literal["fp32", "bf16", "auto"] = Field(
        "auto", description="matmuls of the training updates: fp32, bf16 (autocast; weights, gradients and optimiser "
        "state stay fp32) or auto (bf16 where the CPU has AVX512-BF16/AMX or the GPU bf16, else fp32); the one used "
        "is the run's precision_used param")
    compile: bool = Field(False, description="torch.compile OFENet's training pass (inductor, dynamic=False; seconds "
                          "to compile once per process; eager if no compiler works here)")
    ofenet: OFENetConfig = Field(default_factory=OFENetConfig)
    plugins: tuple[str, ...] = Field((), description=PLUGINS_HELP)

    @classmethod
    def prepare(cls, data: dict[str, Any]) -> dict[str, Any]:
        """Its plugins imported (their tasks and agents are then valid), the env's protocol
        (workers.envs.protocol_fields), then the preset, each only where the trial sets nothing: the
        paper's per-env count wins over a preset's per-agent one."""
        plugins = data.get("plugins")
        if isinstance(plugins, (list, tuple)) and all(isinstance(p, str) for p in plugins):
            load_plugins(plugins)
        return apply_preset({**protocol_fields(data.get("env")), **data})

    @field_validator("env")
    @classmethod
    def _known_env(cls, env: str) -> str:
        resolve_env_id(env)
        return env

    @field_validator("aux")
    @classmethod
    def _known_task(cls, aux: str) -> str:
        return check_task(aux)

    @field_validator("algo")
    @classmethod
    def _known_algo(cls, algo: str) -> str:
        return check_algo(algo)

    @field_validator("device")
    @classmethod
    def _device(cls, device: str) -> str:
        if device not in ("auto", "cpu", "cuda") and not (device.startswith("cuda:") and device[5:].isdigit()):
            raise ValueError(f"device must be auto, cpu, cuda or cuda:N, not {device!r}")
        return device

    @model_validator(mode="after")
    def _consistent(self) -> TrialConfig:
        if self.checkpoint_every and not self.checkpoint_dir:
            raise ValueError("checkpoint_every needs a checkpoint_dir")
        if self.batch > self.buffer_size:
            raise ValueError(f"batch_size {self.batch:,} is larger than buffer_size {self.buffer_size:,}: the replay "
                             "buffer never holds one batch of distinct transitions; lower batch_size or raise "
                             "buffer_size")
        for problem, explicit in self._step_problems():
            if explicit:
                raise ValueError(problem)
        return self

    def _step_problems(self) -> list[tuple[str, bool]]:
        """Warm-up or evaluation interval beyond the trial's steps, and whether the trial set that value
        itself (an error) or took a default (a warning: ``warnings``)."""
        out = []
        if self.warmup > self.steps:
            explicit = self.warmup_steps is not None
            default = "" if explicit else f" (the default on {self.env})"
            out.append((f"warmup_steps {self.warmup:,}{default} is more than steps {self.steps:,}: the whole trial "
                        "would be random-policy steps (set warmup_steps below steps)", explicit))
        if self.eval_every > self.steps:  # odd but not wrong (and a dumped config cannot tell a default): said
            default = "" if "eval_every" in self.model_fields_set else " (the default)"
            out.append((f"eval_every {self.eval_every:,}{default} is more than steps {self.steps:,}: the trial would "
                        "be evaluated at its start and end only (set eval_every <= steps)", False))
        return out

    @property
    def warnings(self) -> list[str]:
        """What a default makes odd about this trial (said once before it runs, not refused)."""
        return [problem for problem, explicit in self._step_problems() if not explicit]

    @property
    def env_defaults(self) -> EnvDefaults:
        return defaults_for(self.env)

    @property
    def resolved_env(self) -> str:
        return resolve_env_id(self.env)

    @property
    def score_name(self) -> str:
        """What the run is scored by: the trial's ``score``, else the env's (success_any on FetchSlide)."""
        return self.score or self.env_defaults.score

    @property
    def score_metric(self) -> str:
        return SCORES[self.score_name]

    @property
    def make_kwargs(self) -> dict[str, Any]:
        return dict(self.env_defaults.make_kwargs if self.env_kwargs is None else self.env_kwargs)

    @property
    def warmup(self) -> int:
        return self.env_defaults.warmup_steps if self.warmup_steps is None else self.warmup_steps

    @property
    def pretrain(self) -> int:
        return self.warmup if self.pretrain_steps is None else self.pretrain_steps

    @property
    def ofenet_layers(self) -> int:
        return self.ofenet.layers or self.env_defaults.layers

    @property
    def ofenet_units(self) -> int:
        return self.ofenet.units or self.env_defaults.units

    def target_dim(self, info: EnvInfo) -> int:
        """Leading observation entries fsp/fsdp predict in this trial: the env's (Humanoid: the 270 that
        are not contact forces); on a goal env the whole observation, or its 'observation' part only
        without ``ofenet.predict_goals``. The one rule for the trial and its memory estimate."""
        return info.predicted_dim(goals=self.ofenet.predict_goals)

    @property
    def uses_ofenet(self) -> bool:
        return self.aux != "none"

    @property
    def cell(self) -> CellKey:
        return CellKey(self.env, self.algo, self.her, self.aux)

    @property
    def key(self) -> str:
        """The trial's identity in its grid (tag ``auxrl.trial_key``): retries and resumes find its run by it."""
        return f"{self.env}/{self.algo}/{self.aux}/seed{self.seed}/her{int(self.her)}"

    @property
    def run_name(self) -> str:
        """The name people read in MLflow, what tells runs of one grid apart first (a narrow runs column
        shows ``fsp s0 td3 ...``): task, seed, algorithm (HER on it), environment. ``fsp s0 td3 Pendulum-v1``."""
        algo = f"{self.algo}+her" if self.her else self.algo
        return f"{self.aux} s{self.seed} {algo} {self.env}"

    @property
    def batch(self) -> int:
        """Transitions per update: HER runs may use their own batch size."""
        return (self.her_config.batch_size or self.batch_size) if self.her else self.batch_size

    def agent_config(self) -> BaseModel:
        """The agent's hyperparameters: its block (its config's defaults where none is given), with HER's
        agent settings on HER runs (those its config has)."""
        agent = self.block(self.algo)
        if not self.her:
            return agent
        return agent.model_copy(update={k: v for k, v in self.her_config.agent_overrides().items()
                                        if k in type(agent).model_fields})

    def resolved(self) -> dict[str, Any]:
        """The config with every default that depends on the env filled in (for tracking)."""
        data = self.model_dump(mode="json")
        data["warmup_steps"] = self.warmup
        data["pretrain_steps"] = self.pretrain
        data["preset"] = self.preset or "none"
        data["score"] = self.score_name
        if not self.her:
            data.pop("her_config")
        data["env_kwargs"] = self.make_kwargs
        data["ofenet"] = {**data["ofenet"], "layers": self.ofenet_layers, "units": self.ofenet_units}
        for name in self.given_blocks():
            if name != self.algo:
                data.pop(name)
        data[self.algo] = self.block(self.algo).model_dump(mode="json")
        if not self.uses_ofenet:
            data.pop("ofenet")
        if not self.plugins:
            data.pop("plugins")
        return data


def error_message(e: Mapping[str, Any]) -> str:
    """pydantic's message for one error, said for a spec's author: a number YAML read as a string
    (``1e5``, ``100k``) is named as such, with what to write instead."""
    msg = e["msg"].removeprefix("Value error, ")
    value = e.get("input")
    if e["type"] in ("int_parsing", "int_from_float", "float_parsing") and isinstance(value, str):
        try:
            number = float(value.replace("_", ""))
        except ValueError:
            return f"{msg} (got the text {cut(value, 40)!r})"
        whole = f"{int(number)}" if number.is_integer() else f"{number}"
        return f"{msg}: YAML reads {value!r} as a string (its exponents need a dot and a sign: 1.0e+5); write {whole}"
    return msg


def cut(text: str, limit: int = 300) -> str:
    """``text`` cut to ``limit`` characters (errors never echo a value whole: a spec can hold megabytes)."""
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text):,} characters)"


def describe_validation_error(err: ValidationError) -> str:
    """One line per problem: 'field.path: reason'."""
    lines = []
    for e in err.errors():
        path = ".".join(str(p) for p in e["loc"])
        model = TrialConfig if err.title == TrialConfig.__name__ else None
        msg = unknown_key(model, e["loc"]) if e["type"] == "extra_forbidden" and model else error_message(e)
        lines.append(f"{path}: {msg}" if path else msg)
    return "; ".join(lines)
