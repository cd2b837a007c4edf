"""Grid spec files: one YAML describing env x algo x aux x seed (x her), validated with pydantic.

Every error names the field path and, where YAML knows it, the line: ``grid.aux[2] (line 7):
auxiliary task 'inv' is refused: ...``.
"""

from __future__ import annotations

import functools
import hashlib
import itertools
import json
import os
import re
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, Field, PrivateAttr, ValidationError, ValidationInfo, field_validator

from orchestrator.rules.tune_spec import TuneSpec
from orchestrator.rules.yaml_files import SpecError, locate, parse_yaml_mapping, read_yaml_text
from workers.agents import AGENTS, AgentBlocks, AgentKind, check_algo
from workers.auxiliary import check_objective, check_task, parse_objective
from workers.config import (
    MAX_SEED,
    SCORE_HELP,
    ScoreName,
    TrialConfig,
    cut,
    describe_validation_error,
    error_message,
)
from workers.envs import env_info, family_of, resolve_env_id
from workers.hyperparams import HERConfig, OFENetConfig
from workers.plugins import PLUGINS_HELP, PluginError, load_plugins
from workers.presets import PRESET_HELP, PresetName
from workers.records import FAILURE_TAG, FALLBACK_TAG, SCORE_TAG
from workers.strict import StrictModel, unknown_key

MAX_TRIALS = 10_000  # per grid: the paper's full grid is 200; a larger one is several specs (and several grids)
NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,99}")  # one safe path component: it names directories


def storage_root(storage_path: str | None) -> Path:
    """Tune's storage (the Optuna journal's too): execution.storage_path, else $AUXRL_STORAGE_PATH (the cluster's
    shared volume, docker-compose.yml), else ./ray_results."""
    return Path(storage_path or os.environ.get("AUXRL_STORAGE_PATH") or "ray_results").expanduser().resolve()


def directory_name(name: str) -> str:
    """A name from elsewhere (an MLflow experiment: ``/Shared/x``, ``../x``) as one path component that stays
    inside the folder it is joined to: characters outside NAME's become ``_``, and it never starts with a dot."""
    safe = re.sub(r"[^A-Za-z0-9._-]+", "_", name).lstrip(".") or "_"
    return safe[:100]


# What may change when a grid is resumed: how many trials run at once, how often a crash is retried, how long
# the driver waits for a tracking server. Everything else changes what a trial computes or where it runs.
RESUMABLE_CHANGES = {"execution": {"max_concurrent", "max_failures"}, "tracking": {"outage_wait"}}


class _Strict(StrictModel):
    """A spec block: workers.strict's rule (no unknown key, finite numbers, no booleans as numbers)."""


class TrackingSpec(_Strict):
    uri: str | None = Field(None, description="MLflow tracking URI (default: $MLFLOW_TRACKING_URI, else ./mlflow.db)")
    outage_wait: float = Field(300.0, ge=0, description="seconds the driver waits, once the grid is done, for a "
                               "tracking server that does not answer before saving the undelivered writes for "
                               "--resume (during the grid it buffers and retries without limit)")


class GridAxes(_Strict):
    env: list[str] = Field(min_length=1, description="gymnasium ids (paper ids accepted)")
    algo: list[str] = Field(min_length=1, description="registered agents (built in: the paper's two)")
    aux: list[str] = Field(min_length=1, description="none (the baseline), registered tasks or combinations of them")
    seed: list[int] = Field(min_length=1, description="random seeds")
    her: list[bool] = Field([False], min_length=1, description="hindsight experience replay on/off")

    @field_validator("env", "algo", "aux")
    @classmethod
    def _known(cls, values: list[str], info: ValidationInfo) -> list[str]:
        # The same checks TrialConfig makes, here so that the error names the spec's line.
        check = {"env": resolve_env_id, "algo": check_algo, "aux": check_task}[info.field_name]
        for value in values:
            check(value)
        if info.field_name == "aux":  # one spelling per task combination: rwp+fsp and fsp+rwp are one cell
            values = [check_task(value) for value in values]
        return _unique(values, info.field_name)

    @field_validator("seed")
    @classmethod
    def _seeds(cls, seeds: list[int]) -> list[int]:
        if any(not 0 <= s <= MAX_SEED for s in seeds):
            raise ValueError(f"seeds must be between 0 and 2^32 - 1 ({MAX_SEED})")
        return _unique(seeds, "seed")

    @property
    def size(self) -> int:
        return len(self.env) * len(self.algo) * len(self.aux) * len(self.seed) * len(self.her)


def _unique(values: list, axis: str) -> list:
    dupes = sorted({str(v) for v in values if values.count(v) > 1})
    if dupes:
        raise ValueError(f"{axis} lists {', '.join(dupes)} more than once")
    return values


class TrainSpec(_Strict):
    steps: int | None = Field(None, gt=0, description="total env steps per trial, warm-up included")
    eval_every: int | None = Field(None, gt=0, description="env steps between evaluations")
    eval_episodes: int | None = Field(None, gt=0, description="episodes per evaluation")
    warmup_steps: int | None = Field(None, ge=0, description="random-policy steps (default per env)")
    pretrain_steps: int | None = Field(None, ge=0, description="OFENet pre-training updates (default: warm-up)")
    batch_size: int | None = Field(None, gt=0, description="batch of OFENet and agent updates")
    log_every: int | None = Field(None, gt=0, description="env steps between train/aux metric reports")
    buffer_size: int | None = Field(None, gt=0, description="replay capacity in transitions (default 1,000,000)")

    def values(self) -> dict[str, Any]:
        return self.model_dump(exclude_none=True)


@functools.cache
def agent_spec_block(config: type[BaseModel]) -> type[BaseModel]:
    """An agent's block in a spec: its hyperparameters, and train fields that hold for its trials only
    (``sac: {eval_episodes: 100}``)."""
    name = config.__name__.removesuffix("Config") + "Spec"
    return type(name, (config, TrainSpec), {"__doc__": agent_spec_block.__doc__, "__module__": __name__})


class _SpecBlocks(AgentBlocks):
    """A spec block holding one block per registered agent: its config plus the train fields (agent_spec_block)."""

    @classmethod
    def block_model(cls, kind: AgentKind) -> type[BaseModel]:
        return agent_spec_block(kind.config)


class Override(_SpecBlocks):
    preset: PresetName | None = Field(None, description="this env's preset (default: the spec's)")
    score: ScoreName | None = Field(None, description="this env's score (default: the spec's)")
    env_kwargs: dict[str, Any] | None = Field(None, description="keyword arguments of gymnasium.make (default: the "
                                              "paper's observation, e.g. Humanoid without contact forces)")
    train: TrainSpec = Field(default_factory=TrainSpec)
    ofenet: OFENetConfig = Field(default_factory=OFENetConfig)


class ResourcesSpec(_Strict):
    cpu: float = Field(1.0, gt=0, description="CPUs per trial (also its torch threads, at least 1)")
    gpu: float = Field(0.0, ge=0, description="GPUs per trial; fractional values share a GPU")
    memory: float | None = Field(None, gt=0, description="GiB of RAM Ray reserves per trial (default: each trial's "
                                 "estimated peak: process, replay buffer, model and the checkpoint's copy of both)")


class ExecutionSpec(_Strict):
    max_concurrent: int = Field(0, ge=0, description="trials at once (0: as many as resources allow)")
    max_failures: int = Field(2, ge=0, description="retries of a crashed trial from its last checkpoint")
    checkpoint_every: int | None = Field(None, gt=0, description="env steps between trial checkpoints "
                                         "(taken at evaluations; default: every evaluation)")
    storage_path: str | None = Field(None, description="Tune's storage: a directory, the same on every node of a "
                                     "cluster (NFS, or an S3 bucket mounted as a filesystem)")

    @field_validator("storage_path")
    @classmethod
    def _a_directory(cls, value: str | None) -> str | None:
        if value is not None and "://" in value:
            raise ValueError(f"{value!r}: storage_path must be a directory (the resume check and the Optuna journal "
                             "read it as one); mount the bucket or share (NFS, mountpoint-s3, s3fs) at the same path "
                             "on every node and give that path")
        return value


TAG_KEY = re.compile(r"[A-Za-z0-9_.\-/ ]{1,250}")  # what MLflow takes as a tag key
RESERVED_TAG_PREFIXES = ("mlflow.", "auxrl.")  # MLflow's own and auxrl's: a user's tag never overwrites them
# The tags auxrl's readers group and score runs by (orchestrator.tracking.store.trial_tags and the trial's own).
RESERVED_TAGS = frozenset({"env", "algo", "aux", "seed", "her", "env_resolved", "preset", SCORE_TAG, FAILURE_TAG,
                           FALLBACK_TAG, "study", "trial", "stopped_by", "reproduced_from"})
DESCRIPTIVE = {"description": True, "tags": True}  # what the runs say, not what they compute: not in the digest


def check_tags(tags: dict[str, str], where: str = "tags") -> dict[str, str]:
    """User tags for the runs: keys MLflow takes and that none of MLflow's or auxrl's own tags use."""
    for key, value in tags.items():
        if not TAG_KEY.fullmatch(key):
            raise ValueError(f"{where}: {cut(key, 60)!r} is not a tag key (1 to 250 letters, digits, '_', '-', '.', "
                             "'/', ' ')")
        if key.startswith(RESERVED_TAG_PREFIXES) or key in RESERVED_TAGS:
            raise ValueError(f"{where}: {key!r} is a tag auxrl or MLflow sets itself; choose another key")
        if len(value) > 5000:
            raise ValueError(f"{where}: the value of {key!r} is {len(value):,} characters (at most 5,000)")
    return tags


class GridSpec(_SpecBlocks):
    BLOCKS_AFTER = "ofenet"
    name: str = Field(min_length=1, description="MLflow experiment name and Tune run name")
    description: str | None = Field(None, max_length=5000, description="what the grid is for: the description of "
                                    "its MLflow experiment and parent run (not part of the spec's digest)")
    tags: dict[str, str] = Field(default_factory=dict, description="tags set on the grid's parent and trial runs "
                                 "(not part of the spec's digest; `auxrl submit --tag KEY=VALUE` adds more)")
    preset: PresetName | None = Field(None, description=PRESET_HELP)
    score: ScoreName | None = Field(None, description=SCORE_HELP)
    plugins: list[str] = Field(default_factory=list, description=PLUGINS_HELP + " (`--plugin MODULE` adds more)")
    tracking: TrackingSpec = Field(default_factory=TrackingSpec)
    grid: list[GridAxes] = Field(description="the axes (or a list of axis blocks: their union)")
    her_config: HERConfig = Field(default_factory=HERConfig, description="HER relabelling and agent settings")
    train: TrainSpec = Field(default_factory=TrainSpec)
    ofenet: OFENetConfig = Field(default_factory=OFENetConfig, description="default: the env's Table 1 defaults")
    # and, beside these fields, one block per registered agent (``td3:``): its hyperparameters and train fields
    # of its trials (workers.agents.AgentBlocks)
    overrides: dict[str, Override] = Field(default_factory=dict, description="per env id: preset, score, env_kwargs, "
                                           "train/ofenet/agent-block fields")
    resources: ResourcesSpec = Field(default_factory=ResourcesSpec)
    execution: ExecutionSpec = Field(default_factory=ExecutionSpec)
    tune: TuneSpec | None = Field(None, description="search space for `auxrl tune`")
    _trials: list[TrialConfig] | None = PrivateAttr(None)

    @field_validator("name")
    @classmethod
    def _name(cls, name: str) -> str:
        if not NAME.fullmatch(name):
            raise ValueError(f"{cut(name, 60)!r}: a name is 1 to 100 letters, digits, '-', '_' and '.', starting "
                             "with a letter or digit (it names a directory: Tune's and the replay segments')")
        return name

    @field_validator("tags")
    @classmethod
    def _tags(cls, tags: dict[str, str]) -> dict[str, str]:
        return check_tags(tags)

    @field_validator("grid", mode="before")
    @classmethod
    def _one_block_or_many(cls, grid: Any) -> Any:
        return [grid] if isinstance(grid, dict) else grid

    @classmethod
    def prepare(cls, data: dict[str, Any]) -> dict[str, Any]:
        """The spec's plugins imported before its axes are read (their tasks and agents are then valid)."""
        plugins = data.get("plugins")
        if isinstance(plugins, list) and all(isinstance(p, str) for p in plugins):
            load_plugins(plugins)
        return data

    storage_root = property(lambda self: storage_root(self.execution.storage_path), doc="Tune's storage of the grid")

    @property
    def blocks(self) -> list[GridAxes]:
        return self.grid

    @property
    def envs(self) -> list[str]:
        return list(dict.fromkeys(env for block in self.blocks for env in block.env))

    def after_blocks(self) -> None:
        self._complete()

    def _complete(self) -> None:
        if not self.blocks:
            raise ValueError("grid: needs at least one block of axes")
        if (size := sum(block.size for block in self.blocks)) > MAX_TRIALS:
            raise ValueError(f"grid: {size:,} trials; at most {MAX_TRIALS:,} in one grid: split it into several specs")
        for env in self.overrides:
            if env not in self.envs:
                raise ValueError(f"overrides.{env}: {env!r} is not in grid.env")
        for env, algo in dict.fromkeys((e, a) for block in self.blocks for e in block.env for a in block.algo):
            if self.train_values(env, algo).get("steps") is None:
                raise ValueError(f"train.steps: missing for {env} {algo} (set train.steps, {algo}.steps or "
                                 f"overrides.{env}.train.steps)")

    def train_values(self, env: str, algo: str | None = None) -> dict[str, Any]:
        """Train fields of env's (and algo's) trials: spec, spec's algo block, env override, its algo block."""
        override = self.overrides.get(env) or Override()
        layers = [self.train, override.train] if algo is None else \
            [self.train, self.block(algo), override.train, override.block(algo)]
        return {k: v for layer in layers if layer is not None for k, v in _train_fields(layer).items()}

    def trials(self) -> list[TrialConfig]:
        """The grid in a stable order: block, env, algo, her, aux, seed (expanded once: the spec is frozen,
        and a 10,000-trial grid takes seconds to validate)."""
        if self._trials is None:
            self._trials = self._expand()
        return list(self._trials)

    def _expand(self) -> list[TrialConfig]:
        out = []
        points = (point for axes in self.blocks  # a trial's point on the axes: a cell and a seed
                  for point in itertools.product(axes.env, axes.algo, axes.her, axes.aux, axes.seed))
        for env, algo, her, aux, seed in points:
            override = self.overrides.get(env) or Override()
            blocks = [algo, *(name for name in (*self.given_blocks(), *override.given_blocks()) if name != algo)]
            merged = {"ofenet": {**_agent_fields(self.ofenet), **_agent_fields(override.ofenet)},
                      **{name: {**_agent_fields(self.block(name), name), **_agent_fields(override.block(name), name)}
                         for name in dict.fromkeys(blocks)}}
            chosen = {"preset": override.preset or self.preset, "score": override.score or self.score,
                      "env_kwargs": override.env_kwargs}
            try:
                out.append(TrialConfig(
                    env=env, algo=algo, aux=aux, seed=seed, her=her, **self.train_values(env, algo), **merged,
                    **{k: v for k, v in chosen.items() if v is not None}, her_config=self.her_config,
                    threads=max(1, int(self.resources.cpu)), device="auto" if self.resources.gpu > 0 else "cpu",
                    plugins=tuple(self.plugins),
                ))
            except ValidationError as err:
                raise SpecError(f"trial {env}/{algo}/{aux}/seed{seed}/her{int(her)}: "
                                f"{cut(describe_validation_error(err))}") from None
        return out

    def warnings(self) -> list[str]:
        """What defaults make odd about the grid's trials, once per (env, algo, message)."""
        return list(dict.fromkeys(f"{t.env} {t.algo}: {w}" for t in self.trials() for w in t.warnings))

    def digest(self) -> str:
        """Identifies the grid: what its trials compute and how they are scheduled (resources, checkpoints,
        storage, the tracking store); only RESUMABLE_CHANGES may differ when it is resumed."""
        return _sha(self._without_added_defaults(self.model_dump(mode="json",
                                                                  exclude={**RESUMABLE_CHANGES, **DESCRIPTIVE})))

    def legacy_digest(self) -> str:
        """The digest of auxrl before resources were part of it (grids started then still resume)."""
        return _sha(self._without_added_defaults(self.model_dump(
            mode="json", exclude={"resources": True, "execution": True, "tracking": True, **DESCRIPTIVE})))

    def _without_added_defaults(self, data: dict[str, Any]) -> dict[str, Any]:
        """The spec's data without the fields added since grids became resumable (OFENET_ADDED_FIELDS, an agent
        registration's ``added_fields``) where they hold their default, so that a grid started before them keeps
        its digest: its trials computed what the default computes. ``ofenet.predict_goals`` changed FetchSlide's
        target (25 -> 31 dims), so it is left in, and such a grid refused, where the grid has a goal env."""
        keep = {"predict_goals"} if any(_goal_env_family(env) for env in self.envs) else set()
        if not data.get("plugins"):  # added with plugins (issue 36): a grid without any keeps its digest
            data.pop("plugins", None)
        blocks = [data, *(data.get("overrides") or {}).values()]
        added = {"ofenet": (OFENetConfig, OFENET_ADDED_FIELDS),
                 **{name: (kind.config, kind.added_fields) for name, kind in AGENTS.items() if kind.added_fields}}
        for block in blocks:
            for part, (model, fields) in added.items():
                values = block.get(part) or {}
                for name in fields:
                    if name not in keep and name in values and values[name] == model.model_fields[name].default:
                        del values[name]
        return data


# OFENet fields added after grids became resumable (issue 24): a spec's digest leaves them out at their default
# (GridSpec._without_added_defaults); an agent's are in its registration (``added_fields``).
OFENET_ADDED_FIELDS = ("batch", "predict_goals")


def _goal_env_family(env: str) -> bool:
    """Whether ``env`` is (or may be) a goal env, without building it: gymnasium-robotics' envs; an id
    that does not resolve counts as one (the safe answer: its grid's digest keeps predict_goals)."""
    try:
        return family_of(resolve_env_id(env)).startswith("robotics")
    except Exception:
        return True


def _sha(data: Any) -> str:
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:12]


def _agent_fields(model: BaseModel, agent: str | None = None) -> dict[str, Any]:
    """The OFENet fields (``agent`` None) or agent fields a spec block sets (an agent block's train fields
    left out)."""
    own = set(OFENetConfig.model_fields if agent is None else AGENTS[agent].config.model_fields)
    return {k: v for k, v in model.model_dump(exclude_unset=True).items() if k in own}


def _train_fields(model: BaseModel) -> dict[str, Any]:
    """The train fields a train block or an agent block sets."""
    return {k: v for k, v in model.model_dump(exclude_unset=True).items() if k in TrainSpec.model_fields
            and v is not None}


def _format_errors(err: ValidationError, root: yaml.Node | None) -> str:
    lines = []
    for e in err.errors():
        # pydantic names the member of a union (list | Range) in the location; keep the member the
        # value was meant for (drop "should be a list" when a mapping was given) and hide the tag.
        tags = [p for p in e["loc"] if isinstance(p, str) and ("[" in p or p == "Range")]
        if tags and e["type"] in ("list_type", "model_type", "dict_type", "model_attributes_type"):
            continue
        path, line = locate(root, tuple(p for p in e["loc"] if p not in tags))
        where = f"{path or 'spec'}" + (f" (line {line})" if line else "")
        msg = unknown_key(GridSpec, e["loc"]) if e["type"] == "extra_forbidden" else error_message(e)
        lines.append(cut(f"{where}: {msg}"))
    return "\n".join(lines)


def check_envs_build(spec: GridSpec) -> None:
    """Build each environment once, so that a registered but unusable id (e.g. a mujoco-py
    ``-v3``) fails at submission, not in every trial."""
    her_envs = {env for block in spec.blocks if True in block.her for env in block.env}
    trials = spec.trials()
    for env_id in spec.envs:
        kwargs = next(t.make_kwargs for t in trials if t.env == env_id)
        try:
            info = env_info(env_id, kwargs)
        except Exception as err:
            raise SpecError(f"grid.env: cannot build {env_id!r}: {err}") from None
        scores = {t.score_name for t in trials if t.env == env_id} - {"return"}
        if scores and not info.goal_env:
            raise SpecError(f"score: {env_id} reports no success, so it cannot be scored by "
                            f"{', '.join(sorted(scores))}; use score: return (or set it per env in overrides)")
        if env_id in her_envs and not info.goal_env:
            raise SpecError(f"grid.her: {env_id} has no goals; HER needs a goal env (dict observation with "
                            "achieved_goal/desired_goal, e.g. FetchSlideDense-v4)")
        probes = {(t.aux, t.ofenet.predict_goals, t.batch): t for t in trials if t.env == env_id and t.uses_ofenet}
        for cfg in probes.values():
            try:
                check_objective(parse_objective(cfg.aux), info.obs_dim, info.act_dim, cfg.target_dim(info),
                                batch_size=cfg.batch)
            except ValueError as err:
                raise SpecError(f"grid.aux: {cfg.aux} on {env_id}: {err}") from None


def load_spec(path: str | Path, *, check_envs: bool = True, plugins: list[str] | tuple[str, ...] = ()) -> GridSpec:
    """The spec in file ``path``, validated (and its environments built, unless check_envs=False), with
    ``plugins`` (``--plugin``) added to its own."""
    return parse_spec(read_yaml_text(path), path, check_envs=check_envs, plugins=plugins)


def parse_spec(text: str, path: str | Path = "<spec>", *, check_envs: bool = True,
               plugins: list[str] | tuple[str, ...] = ()) -> GridSpec:
    """The spec in ``text`` (errors are reported against ``path``)."""
    root, data = parse_yaml_mapping(text, path)
    if plugins:
        own = data.get("plugins") if isinstance(data.get("plugins"), list) else []
        data["plugins"] = list(dict.fromkeys([*own, *plugins]))
    try:
        load_plugins([p for p in data.get("plugins") or [] if isinstance(p, str)]
                     if isinstance(data.get("plugins"), list) else [])
    except PluginError as err:
        raise SpecError(f"{path}: plugins: {err}") from None
    try:
        spec = GridSpec.model_validate(data)
    except ValidationError as err:
        raise SpecError(f"{path}: invalid spec\n{_format_errors(err, root)}") from None
    try:
        trials = spec.trials()
    except SpecError as err:
        raise SpecError(f"{path}: {err}") from None
    keys = [t.key for t in trials]
    if len(set(keys)) != len(keys):
        twice = sorted({k for k in keys if keys.count(k) > 1})
        raise SpecError(f"{path}: grid: the blocks repeat trials: {', '.join(twice[:5])}")
    if check_envs:
        check_envs_build(spec)
    return spec
