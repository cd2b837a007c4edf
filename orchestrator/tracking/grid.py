"""``GridRecorder``: a grid's runs in MLflow, written from the driver through an outbox (one parent run, a
child run per trial), scored with the one scorer and summarised in the parent's ``summary.csv`` (grid_summary)."""

from __future__ import annotations

import os
import time
from collections.abc import Iterable, Mapping
from dataclasses import replace

from orchestrator.rules.run_flags import SOURCE_LINE, SOURCE_RUN, run_config_yaml
from orchestrator.rules.scoring import RunData, ScoringGroup, group_of, score_runs
from orchestrator.tracking.counting import Marker, TrialCounts, recount_experiment
from orchestrator.tracking.grid_summary import SUMMARY_FILE, SummaryRow, score_batch, summary_csv, summary_row
from orchestrator.tracking.outbox import Write, made_before, metric, send_write
from orchestrator.tracking.recorder_base import OutboxRecorder
from orchestrator.tracking.reuse import Reuse, copy_taken
from orchestrator.tracking.store import (
    CONFIG_FILE,
    CURVE_FILE,
    MAX_BATCH,
    code_commit,
    curve_csv,
    flatten,
    log_params,
    store_error,
    trial_tags,
)
from orchestrator.tracking.trial_state import TrialState
from orchestrator.tracking.uri import TrackingError
from orchestrator.tracking.views import TaskView, write_task_views
from workers.config import TrialConfig
from workers.records import (
    ACTIVE,
    COUNTED_TAG,
    EVAL_PREFIX,
    FAILED_TRIALS_TAG,
    FAILURE_TAG,
    GRID_TAG,
    KIND_TAG,
    NOTE_TAG,
    PARENT_TAG,
    PARTITION_TAG,
    REUSED_FROM_GRID_TAG,
    SHARD_TAG,
    SPEC_DIGEST_TAG,
    TRIAL_KEY_TAG,
    TRIALS_TAG,
    Divergence,
    Kind,
    Status,
    failure_tag,
    tag_filter,
)

# How ``auxrl status`` counts a trial by its run's status (a diverged one is "diverged", one with no run "pending").
COUNTED_AS = {Status.FINISHED: "finished", Status.RUNNING: "running", Status.SCHEDULED: "running",
              Status.FAILED: "failed", Status.KILLED: "stopped"}


class GridRecorder(OutboxRecorder):
    """Records a grid in MLflow from the driver: one parent run, one child run per trial key.

    A trial's run is found again by its deterministic key (tag ``auxrl.trial_key`` under the
    grid's parent run), so retries and resumes continue it instead of creating a second one,
    and metric points at steps already logged are dropped. State of runs from an earlier
    session is read once (``sync``); afterwards everything is known in memory.

    Every write during the grid goes through an ``Outbox``: a tracking server that restarts
    or drops out loses nothing and doubles nothing while the grid goes on. What is still
    undelivered when the grid ends is saved to ``spill_path`` and delivered first by the next
    ``--resume``. It lives in the driver only: Tune pickles a handle to it, never the recorder.
    """

    def __init__(self, *, tracking_uri: str, experiment: str, grid_name: str, digest: str,
                 trials: Mapping[str, TrialConfig], spill_path: str | os.PathLike | None = None,
                 tags: Mapping[str, str] | None = None, description: str | None = None, shard: str | None = None,
                 grid_trials: Iterable[TrialConfig] = (), partition: str | None = None):
        self.tags = dict(tags or {})
        """The user's tags (the spec's ``tags:`` and ``--tag``): on the parent and every trial run."""
        self.shard = shard
        """``K/N`` when this is one part of the grid (orchestrator.rules.shards): tagged on the parent and its runs."""
        self.partition = partition
        """A shard's split of the grid (orchestrator.rules.shards.fingerprint), tagged on its parent."""
        self.description = description
        self.grid_name = grid_name
        self.digest = digest
        self.trials = dict(trials)
        self._groups: dict[ScoringGroup, list[str]] = {}  # scoring's group -> its trials' keys (``_group_keys``)
        for key, cfg in self.trials.items():
            self._groups.setdefault(group_of(cfg.env, cfg.algo, cfg.her), []).append(key)
        self._elsewhere: dict[ScoringGroup, list[TrialConfig]] = {}
        """A shard's view of the rest of the grid: per scoring group, the trials other parts run. The scorer sees
        them as pending, so a group whose baseline seeds are partly elsewhere is not scored against the part
        here (auxrl status and the report score the pooled grid)."""
        for cfg in grid_trials:
            if cfg.key not in self.trials:
                self._elsewhere.setdefault(group_of(cfg.env, cfg.algo, cfg.her), []).append(cfg)
        super().__init__(tracking_uri, experiment, spill_path=spill_path)
        self.parent_run_id: str | None = None
        self.task_views: list[TaskView] = []
        """The experiment's task views (orchestrator.tracking.views), written when the parent opens."""
        self._state: dict[str, TrialState] = {}
        self._synced = False
        self._counts: TrialCounts | None = None  # which run of each trial counts (tracking.counting)

    def _run_of(self, key: str | None) -> str:
        if key is None:
            return self.parent_run_id
        run_id = self._state[key].run_id
        if run_id is None:
            raise RuntimeError(f"run of {key} not created yet")  # cannot happen: creation is queued first
        return run_id

    def _send(self, write: Write) -> None:
        if write.op == "create":
            self._create_run(write)
            return
        if write.op == "recount":
            self._recount(write.key)
            return
        run_id = self._run_of(write.key)
        if write.op == "log_text" and write.args.get("artifact_file") == CONFIG_FILE:
            write = replace(write, args={**write.args, "text": write.args["text"].replace(
                f"{SOURCE_LINE}{SOURCE_RUN}", f"{SOURCE_LINE}{run_id}", 1)})
        send_write(self.client, run_id, write)

    def _create_run(self, write: Write) -> None:
        """Create the trial's run, or take the one an earlier attempt of this write made (outbox.made_before)."""
        key = write.key
        state = self._state[key]
        if state.run_id is not None:
            return
        found = made_before(self.client, self.experiment_id, write,
                            {PARENT_TAG: self.parent_run_id, TRIAL_KEY_TAG: key})
        if found is not None:
            state.run_id, state.start_time = found.info.run_id, int(found.info.start_time or 0)
            self._recount(key)  # a creation retried after its answer was lost: its tag may be missing
            return
        cfg = self.trials[key]
        tags = {**self.tags, **trial_tags(cfg), TRIAL_KEY_TAG: key, PARENT_TAG: self.parent_run_id,
                GRID_TAG: self.grid_name, **({SHARD_TAG: self.shard} if self.shard else {})}
        run = self.client.create_run(self.experiment_id, run_name=cfg.run_name, tags=tags)
        run_id = run.info.run_id
        log_params(self.client, run_id, flatten(cfg.resolved()).items())
        state.run_id, state.start_time = run_id, int(run.info.start_time or 0)
        self._recount(key)

    def _recount(self, key: str) -> None:
        """Set ``auxrl.counted`` on the trial's runs after its run was created or ended (tracking.counting).
        Before the parent's pass over the experiment (writes replayed from a spill) there is nothing to keep:
        that pass sets every tag."""
        state = self._state.get(key)
        if self._counts is None or state is None or state.run_id is None:
            return
        cfg = self.trials[key]
        marker = Marker(state.run_id, cfg.cell, cfg.seed, state.status, state.start_time, self.parent_run_id)
        for run_id, value in self._counts.change(marker):
            self.client.set_tag(run_id, COUNTED_TAG, value)

    def _replay_spilled(self, wait: float) -> None:
        writes = self._outbox.saved()
        if not writes:
            return
        self.sync()
        for write in writes:
            if write.key is not None and write.key not in self._state:
                self._state[write.key] = TrialState(run_id=None)
        self._outbox.deliver_saved(writes, wait)
        self._synced = False  # read again, now with those writes
        self._state.clear()

    # -- the grid
    def open_parent(self, *, spec_text: str, resume: bool, wait: float = 60.0, parent_run_id: str | None = None) -> str:
        """Create the grid's parent run (or, on resume, find the latest one of this grid).

        Synchronous: a grid does not start against a store that does not answer (TrackingError).
        """
        try:
            return self._open_parent(spec_text=spec_text, resume=resume, wait=wait, parent_run_id=parent_run_id)
        except TrackingError:
            raise
        except Exception as err:
            raise store_error(self.tracking_uri, err) from None

    def _parent_if_of_grid(self, run_id: str):
        """The run ``run_id`` if it is a grid run of this grid (name, digest, shard) in this store; else None."""
        try:
            run = self.client.get_run(run_id)
        except Exception:  # not in this store (it was started against another)
            return None
        tags = run.data.tags
        same = (tags.get(KIND_TAG), tags.get(GRID_TAG), tags.get(SPEC_DIGEST_TAG), tags.get(SHARD_TAG)) == \
            (Kind.GRID, self.grid_name, self.digest, self.shard)
        return run if same and run.info.experiment_id == self.experiment_id else None

    def _open_parent(self, *, spec_text: str, resume: bool, wait: float, parent_run_id: str | None) -> str:
        shard = {SHARD_TAG: self.shard} if self.shard else {}
        if resume:
            # The grid run this Tune directory wrote (GridState), never a newer one another machine made; a state
            # of before it recorded one: the newest of this grid (and shard).
            mine = self._parent_if_of_grid(parent_run_id) if parent_run_id else None
            found = [mine] if mine is not None else [run for run in self.client.search_runs(
                [self.experiment_id],
                filter_string=tag_filter({KIND_TAG: Kind.GRID, GRID_TAG: self.grid_name, SPEC_DIGEST_TAG: self.digest,
                                          **shard}),
                order_by=["attributes.start_time DESC"], max_results=200,
            ) if run.data.tags.get(SHARD_TAG) == self.shard]  # a whole grid's parent is not one of its shards'
            if not found:
                # The trials Tune finished earlier would be missing from this store: refuse.
                raise TrackingError(f"--resume: {self.tracking_uri} holds no parent run of grid {self.grid_name!r} "
                                    f"(spec digest {self.digest}): resume with the --tracking-uri it was started "
                                    f"with, or remove its Tune directory to run it afresh here")
            self.parent_run_id = found[0].info.run_id
            self._replay_spilled(wait)
            self.client.update_run(self.parent_run_id, status=Status.RUNNING)
            if FAILURE_TAG in found[0].data.tags:  # "interrupted: resume ..." (``interrupt``) holds no more
                self.client.delete_tag(self.parent_run_id, FAILURE_TAG)
        else:
            name = f"{self.grid_name} shard {self.shard}" if self.shard else self.grid_name
            run = self.client.create_run(self.experiment_id, run_name=name, tags={
                **self.tags, KIND_TAG: Kind.GRID, GRID_TAG: self.grid_name, SPEC_DIGEST_TAG: self.digest,
                TRIALS_TAG: str(len(self.trials)), **shard, **code_commit(),
                **({PARTITION_TAG: self.partition} if self.partition else {}),
            })
            self.parent_run_id = run.info.run_id
            self.client.log_text(self.parent_run_id, spec_text, "spec.yaml")
        for key, value in self.tags.items():  # a resumed grid takes the tags this session was given too
            self.client.set_tag(self.parent_run_id, key, value)
        if self.description:  # MLflow's UI shows this tag as the run's and the experiment's description
            self.client.set_tag(self.parent_run_id, NOTE_TAG, self.description)
            self.client.set_experiment_tag(self.experiment_id, NOTE_TAG, self.description)
        self._counts = recount_experiment(self.client, self.experiment_id)  # a new spec digest counts alone
        self.task_views = write_task_views(self.client, self.experiment_id, (
            TaskView(group_of(c.env, c.algo, c.her), c.score_metric) for c in self.trials.values()))
        return self.parent_run_id

    def take(self, reuse: Reuse) -> int:
        """Make the trials ``reuse`` takes from another grid runs of this one (tracking.reuse), counted by the one
        rule; the parent says which grid they came from. Returns how many runs were made."""
        made = copy_taken(self.client, reuse, self.trials, experiment_id=self.experiment_id,
                          parent_run_id=self.parent_run_id, grid_name=self.grid_name, user_tags=self.tags)
        self.client.set_tag(self.parent_run_id, REUSED_FROM_GRID_TAG, reuse.source)
        self._counts = recount_experiment(self.client, self.experiment_id)
        return len(made)

    def sync(self) -> None:
        """Read the runs an earlier session left under the parent (once per session)."""
        if self._synced:
            return
        self._synced = True
        runs = self.client.search_runs(
            [self.experiment_id], filter_string=tag_filter({PARENT_TAG: self.parent_run_id}), max_results=10_000)
        for run in runs:
            key = run.data.tags.get(TRIAL_KEY_TAG)
            if key in self.trials and key not in self._state:
                self._state[key] = TrialState.of_run(self.client, run)

    def _trial(self, key: str) -> TrialState:
        """The trial's run state: known, else found under the parent, else a new run (queued)."""
        self.sync()
        if key not in self._state:
            self._state[key] = TrialState(run_id=None)
            self._queue("create", key)
            # its run's id is filled in when the write is sent (_send): the run does not exist yet
            self._queue("log_text", key, text=run_config_yaml(self.trials[key], SOURCE_RUN), artifact_file=CONFIG_FILE)
        return self._state[key]

    def run_id(self, key: str) -> str | None:
        """The trial's MLflow run id (None while its creation waits in the outbox)."""
        return self._trial(key).run_id

    def status(self, key: str) -> str:
        self.sync()
        return self._state[key].status if key in self._state else Status.PENDING

    def counts(self) -> dict[str, int]:
        """The grid's trials by state as ``auxrl status`` counts them from MLflow: finished, running, failed,
        stopped (KILLED: interrupted, resumable), diverged (failed by a non-finite number, counted there only) and
        pending (no run started yet)."""
        self.sync()
        out = dict.fromkeys(("finished", "running", "failed", "stopped", "diverged", "pending"), 0)
        for key in self.trials:
            state = self._state.get(key)
            status = state.status if state else Status.PENDING
            out["diverged" if state and state.diverged_at is not None else COUNTED_AS.get(status, "pending")] += 1
        return out

    def start(self, key: str) -> None:
        self.sync()
        new_run = key not in self._state  # created by the write _trial queues, and MLflow creates runs RUNNING
        state = self._trial(key)
        if state.status == Status.KILLED:  # interrupted in an earlier session (``interrupt``): its reason is stale
            self._queue("delete_tag", key, name=FAILURE_TAG)
        state.status = Status.RUNNING
        if not new_run:
            self._queue("update_run", key, status=Status.RUNNING)

    def log_records(self, key: str, records: Iterable[tuple[int, Mapping[str, float]]]) -> int:
        """Log (step, metrics) records in batches, dropping points at steps already logged."""
        state = self._trial(key)
        now_ms = int(time.time() * 1000)
        fresh: list[list] = []
        for step, metrics in records:
            for name, value in metrics.items():
                if step > state.last_step.get(name, -1):
                    fresh.append(metric(name, value, step, now_ms))
                    state.last_step[name] = int(step)
                    if name.startswith(EVAL_PREFIX):
                        state.curves.setdefault(name, []).append((int(step), float(value)))
        for i in range(0, len(fresh), MAX_BATCH):
            self._queue("log_batch", key, metrics=fresh[i:i + MAX_BATCH])
        return len(fresh)

    def finish(self, key: str, status: str, reason: str | None = None) -> None:
        """End the trial's run, with its evaluation curve so far as the artifact ``curve.csv``."""
        state = self._trial(key)
        if state.curves:
            self._queue("log_text", key, text=curve_csv(state.curves), artifact_file=CURVE_FILE)
        if reason:
            self._queue("log_batch", key, tags=[failure_tag(reason)])
        state.status = status  # before the writes: the outbox may send them at once, and "recount" reads it
        self._queue("set_terminated", key, status=status)
        self._queue("recount", key)

    def describe(self, key: str, params: Mapping[str, str], tags: Mapping[str, str]) -> None:
        """What the trial found out about itself once built (precision used, CPU model and ISA) as
        params, once per run (a retry on another node keeps the first), and its tags."""
        state = self._trial(key)
        params = {} if state.described else params
        state.described = True
        if params or tags:
            self._queue("log_batch", key, params=list(params.items()), tags=list(tags.items()))

    def diverged(self, key: str, divergence: Divergence) -> None:
        """End the trial's run FAILED as diverged (its step, quantity and value as tags, its message as the
        failure reason): never retried, never scored."""
        state = self._trial(key)
        state.diverged_at = divergence.step
        self._queue("log_batch", key, tags=divergence.tags())
        self.finish(key, Status.FAILED, divergence.reason)

    def tag(self, key: str, name: str, value: str) -> None:
        self._trial(key)
        self._queue("log_batch", key, tags=[[name, value]])

    def untag(self, key: str, name: str) -> None:
        """Remove a tag the run holds (a failed trial's ``failure_reason`` once it is retried)."""
        self._trial(key)
        self._queue("delete_tag", key, name=name)

    def run_data(self, keys: Iterable[str] | None = None) -> list[RunData]:
        """Every trial of the grid (or those of ``keys``) as the scorer sees it (PENDING: not started in any
        session)."""
        self.sync()
        out = []
        for key in self.trials if keys is None else keys:
            cfg, state = self.trials[key], self._state.get(key)
            out.append(RunData(key=key, env=cfg.env, algo=cfg.algo, her=cfg.her, aux=cfg.aux, seed=cfg.seed,
                               status=state.status if state else Status.PENDING, total_steps=cfg.steps,
                               curve=state.curve(cfg.score_metric) if state else None, metric=cfg.score_metric,
                               diverged_at=state.diverged_at if state else None))
        return out

    def score(self, only_group_of: str | None = None) -> list[SummaryRow]:
        """Score the grid with the one scorer (orchestrator.rules.scoring) and log ``se80`` /
        ``norm_max_return`` once per scored run; returns one summary row per trial of the grid
        (or of one trial's group), scored or not, for the parent's summary CSV."""
        # One trial's group only, at each trial's end: the whole grid's run data each time grew as trials x
        # trials (a 1,000-trial grid built a million of them).
        runs = self.run_data(None if only_group_of is None else self._group_keys(only_group_of))
        groups = dict.fromkeys(group_of(r.env, r.algo, r.her) for r in runs)
        elsewhere = [RunData(key=cfg.key, env=cfg.env, algo=cfg.algo, her=cfg.her, aux=cfg.aux, seed=cfg.seed,
                             status=Status.PENDING, total_steps=cfg.steps, curve=None, metric=cfg.score_metric)
                     for group in groups for cfg in self._elsewhere.get(group, ())]
        rows = []
        for score in score_runs(runs + elsewhere):
            if score.run.key not in self.trials:
                continue  # another part's trial: only its absence counts here
            state = self._state.get(score.run.key)
            if score.scored and not state.scored:
                self._queue("log_batch", score.run.key, **score_batch(score))
                state.scored = True
            rows.append(summary_row(score, state.run_id if state else None))
        return rows

    def _group_keys(self, key: str) -> list[str]:
        """The trials scored against the same baseline as ``key`` (scoring's group)."""
        cfg = self.trials[key]
        return self._groups[group_of(cfg.env, cfg.algo, cfg.her)]

    def write_summary(self, rows: list[SummaryRow]) -> None:
        self._queue("log_text", None, text=summary_csv(rows), artifact_file=SUMMARY_FILE)

    def interrupt(self, hint: str) -> int:
        """End the grid's runs that are still RUNNING as KILLED, with ``hint`` (how to resume) as their reason,
        and the parent too: an interrupted grid leaves nothing that looks alive. Returns how many trials."""
        killed = [key for key, state in self._state.items() if state.status in ACTIVE]
        for key in killed:
            self.finish(key, Status.KILLED, hint)
        self._queue("log_batch", None, tags=[failure_tag(hint)])
        self._queue("set_terminated", None, status=Status.KILLED)
        return len(killed)

    def close(self, *, failed: int) -> None:
        self._queue("log_batch", None, tags=[[FAILED_TRIALS_TAG, str(failed)]])
        self._queue("set_terminated", None, status=Status.FINISHED)
