"""The record protocol between a trial and everything that reads its record, on the bottom floor: every tag, run
kind, run status, metric name and machine param auxrl writes to MLflow and reads back, and a trial's cell as the
tags its run carries, written and read back here and nowhere else.

Said once, here, and imported by the trial that writes (``workers.trial``, ``workers.evaluation``,
``workers.ofenet``), by every writer above it (``tracking.grid``, ``recorders``, ``store``, ``counting``,
``views``) and by every reader (``readback``, the dashboards, the scorer); MLflow's own
``mlflow.utils.mlflow_tags`` is the model. The values are a contract with the runs already in a store, with
MLflow's UI and with a user's own searches: a value here never changes (a new name may be added). The module
imports nothing of auxrl's, so any floor may import it.

A run's cell is five tags, ``env``, ``algo``, ``aux``, ``seed`` (a whole number) and ``her`` (``"true"`` or
``"false"``; a run recorded before HER was a field has none and is not HER). What a store holds may have been
written by another version, another tool or a hand in MLflow's UI, so reading a cell back checks every tag and
says which one does not parse (``TagError``); the reader then leaves that run out with that line and goes on.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import NamedTuple

# --- metric names (a trial's writers: workers.evaluation, workers.ofenet, workers.trial) ---------------------
EVAL_PREFIX = "eval/"  # the evaluation metrics: a trial's curve
RETURN_METRIC = "eval/return"  # an evaluation's mean return: the curve every run is scored by unless its env has goals
SUCCESS_RATE_METRIC = "eval/success_rate"  # goal envs: the fraction of episodes at the goal at their last step
SUCCESS_ANY_METRIC = "eval/success_any"  # goal envs: the fraction of episodes at the goal at any step
EPISODE_LENGTH_METRIC = "eval/episode_length"
AUX_LOSS = "aux/loss"  # OFENet's auxiliary loss (per part: aux/loss/<task>)
AUX_TARGET_VAR = "aux/target_var"  # the variance of its target (what a loss of the mean target would be)
RATE = "time/steps_per_sec"  # training env steps per second, logged from the end of the warm-up


class Status:
    """A run's status, as MLflow spells it (``mlflow.entities.RunStatus``), and auxrl's own PENDING: a trial of a
    grid whose run does not exist yet."""

    RUNNING = "RUNNING"
    SCHEDULED = "SCHEDULED"
    FINISHED = "FINISHED"
    FAILED = "FAILED"
    KILLED = "KILLED"
    PENDING = "PENDING"


ACTIVE = (Status.RUNNING, Status.SCHEDULED)  # a run still going
ENDED = (Status.FINISHED, Status.FAILED, Status.KILLED)
UNSUCCESSFUL = (Status.FAILED, Status.KILLED)  # an ended run that is no result (auxrl status: "failed", "stopped")


class Kind:
    """The values of ``KIND_TAG``: what an auxrl run is."""

    TRIAL = "trial"  # a trial's run: a grid's child run, or ``auxrl run``'s
    GRID = "grid"  # a grid's parent run (``auxrl submit``)
    STUDY = "study"  # an Optuna study's parent run (``auxrl tune``)
    TUNING_TRIAL = "tuning-trial"  # an Optuna trial's run, under its study


# auxrl's tags (their values are text, as MLflow's are)
KIND_TAG = "auxrl.kind"  # Kind
TRIAL_KEY_TAG = "auxrl.trial_key"  # a grid trial's deterministic key (workers.config.TrialConfig.key)
GRID_TAG = "auxrl.grid"  # the grid's name, on its parent and its trial runs
SPEC_DIGEST_TAG = "auxrl.spec_digest"  # the grid spec's digest, on its parent: which runs are one grid
TRIALS_TAG = "auxrl.trials"  # on a grid's parent: how many trials its spec makes (a shard's parent: that shard's)
SHARD_TAG = "auxrl.shard"  # "K/N" on a shard's parent and its trial runs (orchestrator.rules.shards): one part
PARTITION_TAG = "auxrl.partition"  # on a shard's grid run: orchestrator.rules.shards.fingerprint of the N-part split
IMPORTED_FROM_TAG = "auxrl.imported_from"  # an imported run: the run id it was exported as (orchestrator.portable)
REUSED_FROM_TAG = "auxrl.reused_from"  # a baseline trial taken from another grid's run (tracking.reuse): its id
REUSED_FROM_GRID_TAG = "auxrl.reused_from_grid"  # ... and that grid's name (on the trial run and the grid's parent)
FAILED_TRIALS_TAG = "auxrl.failed_trials"  # on a finished grid's parent: how many of its trials failed
RETRIES_TAG = "auxrl.retries"  # a trial Tune retried from its checkpoint: how many times
SCORED_TAG = "auxrl.scored"  # "true" once the driver logged the run's se80 / norm_max_return
SCORE_METRIC_TAG = "auxrl.score_metric"  # the metric those scores were read from
SE80_NOTE_TAG = "se80_note"  # on a scored run whose SE80 is 0: why (orchestrator.rules.scoring.SE80_AT_START)
COUNTED_TAG = "auxrl.counted"  # "true" on the run of its trial that counts, "false" on the others (tracking.counting)
STUDY_TAG = "auxrl.study"  # an Optuna study's name, on its parent run
RESUMED_WITH_TAG = "auxrl.resumed_with"  # ``auxrl run --resume``: the params this session changed
PLUGINS_TAG = "auxrl.plugins"  # a trial's plugins, ``module version`` each (workers.plugins.Plugin.label)
# The git commit the runs were submitted from (``git rev-parse HEAD`` of auxrl's checkout; absent outside one),
# and "true" in the second when tracked files differed from it.
COMMIT_TAG, DIRTY_TAG = "auxrl.commit", "auxrl.commit_dirty"
# A diverged trial's run: FAILED, its FAILURE_TAG the human message ("diverged at step N: <quantity> is nan"), and
# the same said as data: the step, the quantity that went non-finite (a metric such as train/critic_loss, "action",
# "a parameter of actor") and its value (nan, inf or -inf). Runs recorded before the last two have the step only.
DIVERGED_TAG = "auxrl.diverged_at"
DIVERGED_QUANTITY_TAG = "auxrl.diverged_quantity"
DIVERGED_VALUE_TAG = "auxrl.diverged_value"
FAILURE_TAG = "failure_reason"  # why a run ended FAILED or KILLED, in a line (how to resume, for KILLED)
FALLBACK_TAG = "precision_fallback"  # workers.trial.Trial.run_tags: why precision auto trained in fp32
SCORE_TAG = "score"  # the score a trial is scored by (workers.config.SCORES' keys)
# MLflow's own tags that auxrl writes
PARENT_TAG = "mlflow.parentRunId"
NOTE_TAG = "mlflow.note.content"  # a run's (and an experiment's) description in MLflow's UI
RUN_COLOR_TAG = "mlflow.runColor"  # MLflow's UI draws a run in this colour (its colour picker writes it)

MAX_TAG_VALUE = 5000  # characters auxrl keeps of a long tag value (MLflow refuses longer ones on some stores)


def failure_tag(reason: str) -> list[str]:
    """A failure's reason as the ``[name, value]`` tag a write carries."""
    return [FAILURE_TAG, reason[:MAX_TAG_VALUE]]


def tag_filter(tags: Mapping[str, str]) -> str:
    """An MLflow search filter for the runs that hold every one of ``tags`` (name -> value)."""
    return " and ".join(f"tags.`{name}` = '{value}'" for name, value in tags.items())


def kind_filter(kind: str) -> str:
    """The search filter for auxrl runs of ``kind`` (Kind)."""
    return tag_filter({KIND_TAG: kind})


def is_kind(run, kind: str) -> bool:
    """Whether an MLflow run is an auxrl run of ``kind`` (Kind)."""
    return run.data.tags.get(KIND_TAG) == kind


def diverged_step(tags: Mapping[str, str]) -> int | None:
    """The env step a run's tags say it diverged at (DIVERGED_TAG); None where it did not."""
    value = tags.get(DIVERGED_TAG, "")
    return int(value) if value.isdigit() else None


@dataclass(frozen=True)
class Divergence:
    """Why a trial diverged, as the trial said it (workers.guards.Diverged) and as its run records it: the step,
    the non-finite quantity and its value as tags, the human message as the run's failure reason."""

    step: int
    reason: str
    """The human message: "diverged at step N: <quantity> is <value>"."""
    quantity: str | None = None
    """What went non-finite: a metric (train/critic_loss, aux/loss, eval/return), "action", "a parameter of ..."."""
    value: str | None = None
    """nan, inf or -inf."""

    @classmethod
    def of(cls, err) -> Divergence:
        """From a ``workers.guards.Diverged``: its step, message, quantity and value."""
        return cls(step=int(err.step), reason=str(err), quantity=err.what, value=str(err.value))

    def tags(self) -> list[list[str]]:
        """The tags that say it as data (the reason is the run's FAILURE_TAG, written as it ends)."""
        out = [[DIVERGED_TAG, str(self.step)]]
        if self.quantity is not None:
            out += [[DIVERGED_QUANTITY_TAG, self.quantity[:MAX_TAG_VALUE]], [DIVERGED_VALUE_TAG, str(self.value)]]
        return out

    @classmethod
    def from_tags(cls, tags: Mapping[str, str]) -> Divergence | None:
        """The divergence a run's tags record; None for a run not recorded as diverged."""
        step = diverged_step(tags)
        if step is None:
            return None
        return cls(step=step, reason=tags.get(FAILURE_TAG, ""), quantity=tags.get(DIVERGED_QUANTITY_TAG),
                   value=tags.get(DIVERGED_VALUE_TAG))

    @property
    def what(self) -> str | None:
        """"<quantity> is <value>"; None for a run recorded before the quantity was."""
        return None if self.quantity is None else f"{self.quantity} is {self.value}"


class MachineParams(NamedTuple):
    """Where and how a trial computed, as params of its run: made once by the trial (workers.trial.Trial's
    ``run_params``: workers.device.hardware and the precision it chose), read back by ``readback`` into the
    report's "Machine and code" table and its ``curves.csv``. None: not recorded (a run made before the param,
    ``gpu_model`` on a CPU)."""

    cpu_model: str | None = None
    cpu_isa: str | None = None
    """amx_bf16, avx512_bf16 or none."""
    precision_used: str | None = None
    """bf16 or fp32."""
    gpu_model: str | None = None

    @classmethod
    def from_params(cls, params: Mapping[str, str]) -> MachineParams:
        return cls(**{name: params.get(name) for name in cls._fields})

    def to_params(self) -> dict[str, str]:
        return {name: value for name, value in self._asdict().items() if value is not None}


MACHINE_PARAMS = MachineParams._fields
MACHINE_TAGS = (COMMIT_TAG, DIRTY_TAG, FALLBACK_TAG)  # beside them: the code that submitted it, why fp32

CELL_TAGS = ("env", "algo", "aux", "seed", "her")
"""The tags that name a run's trial (its cell and seed)."""
REQUIRED_TAGS = CELL_TAGS[:4]
"""The tags a trial run must have (``her`` may be missing: an older run, not HER)."""


class TagError(ValueError):
    """A run's tag that does not parse; the message names the tag, its value and what it should be."""


def her_text(her: bool) -> str:
    """``her`` as its tag (and every table and CSV) spells it."""
    return "true" if her else "false"


def her_of(text: str | None) -> bool:
    """A ``her`` tag read back (missing: False); anything but true/false is a TagError."""
    if text is None or text == "false":
        return False
    if text == "true":
        return True
    raise TagError(f"tag her {str(text)[:40]!r} is not true or false")


def seed_of(text: str | None) -> int:
    """A ``seed`` tag read back: a whole number >= 0, else a TagError."""
    value = str(text).strip()
    if not value.isascii() or not value.isdigit():
        raise TagError(f"tag seed {str(text)[:40]!r} is not a whole number")
    return int(value)


class CellKey(NamedTuple):
    """A grid's cell: the trials that differ only in their seed (SE80's unit is (env, algo, her); a cell adds
    the task). The one key readback, analysis, status and tuning group by."""

    env: str
    algo: str
    her: bool
    aux: str

    def tags(self, seed: int | str) -> dict[str, str]:
        """The run's tags for this cell's trial of ``seed`` (a tuning trial's seeds: ``"0,1"``)."""
        return {"env": self.env, "algo": self.algo, "aux": self.aux, "seed": str(seed), "her": her_text(self.her)}

    @classmethod
    def from_tags(cls, tags: Mapping[str, str]) -> tuple[CellKey, int]:
        """The (cell, seed) a trial run's tags name; a TagError where one is missing or does not parse."""
        missing = [name for name in REQUIRED_TAGS if not tags.get(name)]
        if missing:
            raise TagError(f"tag {missing[0]} is missing")
        return cls(tags["env"], tags["algo"], her_of(tags.get("her")), tags["aux"]), seed_of(tags["seed"])

    @classmethod
    def group_filter(cls, env: str, algo: str, her: bool) -> dict[str, str]:
        """The tags every run of an (env, algo, her) group carries."""
        return {"env": env, "algo": algo, "her": her_text(her)}


def cell_problem(tags: Mapping[str, str]) -> str | None:
    """Why a trial run's tags name no trial (its TagError's line), or None where they do."""
    try:
        CellKey.from_tags(tags)
    except TagError as err:
        return str(err)
    return None
