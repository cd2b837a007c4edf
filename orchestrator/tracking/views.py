"""The saved views auxrl writes into an experiment for MLflow's UI: "do the tasks help?" at a glance.

MLflow 3.18 keeps a runs page's saved views as experiment tags ``mlflow.sharedViewState.<id>``: a JSON
envelope (name, createdAt, state) whose state is the page's UI state and search facets, listed by name
in the page's "Views" menu and opened by the URL parameter ``viewStateShareKey=<id>`` (probed in
headless Chromium; MLflow's ``useSharedExperimentViewState`` and ``savedViewEnvelope``). What a view can
preset, and auxrl does, per env x algo x her group (the unit SE80 is scored in, Sect. 6):

- the group's trial runs only, one per trial: the run that status, report and scoring count (search filter on
  the tags ``env``, ``algo``, ``her``, ``auxrl.kind`` and ``auxrl.counted``, tracking.counting);
- the task view: every seed, in its task's colour (below), ordered by name (MLflow nests a grid's trials under
  its collapsed parent, out of the charts, when runs are ordered by start time): the score metric
  (``eval/return``, or the env's success metric) as a line per seed and ``norm_max_return`` against ``se80`` as
  a dot per seed (an SE80 of 0 drawn on its axis), then a bar per seed for each score; a task's n and spread
  are its colour's lines, dots and bars, and the sections' names say so and what an SE80 of 0 is;
- the task means view: grouped by the tag ``aux`` with the average as aggregate, one line per task, the seed
  mean with its min-max band (its section's name says so), the scores' means as bars per task;
- the ``aux``, ``train``, ``time`` and system sections after them, collapsed; every run shown (MLflow's
  default draws the first 10 runs only); the runs table's columns: task, seed, the scores, ``se80_note``.

What a view cannot preset, and stays a click: the colour of a group (MLflow hashes the group's id; a
colour picked in the UI stays in that browser's local storage: the task means view's legend names them);
a chart's title (MLflow titles it by its metrics); which runs are expanded, pinned or
hidden (MLflow leaves those out of a shared view); the compare-runs page's parallel coordinates (its
default, the first three differing params and the first shared metric, is that page's own state).
A run's own colour is a tag (``mlflow.runColor``), which auxrl sets to its task's colour (tracking.store).
"""

from __future__ import annotations

import json
import re
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from urllib.parse import quote

from mlflow.tracking import MlflowClient

from orchestrator.rules.scoring import ScoringGroup
from orchestrator.rules.tune_spec import TUNABLE
from workers.config import SCORES
from workers.records import COUNTED_TAG, KIND_TAG, SE80_NOTE_TAG, Kind, her_text

VIEW_TAG_PREFIX = "mlflow.sharedViewState."
VIEW_PARAM = "viewStateShareKey"


@dataclass(frozen=True)
class TaskView:
    """The runs one task view shows: a scoring group's (env x algo x her), and the metric it is scored by."""

    group: ScoringGroup
    metric: str = SCORES["return"]

    @property
    def label(self) -> str:
        """The view's own words for its group (``HalfCheetah-v5 td3+her``): its id and name, already stored in
        users' stores, are made of them, so they stay as they are."""
        return f"{self.group.env} {self.group.algo}{'+her' if self.group.her else ''}"

    @property
    def view_id(self) -> str:
        return "auxrl-tasks-" + re.sub(r"[^A-Za-z0-9._-]+", "_", self.label.replace(" ", "-").replace("+", "-"))

    @property
    def view_name(self) -> str:
        return f"auxrl: tasks vs baseline, {self.label}"

    @property
    def search_filter(self) -> str:
        g = self.group
        return (f"tags.env = '{g.env}' and tags.algo = '{g.algo}' and tags.her = '{her_text(g.her)}' "
                f"and tags.`{KIND_TAG}` = '{Kind.TRIAL}' and tags.`{COUNTED_TAG}` = 'true'")


def _section(uuid: str, name: str, *, display: bool, **size) -> dict:
    return {"uuid": uuid, "name": name, "display": display, "isReordered": True, "deleted": False,
            "isGenerated": False, **size}


def _chart(uuid: str, kind: str, metric: str, section: str) -> dict:
    card = {"uuid": uuid, "type": kind, "metricKey": metric, "metricSectionId": section, "deleted": False,
            "isGenerated": False, "runsCountToCompare": 100}
    if kind == "LINE":
        card |= {"selectedMetricKeys": [metric], "lineSmoothness": 0, "xAxisKey": "step", "selectedXAxisMetricKey": "",
                 "xAxisScaleType": "linear", "scaleType": "linear", "range": {}, "yAxisKey": "metric",
                 "yAxisExpressions": [], "ignoreOutliers": False}
    return card


SEEDS_SECTION = "tasks against the baseline, every seed"
SCORES_SECTION = "per seed: SE80 0 = met at step 0, before training"
MEANS_SECTION = "task means; band: the seeds' min to max"


def _task_columns(view: TaskView) -> list[str]:
    return ["tags.`aux`", "tags.`seed`", "metrics.`norm_max_return`", "metrics.`se80`", f"metrics.`{view.metric}`",
            f"tags.`{SE80_NOTE_TAG}`"]


def _page(search_filter: str, columns: list[str], *, sections: list[dict], charts: list[dict], group: bool) -> dict:
    """The runs page's state (the fields of MLflow 3.18's ExperimentPageUIState and search facets that a shared
    view carries). Ungrouped, the runs are ordered by name: MLflow nests child runs under their parent (the
    grid's run, collapsed, which hides them from the charts) only when they are ordered by start time."""
    sections = sections + [_section(f"auxrl-{name}", name, display=False) for name in ("aux", "train", "time")]
    sections += [_section("auxrl-model", "Model metrics", display=False), _section("auxrl-system", "System metrics",
                                                                                  display=False)]
    order = ("attributes.start_time", False) if group else ("tags.`mlflow.runName`", True)
    return {
        "searchFilter": search_filter, "orderByKey": order[0], "orderByAsc": order[1],
        "startTime": "ALL", "lifecycleFilter": "Active", "modelVersionFilter": "All Runs", "datasetsFilter": [],
        "groupBy": {"aggregateFunction": "average", "groupByKeys": [{"mode": "tag", "groupByData": "aux"}]}
        if group else None,
        "useGroupedValuesInCharts": group, "groupsExpanded": {}, "runsHiddenMode": "SHOW_ALL",
        "hideEmptyCharts": True, "isAccordionReordered": True, "viewMaximized": False, "runListHidden": False,
        "compareRunSections": sections, "compareRunCharts": charts,
        "globalLineChartConfig": {"xAxisKey": "step", "lineSmoothness": 0, "selectedXAxisMetricKey": ""},
        "selectedColumns": columns,
    }


def view_state(view: TaskView) -> dict:
    """The task view: every seed of the group, each drawn in its task's colour (the run's ``mlflow.runColor``,
    the report's colour), so a task's n and spread are the lines, dots and bars of its colour; the score per
    step, norm max return against SE80 (a dot a seed, SE80 0 drawn on its axis), and a bar per seed for each."""
    sections = [_section("auxrl-tasks", SEEDS_SECTION, display=True, columns=2, cardHeight=420),
                _section("auxrl-scores", SCORES_SECTION, display=True, columns=2, cardHeight=360)]
    scatter = {"uuid": "auxrl-norm-se80", "type": "SCATTER", "xaxis": {"key": "norm_max_return", "type": "METRIC"},
               "yaxis": {"key": "se80", "type": "METRIC"}, "runsCountToCompare": 100,
               "metricSectionId": "auxrl-tasks", "deleted": False, "isGenerated": False}
    charts = [_chart("auxrl-score", "LINE", view.metric, "auxrl-tasks"), scatter,
              _chart("auxrl-norm", "BAR", "norm_max_return", "auxrl-scores"),
              _chart("auxrl-se80", "BAR", "se80", "auxrl-scores")]
    return _page(view.search_filter, _task_columns(view), sections=sections, charts=charts, group=False)


def means_state(view: TaskView) -> dict:
    """The task means view: the group's runs grouped by task, the score's seed mean with its min-max band, and
    the table's rows the tasks' seed means. MLflow colours a group itself (not the report's colours: its legend
    names each)."""
    sections = [_section("auxrl-means", MEANS_SECTION, display=True, columns=2, cardHeight=420)]
    charts = [_chart("auxrl-score-mean", "LINE", view.metric, "auxrl-means"),
              _chart("auxrl-norm-mean", "BAR", "norm_max_return", "auxrl-means"),
              _chart("auxrl-se80-mean", "BAR", "se80", "auxrl-means")]
    return _page(view.search_filter, _task_columns(view), sections=sections, charts=charts, group=True)


def saved_views(view: TaskView) -> list[tuple[str, str, dict]]:
    """(id, name, state) of the views written for one group: the task view (every seed; the link auxrl prints)
    and its task means (in the runs page's Views menu)."""
    return [(view.view_id, view.view_name, view_state(view)),
            (view.view_id + "-means", f"auxrl: task means, {view.label}", means_state(view))]


@dataclass(frozen=True)
class StudyView:
    """An Optuna study's trials (``auxrl tune``): each trial's run, its objective per env step and its seed-mean
    curve, the ASHA-stopped ones grey (their run colour, orchestrator.tuning)."""

    study: str
    metric: str = SCORES["return"]

    @property
    def label(self) -> str:
        return f"study {self.study}"

    @property
    def view_id(self) -> str:
        return "auxrl-study-" + re.sub(r"[^A-Za-z0-9._-]+", "_", self.study.replace("+", "-"))

    @property
    def view_name(self) -> str:
        return f"auxrl: {self.label}"

    def state(self) -> dict:
        search = f"tags.study = '{self.study}' and tags.`{KIND_TAG}` = '{Kind.TUNING_TRIAL}'"
        sections = [_section("auxrl-study", "study trials; ASHA-stopped ones grey", display=True, columns=2,
                             cardHeight=420)]
        charts = [_chart("auxrl-objective", "LINE", "objective", "auxrl-study"),
                  _chart("auxrl-study-curve", "LINE", f"{self.metric}_seed_mean", "auxrl-study"),
                  _chart("auxrl-objective-bar", "BAR", "objective", "auxrl-study")]
        columns = ["tags.`trial`", *(f"params.`tune_params.{name}`" for name in TUNABLE), "metrics.`objective`",
                   "tags.`stopped_by`"]
        return _page(search, columns, sections=sections, charts=charts, group=False)


def write_study_views(client: MlflowClient, experiment_id: str, views: Iterable[StudyView]) -> list[StudyView]:
    """Write (or refresh) one saved view per study into the experiment."""
    ordered = sorted(set(views), key=lambda v: v.study)
    _write_views(client, experiment_id, [(v.view_id, v.view_name, v.state()) for v in ordered])
    return ordered


ML_WORKFLOW = "workflowType=machine_learning"


def runs_url(base: str, experiment_id: str) -> str:
    """The experiment's runs table. MLflow 3.18's UI opens every experiment on its GenAI overview
    (``#/experiments/ID/overview?workflowType=genai``), from the experiments list too, whatever the
    experiment's tags (``mlflow.experimentKind`` included: probed in headless Chromium); only the URL's
    ``workflowType=machine_learning`` lands on the runs, so auxrl prints this link everywhere."""
    return f"{base.rstrip('/')}/#/experiments/{experiment_id}/runs?{ML_WORKFLOW}"


def run_url(base: str, experiment_id: str, run_id: str) -> str:
    """One run's page (``base`` "" gives the path after MLflow's address)."""
    return f"{base.rstrip('/')}/#/experiments/{experiment_id}/runs/{run_id}?{ML_WORKFLOW}"


def compare_url(base: str, experiment_id: str, run_ids: Sequence[str]) -> str:
    """MLflow's compare-runs page for ``run_ids``, kept in the ML workflow (without ``workflowType`` that page
    switches MLflow's sidebar to GenAI, probed in headless Chromium)."""
    runs = quote(json.dumps(list(run_ids), separators=(",", ":")))
    experiments = quote(json.dumps([experiment_id], separators=(",", ":")))
    return f"{base.rstrip('/')}/#/compare-runs?runs={runs}&experiments={experiments}&{ML_WORKFLOW}"


def view_url(runs_url: str, view: TaskView | StudyView) -> str:
    """The task view's link: the runs page (``runs_url``, already in the ML workflow) in chart mode."""
    return f"{runs_url}&compareRunsMode=CHART&{VIEW_PARAM}={view.view_id}"


def write_task_views(client: MlflowClient, experiment_id: str, views: Iterable[TaskView]) -> list[TaskView]:
    """Write (or refresh) one saved view per group into the experiment; an unchanged view is not rewritten
    (its creation time stays). Returns the views, ordered as the report orders its groups."""
    ordered = sorted(set(views), key=lambda v: v.group)
    _write_views(client, experiment_id, [saved for view in ordered for saved in saved_views(view)])
    return ordered


def _write_views(client: MlflowClient, experiment_id: str, saved: list[tuple[str, str, dict]]) -> None:
    """Each (id, name, state) as the experiment's saved view; an unchanged one is not rewritten."""
    held = client.get_experiment(experiment_id).tags
    for view_id, name, page in saved:
        key, state = VIEW_TAG_PREFIX + view_id, json.dumps(page, separators=(",", ":"))
        try:
            old = json.loads(held[key]) if key in held else None
        except ValueError:
            old = None
        if isinstance(old, dict) and old.get("state") == state and old.get("name") == name:
            continue
        created = old.get("createdAt") if isinstance(old, dict) and isinstance(old.get("createdAt"), int) else \
            int(time.time() * 1000)
        envelope = {"name": name, "createdAt": created, "updatedAt": int(time.time() * 1000),
                    "state": state}
        _set_view(client, experiment_id, key, json.dumps(envelope, separators=(",", ":")))


def _set_view(client: MlflowClient, experiment_id: str, key: str, value: str) -> None:
    """One view's tag. Two drivers that start at once (two shards of a grid) may write the same new tag at the
    same moment; a SQL store then refuses the second insert (a UNIQUE constraint): the other's view stands, as
    both write the same one. Any other refusal, or one where no view was written, is raised."""
    import mlflow

    try:
        client.set_experiment_tag(experiment_id, key, value)
    except mlflow.exceptions.MlflowException:
        if key not in client.get_experiment(experiment_id).tags:
            raise
