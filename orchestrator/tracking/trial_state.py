"""What the grid's driver knows of one trial's run (``TrialState``), kept in memory so that scoring and counting
need no reads, and read once from a run an earlier session left (``TrialState.of_run``)."""

from __future__ import annotations

from dataclasses import dataclass, field

from mlflow.entities import Run
from mlflow.tracking import MlflowClient

from workers.metrics import Curve
from workers.records import EVAL_PREFIX, SCORED_TAG, MachineParams, Status, diverged_step


@dataclass
class TrialState:
    """One trial's run as the driver last wrote or read it."""

    run_id: str | None  # None until the run's creation reaches the store
    status: str = Status.RUNNING
    start_time: int = 0  # the run's (ms): which of a trial's runs is the newer (tracking.counting)
    scored: bool = False
    described: bool = False  # the trial's run_params are logged (MLflow params cannot change)
    diverged_at: int | None = None
    last_step: dict[str, int] = field(default_factory=dict)
    curves: dict[str, list[tuple[int, float]]] = field(default_factory=dict)
    """Every evaluation metric's points (the score metric among them)."""

    def curve(self, name: str) -> Curve | None:
        """The run's curve of metric ``name`` (the one it is scored by) so far."""
        points = sorted(self.curves.get(name, []))
        return Curve.of([s for s, _ in points], [v for _, v in points]) if points else None

    @classmethod
    def of_run(cls, client: MlflowClient, run: Run) -> TrialState:
        """The state of a run found in the store: its status, tags, and every metric's last step (the evaluation
        metrics' whole history)."""
        tags = run.data.tags
        state = cls(run_id=run.info.run_id, status=run.info.status, start_time=int(run.info.start_time or 0),
                    scored=tags.get(SCORED_TAG) == "true",
                    described=MachineParams.from_params(run.data.params).precision_used is not None,
                    diverged_at=diverged_step(tags))
        for name in run.data.metrics:
            history = client.get_metric_history(run.info.run_id, name)
            state.last_step[name] = max(m.step for m in history)
            if name.startswith(EVAL_PREFIX):
                state.curves[name] = [(m.step, m.value) for m in history]
        return state
