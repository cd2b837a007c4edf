"""The grid's own record beside Tune's files (``auxrl-grid.json``: plain, versioned data), and
whether a directory can be resumed by a spec (its format, its digest, its failed trials)."""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass, field
from pathlib import Path

from ray import tune

from orchestrator.rules.errors import SubmitError
from orchestrator.rules.spec import RESUMABLE_CHANGES, GridSpec, storage_root
from orchestrator.rules.state_files import load_state, write_state
from orchestrator.rules.trial_messages import TrialAssignment
from orchestrator.rules.yaml_files import SpecError, parse_yaml_mapping, read_yaml_text
from workers.plugins import load_plugins

log = logging.getLogger("auxrl")


GRID_FILE = "auxrl-grid.json"  # the grid's own record in its Tune directory (GridState)


GRID_FORMAT = 1  # of GRID_FILE and of the callback handle in tuner.pkl; bump when either changes


@dataclass(frozen=True)
class GridState:
    """``auxrl-grid.json``: what a later ``--resume`` must know before it lets Tune restore."""

    grid: str
    digest: str
    tracking_uri: str
    parent_run_id: str
    format: int = GRID_FORMAT
    plugins: dict[str, str] = field(default_factory=dict)
    """The plugins the grid was started with: module -> version (workers.plugins.Plugin)."""
    finished: bool = False
    trials_finished: int = 0
    trials_failed: int = 0
    shard: str | None = None
    """``K/N`` for one part of the grid (orchestrator.rules.shards); None for the whole grid."""
    keys: list[str] | None = None
    """A shard's trials as Tune runs them (those finished in the store before it started are not among them), so
    that a resume restores the same search; None: every trial of the grid (or of the shard)."""
    reused: list[str] = field(default_factory=list)
    """Baseline trials taken from another grid's runs when it started (--reuse-baseline-from, tracking.reuse):
    runs of this grid, never Tune's trials."""

    def write(self, experiment_path: str) -> None:
        data = asdict(self)
        write_state(Path(experiment_path) / GRID_FILE, data, data.pop("format"))

    @classmethod
    def read(cls, experiment_path: str) -> GridState | None:
        """The grid's record; None where it has none; a StateFileError (one line) where it cannot be used."""
        path = Path(experiment_path) / GRID_FILE
        remedy = (f"resume it with the auxrl version that started it, or remove {experiment_path} to run the grid "
                  "afresh (its MLflow runs stay)")
        return load_state(path, cls, GRID_FORMAT, what="the grid's record beside Tune's state", remedy=remedy)


def incompatible(experiment_path: str, why: str) -> SubmitError:
    return SubmitError(f"{experiment_path} {why}: resume it with the auxrl version that started it, or rename the "
                       f"grid (name:) / remove that directory to run it afresh")


class IncompatibleGrid(Exception):
    """A pickled callback handle of another format (raised while Tune unpickles tuner.pkl)."""


def check_resumable(experiment_path: str, spec: GridSpec) -> GridState:
    """The grid's record, if Tune can restore the directory and it runs this spec; else one line. A grid
    started before resources were part of the digest resumes under the digest it was started with."""
    state = GridState.read(experiment_path)
    if state is None:
        raise incompatible(experiment_path, f"was written by another auxrl version (no {GRID_FILE} of format "
                                             f"{GRID_FORMAT})")
    check_plugins(state, spec)
    if state.digest not in (spec.digest(), spec.legacy_digest()):
        may = ", ".join(f"{part}.{name}" for part, names in RESUMABLE_CHANGES.items() for name in sorted(names))
        raise SubmitError(f"{experiment_path} holds grid {state.grid!r} of another spec (digest {state.digest}, "
                          f"this spec {spec.digest()}): only {may} may change when a grid is resumed; undo the "
                          f"change, or rename the grid (name:) / remove that directory to run this spec")
    if not state.finished and not tune.Tuner.can_restore(experiment_path):
        raise incompatible(experiment_path, "holds no Tune state that can be restored")
    return state


def check_resumed_plugins(spec_path: str, given: list[str] | tuple[str, ...], shard=None) -> None:
    """Before a spec is validated for ``--resume`` (its tasks and agents may come from plugins): the plugins
    its grid was started with that neither the spec nor ``--plugin`` names now, refused in one line."""
    try:
        _, data = parse_yaml_mapping(read_yaml_text(spec_path), spec_path)
    except SpecError:
        return  # said, with its reason, when the spec is loaded
    name, execution = data.get("name"), data.get("execution") if isinstance(data.get("execution"), dict) else {}
    if not isinstance(name, str):
        return
    storage = execution.get("storage_path")
    from orchestrator.rules.shards import tune_name

    where = storage_root(storage) / tune_name(name, shard) if storage is None or isinstance(storage, str) else None
    state = GridState.read(str(where)) if where is not None else None
    listed = data.get("plugins") if isinstance(data.get("plugins"), list) else []
    for module, version in (state.plugins if state else {}).items():
        if module not in (*listed, *given):
            raise SubmitError(f"grid {name!r} was started with plugin {module} ({version}): resume it with "
                              f"--plugin {module} (or list it under plugins: in the spec)")


def check_plugins(state: GridState, spec: GridSpec) -> None:
    """A grid resumes with the plugins it started with, at the same version: one it lacks, or whose code
    changed (its finished trials ran the old code, its next ones would run the new), is refused in one line."""
    now = {plugin.module: plugin.version for plugin in load_plugins(spec.plugins)}
    for module, version in state.plugins.items():
        if module not in now:
            raise SubmitError(f"grid {state.grid!r} was started with plugin {module} ({version}): resume it with "
                              f"--plugin {module} (or list it under plugins: in the spec)")
        if now[module] != version:
            raise SubmitError(f"grid {state.grid!r} was started with plugin {module} {version}, this is "
                              f"{now[module]}: its finished trials ran the other code; resume with that code, or "
                              "rename the grid (name:) to run this one afresh")


def errored_trials(experiment_path: str) -> list[str]:
    """Keys of the trials Tune's saved state holds as failed (status ERROR): the ones a restore with
    ``resume_errored`` runs again."""
    try:
        trials = tune.ExperimentAnalysis(experiment_path).trials
    except Exception:  # no readable Tune state: nothing Tune would retry
        return []
    return sorted(TrialAssignment.key_of(t.config) for t in trials if t.status == "ERROR")
