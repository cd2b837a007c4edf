"""``auxrl submit``: a spec's grid scheduled by Ray Tune, recorded in MLflow from the driver.

Data flows one way: spec -> TrialConfigs -> Tune trials (workers, no MLflow) -> reports ->
this driver's callback -> MLflow. Crashed trials are re-run from their last checkpoint
(``FailureConfig``); an interrupted grid resumes with Tune's restore and the same MLflow runs.

What outlives a session is plain, versioned data: Tune pickles the callbacks into ``tuner.pkl``,
so the callback pickles as a small handle (format, grid name, spec digest) that finds this
session's live recorder; and ``auxrl-grid.json`` beside Tune's files says which spec the grid
runs, where it is recorded and whether it finished. A directory of another format or spec is
refused in one line before Tune reads anything.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import ray
from ray import tune
from tqdm.auto import tqdm

from orchestrator.checkpoints import replace_missing
from orchestrator.costs import (
    GIB,
    KEEP_CHECKPOINTS,
    MEASURED_ON,
    Footprint,
    estimate_cpu_hours,
    footprint,
    gib,
    trial_seconds,
)
from orchestrator.errors import UserError, writable_dir_problem
from orchestrator.ray_runtime import init_ray
from orchestrator.spec import RESUMABLE_CHANGES, GridSpec
from orchestrator.tracking.grid import GridRecorder
from orchestrator.tracking.store import check_store, limit_http_retries, resolve_tracking_uri
from orchestrator.trainable import run_trial_on_tune
from workers.config import TrialConfig, checkpoint_interval
from workers.envs import env_info

log = logging.getLogger("auxrl")
SPILL_FILE = "tracking-outbox.jsonl"  # tracking writes the server did not take, for the next --resume
GRID_FILE = "auxrl-grid.json"  # the grid's own record in its Tune directory (GridState)
GRID_FORMAT = 1  # of GRID_FILE and of the callback handle in tuner.pkl; bump when either changes


class SubmitError(UserError):
    """A grid that cannot be submitted as asked (reported in one line, nothing started)."""


@dataclass(frozen=True)
class GridState:
    """``auxrl-grid.json``: what a later ``--resume`` must know before it lets Tune restore."""

    grid: str
    digest: str
    tracking_uri: str
    parent_run_id: str
    format: int = GRID_FORMAT
    finished: bool = False
    trials_finished: int = 0
    trials_failed: int = 0

    def write(self, experiment_path: str) -> None:
        path = Path(experiment_path) / GRID_FILE
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(asdict(self), indent=2) + "\n")

    @classmethod
    def read(cls, experiment_path: str) -> GridState | None:
        path = Path(experiment_path) / GRID_FILE
        if not path.exists():
            return None
        try:
            data = json.loads(path.read_text())
            return cls(**data) if data.get("format") == GRID_FORMAT else None
        except (ValueError, TypeError):
            return None


def _incompatible(experiment_path: str, why: str) -> SubmitError:
    return SubmitError(f"{experiment_path} {why}: resume it with the auxrl version that started it, or rename the "
                       f"grid (name:) / remove that directory to run it afresh")


class IncompatibleGrid(Exception):
    """A pickled callback handle of another format (raised while Tune unpickles tuner.pkl)."""


@dataclass
class _LiveGrid:
    recorder: GridRecorder
    total_steps: int
    progress: bool


_LIVE: dict[tuple[str, str], _LiveGrid] = {}  # (grid, digest) -> this session's recorder


class RecordingCallback(tune.Callback):
    """Sends every trial report to MLflow (via GridRecorder) and draws the live progress bar.

    Tune pickles it into tuner.pkl: it pickles as a handle (format, grid, digest) and, restored in
    a later session, drives that session's recorder (its tracking URI, its outbox).
    """

    def __init__(self, grid: str, digest: str):
        self.grid, self.digest = grid, digest
        self._steps: dict[str, int] = {}
        self._bar = None

    def __getstate__(self) -> dict:
        return {"format": GRID_FORMAT, "grid": self.grid, "digest": self.digest}

    def __setstate__(self, state: dict) -> None:
        found = state.get("format") if isinstance(state, dict) else None
        if found != GRID_FORMAT:
            raise IncompatibleGrid(f"callback state of format {found} (this auxrl reads {GRID_FORMAT})")
        self.__init__(state["grid"], state["digest"])

    @property
    def _live(self) -> _LiveGrid:
        return _LIVE[(self.grid, self.digest)]

    @property
    def recorder(self) -> GridRecorder:
        return self._live.recorder

    @property
    def total_steps(self) -> int:
        return self._live.total_steps

    @staticmethod
    def key(trial) -> str:
        return trial.config["grid"]["key"]

    def setup(self, **info: Any) -> None:
        self._bar = tqdm(total=self.total_steps, desc="grid", unit="step", disable=not self._live.progress,
                         dynamic_ncols=True, mininterval=1.0, smoothing=0.1)
        for row in self.recorder.score():  # trials finished in an earlier session
            if row["status"] == "FINISHED":
                self._steps[row["key"]] = self.recorder.trials[row["key"]].steps
        self._refresh()

    def _refresh(self, trials: list | None = None) -> None:
        if self._bar is None:
            return
        self._bar.n = min(sum(self._steps.values()), self.total_steps)
        if trials is not None:
            counts: dict[str, int] = {}
            for t in trials:
                counts[t.status] = counts.get(t.status, 0) + 1
            self._bar.set_postfix_str(
                f"done {counts.get('TERMINATED', 0)} running {counts.get('RUNNING', 0)} "
                f"pending {counts.get('PENDING', 0) + counts.get('PAUSED', 0)} failed {counts.get('ERROR', 0)}",
                refresh=False,
            )
        self._bar.refresh()

    def on_step(self, iteration: int, trials: list, **info: Any) -> None:
        self.recorder.flush()  # retries buffered writes once due (returns at once during an outage)

    def on_trial_start(self, iteration: int, trials: list, trial, **info: Any) -> None:
        # Tune restores the trial right after this call: a checkpoint its saved state names that is gone
        # (a driver SIGKILLed between Tune's snapshots) is replaced by one that exists, not failed on.
        replace_missing(trial, self.key(trial))
        if self.recorder.status(self.key(trial)) == "FAILED":  # a failed trial retried by --resume
            self.recorder.untag(self.key(trial), "failure_reason")
        self.recorder.start(self.key(trial))
        self._refresh(trials)

    def on_trial_result(self, iteration: int, trials: list, trial, result: dict, **info: Any) -> None:
        key = self.key(trial)
        if "run_params" in result:
            self.recorder.describe(key, result["run_params"], result.get("run_tags", {}))
        for note in result.get("notes", ()):  # e.g. the checkpoint it skipped as unreadable
            log.warning("trial %s: %s", key, note)
        self.recorder.log_records(key, result.get("records", []))
        if reason := result.get("diverged"):
            self.recorder.diverged(key, int(result["diverged_at"]), reason)
            log.error("trial %s failed for good: %s (not retried: it would diverge again)", key, reason)
        self._steps[key] = int(result.get("env_step", 0))
        self._refresh(trials)

    def on_trial_recover(self, iteration: int, trials: list, trial, **info: Any) -> None:
        self.recorder.tag(self.key(trial), "auxrl.retries", str(trial.run_metadata.num_failures))
        log.warning("trial %s failed (%s); retrying from its last checkpoint", self.key(trial), _error_of(trial))

    def on_trial_complete(self, iteration: int, trials: list, trial, **info: Any) -> None:
        key = self.key(trial)
        if self.recorder.status(key) != "FAILED":  # a diverged trial returns normally; it is FAILED already
            self.recorder.finish(key, "FINISHED")
        self._steps[key] = self.recorder.trials[key].steps
        self.recorder.score(only_group_of=key)  # scores the group once its baseline is complete
        self._refresh(trials)

    def on_trial_error(self, iteration: int, trials: list, trial, **info: Any) -> None:
        reason = _error_of(trial)
        self.recorder.finish(self.key(trial), "FAILED", reason)
        log.error("trial %s failed for good: %s", self.key(trial), reason)
        self._refresh(trials)

    def on_experiment_end(self, trials: list, **info: Any) -> None:
        rows = self.recorder.score()
        self.recorder.write_summary(rows)
        if self._bar is not None:
            self._refresh(trials)
            self._bar.close()


def _error_of(trial) -> str:
    """The last line of the trial's error (the exception), not the whole remote traceback."""
    try:
        text = Path(trial.error_file).read_text() if trial.error_file else ""
    except OSError:
        text = ""
    lines = [line.strip() for line in text.strip().splitlines() if line.strip()]
    return lines[-1] if lines else "unknown error (see the Tune trial logs)"


@dataclass(frozen=True)
class SubmitResult:
    finished: int
    failed: int
    interrupted: bool
    parent_run_id: str
    experiment_path: str
    undelivered: int = 0
    """Tracking writes the server never took (saved for the next --resume)."""
    diverged: int = 0
    """Of the failed: trials that diverged (a non-finite loss, action, parameter or score)."""
    already_finished: bool = False
    """--resume of a grid that had finished: nothing was run."""
    tracking_uri: str = ""


def trial_table(spec: GridSpec) -> list[dict[str, Any]]:
    rows = []
    for cfg in spec.trials():
        rows.append({"key": cfg.key, "env": cfg.env, "algo": cfg.algo, "aux": cfg.aux, "seed": cfg.seed,
                     "her": cfg.her, "steps": cfg.steps, "warmup": cfg.warmup,
                     "ofenet": f"{cfg.ofenet_layers}x{cfg.ofenet_units}" if cfg.uses_ofenet else "-",
                     "preset": cfg.preset or "none", "eval_episodes": cfg.eval_episodes, "score": cfg.score_name})
    return rows


def footprints(spec: GridSpec) -> dict[str, Footprint]:
    """Each trial's memory and checkpoint size (orchestrator.costs) from its env's dims: computed once per
    distinct cell (trials that differ only in their seed share it), so a large grid answers in seconds."""
    out: dict[str, Footprint] = {}
    cells: dict[str, Footprint] = {}
    for cfg in spec.trials():
        cell = cfg.model_copy(update={"seed": 0}).model_dump_json()
        if cell not in cells:
            info = env_info(cfg.env, cfg.make_kwargs)
            cells[cell] = footprint(cfg, info.obs_dim, info.act_dim, info.target_dim,
                                    checkpoint_interval(cfg, spec.execution.checkpoint_every))
        out[cfg.key] = cells[cell]
    return out


def memory_request(spec: GridSpec, trial: Footprint) -> int:
    """Bytes of RAM Ray reserves for a trial: resources.memory (GiB) when the spec sets it, else its peak."""
    return int(spec.resources.memory * GIB) if spec.resources.memory else trial.peak


def print_dry_run(spec: GridSpec, out=None) -> None:
    out = out or sys.stdout
    rows = trial_table(spec)
    prints = footprints(spec)
    header = (f"{'env':<20} {'algo':<4} {'aux':<5} {'seed':>4} {'her':<5} {'steps':>9} {'warm-up':>8} {'ofenet':>6} "
              f"{'preset':<8} {'eval eps':>8} {'score':<12} {'peak RAM':>9} {'per ckpt':>9}")
    print(header, file=out)
    for r in rows:
        f = prints[r["key"]]
        print(f"{r['env']:<20} {r['algo']:<4} {r['aux']:<5} {r['seed']:>4} {str(r['her']).lower():<5} {r['steps']:>9} "
              f"{r['warmup']:>8} {r['ofenet']:>6} {r['preset']:<8} {r['eval_episodes']:>8} {r['score']:<12} "
              f"{gib(f.peak):>9} {gib(f.checkpoint):>9}", file=out)
    total = sum(r["steps"] for r in rows)
    hours, notes = estimate_cpu_hours(spec.trials())
    print(f"\n{len(rows)} trials, {total:,} env steps in all, about {hours:,.1f} CPU-hours at 1 core per trial "
          f"(steps/s measured by benchmarks/throughput.py --rates on {MEASURED_ON})", file=out)
    for note in notes:
        print(f"  note: {note}", file=out)
    largest_key = max(prints, key=lambda k: prints[k].peak)
    largest = prints[largest_key]
    asked = f"resources.memory {spec.resources.memory:g} GiB per trial" if spec.resources.memory else \
        "each trial's peak"
    print(f"memory: largest trial peak {gib(largest.peak)} ({largest_key}: buffer {gib(largest.buffer)}, model "
          f"{gib(largest.model)} with Adam state, the process); Ray reserves {asked}", file=out)
    print(f"checkpoints: each writes the transitions since the last one and the model state (the largest trial "
          f"{gib(largest.checkpoint)}); storage for the grid {gib(sum(f.storage for f in prints.values()))} "
          f"({len(prints)} trials: buffer segments once, model state x {KEEP_CHECKPOINTS} kept checkpoints) under "
          f"{spec.storage_root}", file=out)


def _check_resources_fit(spec: GridSpec, requests: dict[str, int]) -> None:
    """Refuse a grid whose trials ask for more CPUs, GPUs or memory than the largest node of the Ray
    cluster has (Tune would wait for them forever), with the numbers."""
    import ray

    nodes = [n.get("Resources", {}) for n in ray.nodes() if n.get("Alive")]
    cpu, gpu = (max((n.get(name, 0) for n in nodes), default=0) for name in ("CPU", "GPU"))
    where = "the largest node of the Ray cluster offers"
    if spec.resources.cpu > cpu:
        raise SubmitError(f"resources.cpu: each trial asks {spec.resources.cpu:g} CPUs; {where} {cpu:g}")
    if spec.resources.gpu > gpu:
        raise SubmitError(f"resources.gpu: each trial asks {spec.resources.gpu:g} GPUs; {where} {gpu:g}")
    largest = max((n.get("memory", 0) for n in nodes), default=0)
    key = max(requests, key=requests.get)
    if largest and requests[key] > largest:
        field = "resources.memory: " if spec.resources.memory else ""
        raise SubmitError(f"{field}trial {key} needs {gib(requests[key])} of RAM and {where} {gib(largest)}: lower "
                          f"train.buffer_size, set resources.memory, or add a larger node")


def _check_local_resources(spec: GridSpec, requests: dict[str, int]) -> None:
    """Before a local Ray starts: a trial that asks for more CPUs, GPUs or memory than this machine has."""
    import torch

    cpus, gpus = os.cpu_count() or 1, torch.cuda.device_count()
    ram = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    key = max(requests, key=requests.get)
    if requests[key] > ram:
        field = "resources.memory: " if spec.resources.memory else ""
        raise SubmitError(f"{field}trial {key} needs {gib(requests[key])} of RAM; this machine has {gib(ram)}")
    if spec.resources.cpu > cpus:
        raise SubmitError(f"resources.cpu: each trial asks {spec.resources.cpu:g} CPUs; this machine has {cpus} "
                          "(a local Ray; --address / $RAY_ADDRESS for a cluster)")
    if spec.resources.gpu > gpus:
        raise SubmitError(f"resources.gpu: each trial asks {spec.resources.gpu:g} GPUs; this machine has {gpus} "
                          "(a local Ray; --address / $RAY_ADDRESS for a cluster)")


def _check_resumable(experiment_path: str, spec: GridSpec) -> GridState:
    """The grid's record, if Tune can restore the directory and it runs this spec; else one line. A grid
    started before resources were part of the digest resumes under the digest it was started with."""
    state = GridState.read(experiment_path)
    if state is None:
        raise _incompatible(experiment_path, f"was written by another auxrl version (no {GRID_FILE} of format "
                                             f"{GRID_FORMAT})")
    if state.digest not in (spec.digest(), spec.legacy_digest()):
        may = ", ".join(f"{part}.{name}" for part, names in RESUMABLE_CHANGES.items() for name in sorted(names))
        raise SubmitError(f"{experiment_path} holds grid {state.grid!r} of another spec (digest {state.digest}, "
                          f"this spec {spec.digest()}): only {may} may change when a grid is resumed; undo the "
                          f"change, or rename the grid (name:) / remove that directory to run this spec")
    if not state.finished and not tune.Tuner.can_restore(experiment_path):
        raise _incompatible(experiment_path, "holds no Tune state that can be restored")
    return state


def errored_trials(experiment_path: str) -> list[str]:
    """Keys of the trials Tune's saved state holds as failed (status ERROR): the ones a restore with
    ``resume_errored`` runs again."""
    try:
        trials = tune.ExperimentAnalysis(experiment_path).trials
    except Exception:  # no readable Tune state: nothing Tune would retry
        return []
    return sorted(t.config["grid"]["key"] for t in trials if t.status == "ERROR")


def submit(spec: GridSpec, spec_text: str, *, address: str | None = None, tracking_uri: str | None = None,
           resume: bool = False, max_concurrent: int | None = None, progress: bool = True,
           ray_init_kwargs: dict | None = None) -> SubmitResult:
    """Run (or, with ``resume``, finish) the spec's grid. Everything that can be checked before a
    trial starts is checked first (tracking URI and store, storage, the resumed directory, the Ray
    cluster): each failure is a SubmitError with nothing started and nothing recorded."""
    trials: dict[str, TrialConfig] = {cfg.key: cfg for cfg in spec.trials()}
    digest = spec.digest()
    storage = str(spec.storage_root)
    experiment_path = os.path.join(storage, spec.name)
    uri = resolve_tracking_uri(tracking_uri or spec.tracking.uri)
    if problem := writable_dir_problem(storage):
        raise SubmitError(f"execution.storage_path {storage}: {problem}")
    exists = os.path.exists(os.path.join(experiment_path, "tuner.pkl"))
    if resume and not exists:
        raise SubmitError(f"--resume: no interrupted grid {spec.name!r} under {storage}")
    if not resume and exists:
        raise SubmitError(f"a grid named {spec.name!r} already exists at {experiment_path}: finish it with "
                          f"--resume, or rename the grid (name:) / remove that directory")
    previous = _check_resumable(experiment_path, spec) if resume else None
    if previous is not None:
        digest = previous.digest  # the grid keeps the identity it was started with (its MLflow parent run's tag)
    if previous is not None and previous.finished:
        # What `auxrl status` advises for failed trials: --resume retries those Tune ended in error (a
        # diverged trial ended normally in Tune, FAILED in MLflow only: it would diverge again).
        retry = errored_trials(experiment_path)
        if not retry:
            return SubmitResult(finished=previous.trials_finished, failed=previous.trials_failed, interrupted=False,
                                parent_run_id=previous.parent_run_id, experiment_path=experiment_path,
                                already_finished=True, tracking_uri=previous.tracking_uri)
        if not tune.Tuner.can_restore(experiment_path):
            raise _incompatible(experiment_path, "holds no Tune state that can be restored")
        log.info("grid %s finished earlier with %d failed trials: retrying them from their last checkpoints (%s)",
                 spec.name, len(retry), ", ".join(retry))
    requests = {key: memory_request(spec, f) for key, f in footprints(spec).items()}
    if not (address or os.environ.get("RAY_ADDRESS") or ray.is_initialized()):
        _check_local_resources(spec, requests)
    limit_http_retries()
    check_store(uri)
    init_ray(address, **(ray_init_kwargs or {}))
    _check_resources_fit(spec, requests)  # before anything is recorded: a grid that cannot start leaves nothing
    recorder = GridRecorder(tracking_uri=uri, experiment=spec.name, grid_name=spec.name, digest=digest,
                            trials=trials, spill_path=os.path.join(experiment_path, SPILL_FILE))
    parent = recorder.open_parent(spec_text=spec_text, resume=resume, wait=spec.tracking.outage_wait)
    state = GridState(grid=spec.name, digest=digest, tracking_uri=uri, parent_run_id=parent)
    state.write(experiment_path)
    log.info("grid %s: %d trials, tracking %s (parent run %s), Tune storage %s", spec.name, len(trials), uri, parent,
             experiment_path)

    cpu, gpu = spec.resources.cpu, spec.resources.gpu
    # Per trial: Ray starts a trial only on a node with its memory free, so it never packs more
    # Humanoid trials on a node than fit (resources.memory overrides the estimate).
    trainable = tune.with_resources(run_trial_on_tune, lambda config: {
        "cpu": cpu, "gpu": gpu, "memory": requests[config["grid"]["key"]]})
    # Longest trials first (estimated from measured steps/s): a grid's makespan is then close to
    # total work / workers instead of ending on one long trial while the other workers idle.
    ordered = sorted(trials, key=lambda k: -trial_seconds(trials[k]))
    param_space = {"grid": tune.grid_search([
        {"key": key, "trial": trials[key].model_dump(mode="json"), "checkpoint_every": spec.execution.checkpoint_every,
         "segments_dir": str(Path(experiment_path) / "replay" / key.replace("/", "_"))}
        for key in ordered
    ])}
    _LIVE[(spec.name, digest)] = _LiveGrid(recorder, total_steps=sum(c.steps for c in trials.values()),
                                                  progress=progress)
    concurrent = spec.execution.max_concurrent if max_concurrent is None else max_concurrent
    if resume:
        try:
            tuner = tune.Tuner.restore(experiment_path, trainable=trainable, resume_errored=True,
                                       param_space=param_space)
        except Exception as err:  # IncompatibleGrid, or Tune state of another Ray version
            raise _incompatible(experiment_path, f"cannot be restored ({type(err).__name__}: "
                                                 f"{str(err).splitlines()[0][:200] if str(err) else ''})") from None
    else:
        tuner = tune.Tuner(
            trainable,
            param_space=param_space,
            # Reusing actors saves each trial a fresh worker process (imports of torch, MuJoCo, ...);
            # safe because a Trial seeds everything it uses and holds no global state.
            tune_config=tune.TuneConfig(max_concurrent_trials=concurrent or None, reuse_actors=True,
                                        trial_dirname_creator=lambda t: t.trial_id),
            run_config=tune.RunConfig(
                name=spec.name, storage_path=storage, verbose=0, callbacks=[RecordingCallback(spec.name, digest)],
                failure_config=tune.FailureConfig(max_failures=spec.execution.max_failures),
                checkpoint_config=tune.CheckpointConfig(num_to_keep=KEEP_CHECKPOINTS),
            ),
        )
    start = time.perf_counter()
    interrupted = False
    try:
        tuner.fit()
    except KeyboardInterrupt:
        interrupted = True
    finally:
        _LIVE.pop((spec.name, digest), None)
    rows = recorder.score()
    finished = sum(r["status"] == "FINISHED" for r in rows)
    failed = sum(r["status"] == "FAILED" for r in rows)
    diverged = sum(r["diverged_at"] != "" for r in rows)
    interrupted = interrupted or finished + failed < len(trials)
    if not interrupted:
        recorder.close(failed=failed)
    undelivered = 0
    if not recorder.flush(wait=0 if interrupted else spec.tracking.outage_wait):
        undelivered = recorder.spill()
        log.error("tracking server %s did not take %d writes; they are saved in %s and delivered by "
                  "`auxrl submit SPEC --resume` once it answers", uri, undelivered, recorder.spill_path)
    if not interrupted and not undelivered:
        replace(state, finished=True, trials_finished=finished, trials_failed=failed).write(experiment_path)
    log.info("grid %s: %d finished, %d failed (%d diverged) in %.0f s", spec.name, finished, failed, diverged,
             time.perf_counter() - start)
    return SubmitResult(finished=finished, failed=failed, diverged=diverged, interrupted=interrupted or undelivered > 0,
                        parent_run_id=parent, experiment_path=experiment_path, undelivered=undelivered,
                        tracking_uri=uri)
