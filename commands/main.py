"""The ``auxrl`` command line: its parser and dispatch. It sits above everything it composes
(orchestrator, dashboards, workers); nothing below imports it."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence

from commands.cluster import cmd_cluster
from commands.common import TAG_HELP, HelpFormatter, InertStream, Parser
from commands.envs import cmd_envs
from commands.report import cmd_report
from commands.run import cmd_run
from commands.status import cmd_status
from commands.submit import cmd_submit
from commands.transfer import cmd_export, cmd_import
from commands.tune import cmd_tune
from commands.ui import cmd_ui
from orchestrator.cluster.services import SERVICES
from orchestrator.rules.errors import UserError, bounded, inert, redact
from orchestrator.rules.run_flags import add_trial_flags, non_negative, positive
from workers.metrics import SE80_READINGS


def _add_tracking_uri(parser, *, spec: bool = False) -> None:
    first = "the spec's tracking.uri, then " if spec else ""
    parser.add_argument("--tracking-uri", default=None,
                        help=f"MLflow tracking URI (default: {first}$MLFLOW_TRACKING_URI, else sqlite:///mlflow.db)")


ALL_RUNS_HELP = ("every run of the experiment, pooled (default: one result per trial of its newest grid: the "
                 "newest finished run of each seed, never runs of another spec; what is left out is said in a line)")

def _spec_command(sub, name: str, *, help: str, description: str, spec_help: str, resume_help: str, handler):
    """A command that runs a spec's trials on Ray: SPEC, --address, --tracking-uri and --resume."""
    parser = sub.add_parser(name, help=help, description=description, formatter_class=HelpFormatter)
    parser.add_argument("spec", help=spec_help)
    parser.add_argument("--address", default=None, help="Ray cluster address (default: $RAY_ADDRESS, else a local Ray)")
    _add_tracking_uri(parser, spec=True)
    parser.add_argument("--resume", action="store_true", help=resume_help)
    _add_plugin(parser)
    parser.set_defaults(handler=handler)
    return parser


PLUGIN_HELP = ("a module to import first (repeatable): it registers auxiliary tasks or agents (docs/extending.md); "
               "looked up on the Python path and in the current directory, recorded on every run")


TRUST_HELP = ("a plugin the runs were made with, to import (repeatable): auxrl never imports a module that a store, "
              "a tag or an export names; a plugin you name is trusted, and its tasks and agents read as registered")


def _add_plugin(parser, *, trust: bool = False) -> None:
    parser.add_argument("--plugin", action="append", metavar="MODULE", default=None,
                        help=TRUST_HELP if trust else PLUGIN_HELP)


def load_plugins_first(argv: Sequence[str]) -> None:
    """The plugins ``--plugin`` names (and, for ``auxrl run --config FILE``, the file's ``plugins:``) imported
    before the parser is built: their agents' flags (``--ddpg-lr``) and their names as choices are then in it."""
    from orchestrator.rules.run_flags import config_plugins
    from workers.plugins import load_plugins

    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--plugin", action="append", default=[])
    pre.add_argument("--config", default=None)
    known, _ = pre.parse_known_args(list(argv))
    load_plugins([*config_plugins(known.config), *known.plugin])


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="auxrl", formatter_class=HelpFormatter,
        description="Decoupled representation learning (OFENet) with auxiliary tasks for TD3 and SAC: "
        "run trials, record them in MLflow.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    run = sub.add_parser(
        "run", formatter_class=HelpFormatter, help="run one trial (env x algo x aux x seed) and record it in MLflow",
        description="Run one trial and record it as one MLflow run named '{aux} s{seed} {algo} {env}' (tags env, "
        "algo, aux, seed). Every field "
        "of the trial's config is a flag; unset ones keep the defaults shown (OFENet's widths: Table 1's preset).",
    )
    add_trial_flags(run)
    x = run.add_argument_group("this command")
    x.add_argument("--resume", action="store_true", help="continue from the checkpoint in --checkpoint-dir")
    x.add_argument("--no-progress", action="store_true", help="no progress bar")
    _add_tracking_uri(x)
    x.add_argument("--experiment", default="auxrl", help="MLflow experiment name (default: auxrl)")
    x.add_argument("--tag", action="append", metavar="KEY=VALUE", help=TAG_HELP)
    _add_plugin(x)
    run.set_defaults(handler=cmd_run)

    sm = _spec_command(
        sub, "submit", help="run every trial of a grid spec on Ray Tune, recorded in MLflow",
        description="Expand SPEC (YAML) into its env x algo x aux x seed (x her) trials, schedule them with Ray "
        "Tune (a local Ray unless --address / $RAY_ADDRESS names a cluster) and record each as an MLflow run "
        "under one parent run for the grid. Ctrl-C stops cleanly; --resume finishes what is missing.",
        spec_help="grid spec file (see experiments/)", resume_help="finish an interrupted grid (same MLflow runs)",
        handler=cmd_submit)
    sm.add_argument("--tag", action="append", metavar="KEY=VALUE", help=TAG_HELP)
    sm.add_argument("--dry-run", action="store_true",
                    help="print the grid's cells (or --trials), CPU-hours, wall clock, memory, storage; start nothing")
    sm.add_argument("--trials", action="store_true", help="with --dry-run: a row per trial, not per cell")
    sm.add_argument("--cpus", type=positive, default=None,
                    help="with --dry-run: the wall clock on this many CPUs (default: the Ray cluster's at --address "
                    "/ $RAY_ADDRESS, else this machine's)")
    sm.add_argument("--max-concurrent", type=non_negative, default=None,
                    help="trials at once (default: the spec's execution.max_concurrent; 0 = as resources allow)")
    sm.add_argument("--no-progress", action="store_true", help="no live progress bar")
    sm.add_argument("--shard", metavar="K/N", default=None,
                    help="run only the K-th of N parts of the grid (the same parts on every machine, balanced by cost; "
                    "its own Tune state, resumable with --resume); shards of one spec into one store are one grid "
                    "there (docs/cluster.md). With --dry-run: that part's trials and cost")
    sm.add_argument("--shards", type=positive, metavar="N", default=None,
                    help="with --dry-run: the grid in N parts, a line each (trials, CPU-hours, wall clock)")
    sm.add_argument("--reuse-baseline-from", metavar="GRID", default=None,
                    help="take each baseline trial (aux none) whose resolved config grid GRID's finished run of the "
                    "same cell and seed shares from that run instead of running it (a baseline trains without "
                    "OFENet: two grids that differ only there run the same baseline); --dry-run says which and why "
                    "not (docs/browsing.md)")

    rp = sub.add_parser(
        "report", formatter_class=HelpFormatter,
        help="draw the paper's figures and tables from an experiment's MLflow runs",
        description="Read EXPERIMENT's auxrl runs from MLflow (partial and running grids too) and write the "
        "learning curves (Figs. 3, 4), the efficiency map (Fig. 5), per-group tables, an aggregate across "
        "environments (IQM with stratified-bootstrap CIs, probability of improvement) and index.html; "
        "everything is also attached to the grid's parent run under report/.",
    )
    rp.add_argument("experiment", nargs="+", help="MLflow experiment name (a grid spec's name:); two or more: the "
                    "grids compared side by side on the cells they share (each against its own baseline)")
    rp.add_argument("--pool", action="store_true", help="with two or more grids of one spec digest: one report of "
                    "all their runs, seeds pooled (never across spec digests)")
    _add_tracking_uri(rp)
    rp.add_argument("--out", default=None, help="output directory (default: reports/EXPERIMENT)")
    rp.add_argument("--format", default="png", help="figure formats, comma-separated: png, svg, pdf")
    rp.add_argument("--smooth", type=positive, default=3,
                    help="trailing moving average over K evaluations for the curves (1 = none)")
    rp.add_argument("--se80-reference", choices=SE80_READINGS, default="raw",
                    help="what SE80 and normalised max return are read from: raw (the evaluations as logged, as "
                    "MLflow's se80 metrics) or smoothed (the curves under the --smooth trailing mean, as drawn); "
                    "docs/scoring.md")
    rp.add_argument("--no-attach", action="store_true", help="do not attach the report to the parent run")
    rp.add_argument("--band", choices=("minmax", "se", "ci"), default="minmax",
                    help="what the curves' band spans: minmax (worst to best seed), se (the seed mean +- its standard "
                    "error) or ci (a bootstrap 95%% interval of the seed mean, from 3 seeds on)")
    rp.add_argument("--all-runs", action="store_true", help=ALL_RUNS_HELP)
    rp.add_argument("--curves", metavar="DIR", nargs="+", default=None,
                    help="read the runs from folders instead of MLflow: exports (auxrl export; several: one report of "
                    "all of them, each seed once, e.g. a grid's shards exported on different machines) or one report "
                    "directory's curves.csv and spec.yaml (every report writes them); the same tables and figures, "
                    "redrawn from the repository")
    _add_plugin(rp, trust=True)
    rp.set_defaults(handler=cmd_report)

    tn = _spec_command(
        sub, "tune", help="search OFENet widths (and lr) with Optuna on Ray Tune, one study per grid cell",
        description="For every env x algo x task cell (OFENet tasks) of SPEC's grid, run tune.n_trials Optuna "
        "trials (each averaging tune.seeds) with ASHA early stopping on env steps; every trial is an MLflow run "
        "under one parent run per study. Prints and writes the best settings as a spec snippet.",
        spec_help="spec file with a tune: section (see experiments/tune_widths.yaml)",
        resume_help="add tune.n_trials more trials to the same studies", handler=cmd_tune)
    tn.add_argument("--out", default=None, help="where to write the snippet (default: SPEC_NAME.best.yaml)")

    cl = sub.add_parser(
        "cluster", formatter_class=HelpFormatter,
        help="the docker-compose topology as local processes: PostgreSQL, MLflow server, Ray head+worker",
        description="Start (up), stop (down) or inspect the same services docker-compose.yml runs, as processes "
        "on 127.0.0.1 with their data, logs and pids under --root. Ray runs with token authentication and MLflow "
        "with its basic-auth app; `secrets` writes the missing secrets to cluster.local.env (`up` does it too, "
        "and docker compose reads that file). `env` prints what a driver needs as shell exports "
        "(eval \"$(auxrl cluster env)\"; then auxrl submit SPEC).",
    )
    cl.add_argument("action", choices=["up", "down", "status", "env", "secrets", "start", "stop", "restart", "kill"],
                    help="start/stop/restart/kill take a SERVICE; kill is SIGKILL to its process tree (a crash)")
    cl.add_argument("service", nargs="?", choices=SERVICES,
                    help="one service (for start, stop, restart, kill)")
    cl.add_argument("--root", default=".cluster", help="data, logs and pids of the cluster")
    cl.add_argument("--head-cpus", type=non_negative, default=1, help="CPUs the Ray head offers to trials")
    cl.add_argument("--worker-cpus", type=positive, default=1, help="CPUs of the Ray worker")
    ports = cl.add_argument_group("loopback ports (kept in ROOT/cluster.json after the first up)")
    ports.add_argument("--postgres-port", type=positive, default=None, help="PostgreSQL (default 25432)")
    ports.add_argument("--mlflow-port", type=positive, default=None, help="MLflow server (default 25000)")
    ports.add_argument("--ray-port", type=positive, default=None, help="Ray GCS (default 26379)")
    ports.add_argument("--dashboard-port", type=positive, default=None, help="Ray dashboard (default 28265)")
    cl.set_defaults(handler=cmd_cluster)

    ui = sub.add_parser(
        "ui", formatter_class=HelpFormatter,
        help="browse the runs in MLflow's UI (starts `mlflow ui` on a SQLite store)",
        description="Open the tracking store in MLflow's UI: on a SQLite store this starts `mlflow ui` with one "
        "worker (creating the store first, safely beside other auxrl processes), waits until it answers and "
        "prints a link to each experiment's runs table; a tracking server already serves its UI, so for an "
        "http:// URI this prints the links only.",
    )
    _add_tracking_uri(ui)
    ui.add_argument("--host", default="127.0.0.1", help="address to serve the UI on")
    ui.add_argument("--port", type=positive, default=5000, help="port to serve the UI on (1 to 65535)")
    ui.set_defaults(handler=cmd_ui)

    st = sub.add_parser(
        "status", formatter_class=HelpFormatter,
        help="a grid's live state from MLflow: trials done/running/failed/pending, steps, best score, SE80, ETA",
        description="Read GRID's runs from MLflow (the tracking store only: it works for a grid started anywhere, "
        "`ray job submit` on a cluster included) and print per env x algo x task: trials finished / running / "
        "failed / pending, env steps done of the total, the best evaluation so far, SE80 where scored, and an "
        "ETA from the rates the running trials measure.")
    st.add_argument("grid", help="the grid's name (its spec's name:, the MLflow experiment)")
    _add_tracking_uri(st)
    st.add_argument("--watch", type=positive, nargs="?", const=30, default=None, metavar="SECONDS",
                    help="refresh every SECONDS (30 when given alone) until nothing is left to run; Ctrl-C stops")
    st.add_argument("--all-runs", action="store_true", help=ALL_RUNS_HELP)
    _add_plugin(st, trust=True)
    st.set_defaults(handler=cmd_status)

    ex = sub.add_parser(
        "export", formatter_class=HelpFormatter,
        help="write a grid (or one shard of it) from its store to a folder of plain files (docs/exports.md)",
        description="Write GRID's runs (its grid runs and their trial runs: params, tags, status, every metric "
        "history, the spec, the machines and commits that made them) to FOLDER as a versioned folder of plain "
        "files, small enough to commit; `auxrl import FOLDER` recreates them in any store.")
    ex.add_argument("grid", help="the grid's name (its spec's name:, the MLflow experiment)")
    ex.add_argument("--to", required=True, metavar="FOLDER", help="the folder to write (new, empty, or an earlier "
                    "export, which is replaced whole)")
    ex.add_argument("--shard", metavar="K/N", default=None, help="only that shard's runs (auxrl submit --shard K/N)")
    _add_tracking_uri(ex)
    ex.set_defaults(handler=cmd_export)

    im = sub.add_parser(
        "import", formatter_class=HelpFormatter,
        help="recreate exported grids (auxrl export) in a store; importing twice adds nothing",
        description="Recreate the runs of each FOLDER (written by auxrl export) in the store, under the grid's "
        "experiment: idempotent (a run the store holds already, by its id or origin, is not made again), "
        "counted once with the grid's other shards and runs, and refused where the store holds another grid "
        "of the same name.")
    im.add_argument("folders", nargs="+", metavar="FOLDER", help="export folders (auxrl export NAME --to FOLDER)")
    _add_tracking_uri(im)
    im.set_defaults(handler=cmd_import)

    envs = sub.add_parser("envs", formatter_class=HelpFormatter,
                          help="list the environments: the paper's, their aliases, the other usable gymnasium ids")
    envs.set_defaults(handler=cmd_envs)
    return parser


def _redacting(record: logging.LogRecord) -> bool:
    record.msg, record.args = inert(redact(record.getMessage())), None
    return True


def main(argv: Sequence[str] | None = None) -> int:
    from orchestrator.ray_runtime import configure_environment

    configure_environment()
    logging.basicConfig(level=logging.INFO, format="auxrl: %(message)s")
    for handler in logging.getLogger().handlers:  # no log line prints a password of a tracking URI
        handler.addFilter(_redacting)
    for noisy in ("alembic", "mlflow"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    # MLflow's SQL store logs each database error with its traceback; auxrl's recorders say it in one line.
    logging.getLogger("mlflow.store.db.utils").setLevel(logging.CRITICAL)
    # urllib3 warns at each retry of a request to a down tracking server; the recorder reports outages.
    logging.getLogger("urllib3").setLevel(logging.ERROR)

    argv = sys.argv[1:] if argv is None else list(argv)
    streams = sys.stdout, sys.stderr
    sys.stdout, sys.stderr = InertStream(sys.stdout), InertStream(sys.stderr)  # text from outside stays inert
    try:
        return _main(argv)
    finally:
        sys.stdout, sys.stderr = streams


def _main(argv: list[str]) -> int:
    from workers.plugins import PluginError

    try:
        load_plugins_first(argv)
    except (PluginError, UserError) as err:
        command = next((a for a in argv if not a.startswith("-")), "")
        print(f"auxrl {command}: error: {bounded(str(err))}".replace("auxrl : ", "auxrl: "), file=sys.stderr)
        return 2
    args = build_parser().parse_args(argv)
    try:
        return args.handler(args)
    except UserError as err:
        print(f"auxrl {args.command}: error: {bounded(str(err))}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
