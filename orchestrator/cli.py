"""The ``auxrl`` command line."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from orchestrator.cluster.services import SERVICES
from orchestrator.errors import UserError, bounded, redact
from orchestrator.run_flags import add_trial_flags, non_negative, positive, trial_config_from_args

log = logging.getLogger("auxrl")


class UsageError(UserError):
    """Bad input: reported as one line, exit status 2, nothing started."""


class HelpFormatter(argparse.HelpFormatter):
    """Shows an option's default once, and only a default worth reading: none for required options,
    flags and unset (None) defaults, none where the help text already says it."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if ("default" in text or action.required or default in (None, False, argparse.SUPPRESS)
                or not action.option_strings or action.nargs == 0):
            return text
        return f"{text} (default: %(default)s)"


def _add_tracking_uri(parser, *, spec: bool = False) -> None:
    first = "the spec's tracking.uri, then " if spec else ""
    parser.add_argument("--tracking-uri", default=None,
                        help=f"MLflow tracking URI (default: {first}$MLFLOW_TRACKING_URI, else sqlite:///mlflow.db)")


def _spec_command(sub, name: str, *, help: str, description: str, spec_help: str, resume_help: str, handler):
    """A command that runs a spec's trials on Ray: SPEC, --address, --tracking-uri and --resume."""
    parser = sub.add_parser(name, help=help, description=description, formatter_class=HelpFormatter)
    parser.add_argument("spec", help=spec_help)
    parser.add_argument("--address", default=None, help="Ray cluster address (default: $RAY_ADDRESS, else a local Ray)")
    _add_tracking_uri(parser, spec=True)
    parser.add_argument("--resume", action="store_true", help=resume_help)
    parser.set_defaults(handler=handler)
    return parser


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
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
    run.set_defaults(handler=cmd_run)

    sm = _spec_command(
        sub, "submit", help="run every trial of a grid spec on Ray Tune, recorded in MLflow",
        description="Expand SPEC (YAML) into its env x algo x aux x seed (x her) trials, schedule them with Ray "
        "Tune (a local Ray unless --address / $RAY_ADDRESS names a cluster) and record each as an MLflow run "
        "under one parent run for the grid. Ctrl-C stops cleanly; --resume finishes what is missing.",
        spec_help="grid spec file (see experiments/)", resume_help="finish an interrupted grid (same MLflow runs)",
        handler=cmd_submit)
    sm.add_argument("--dry-run", action="store_true", help="print the trials and a cost estimate; start nothing")
    sm.add_argument("--max-concurrent", type=non_negative, default=None,
                    help="trials at once (default: the spec's execution.max_concurrent; 0 = as resources allow)")
    sm.add_argument("--no-progress", action="store_true", help="no live progress bar")

    rp = sub.add_parser(
        "report", formatter_class=HelpFormatter,
        help="draw the paper's figures and tables from an experiment's MLflow runs",
        description="Read EXPERIMENT's auxrl runs from MLflow (partial and running grids too) and write the "
        "learning curves (Figs. 3, 4), the efficiency map (Fig. 5), per-group tables, an aggregate across "
        "environments (IQM with stratified-bootstrap CIs, probability of improvement) and index.html; "
        "everything is also attached to the grid's parent run under report/.",
    )
    rp.add_argument("experiment", help="MLflow experiment name (a grid spec's name:)")
    _add_tracking_uri(rp)
    rp.add_argument("--out", default=None, help="output directory (default: reports/EXPERIMENT)")
    rp.add_argument("--format", default="png", help="figure formats, comma-separated: png, svg, pdf")
    rp.add_argument("--smooth", type=positive, default=3,
                    help="trailing moving average over K evaluations for the curves (1 = none)")
    rp.add_argument("--no-attach", action="store_true", help="do not attach the report to the parent run")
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
    ui.add_argument("--port", type=positive, default=5000, help="port to serve the UI on")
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
    st.set_defaults(handler=cmd_status)

    envs = sub.add_parser("envs", formatter_class=HelpFormatter,
                          help="list the environments: the paper's, their aliases, the other usable gymnasium ids")
    envs.set_defaults(handler=cmd_envs)
    return parser


def _run_handle(args: argparse.Namespace, cfg, uri: str):
    """What ``--checkpoint-dir`` holds decides how the run starts: (the run to continue, the run a killed
    attempt left without a checkpoint). A checkpoint without --resume, or a resume into another store or
    experiment than the run's, is refused (UsageError) before anything starts."""
    from orchestrator.tracking.recorders import RUN_FILE, RunHandle, UnreadableHandle
    from workers.trial import CHECKPOINT_FILE, Trial

    directory = cfg.checkpoint_dir
    if not directory:
        return None, None
    try:
        handle = RunHandle.read(directory)
    except UnreadableHandle as err:
        raise UsageError(f"--checkpoint-dir {directory}: {err}: remove {directory} to start afresh") from None
    checkpoint = Path(directory) / CHECKPOINT_FILE
    if not args.resume:
        if checkpoint.exists():
            try:
                at = f"a checkpoint at step {Trial.checkpoint_step(checkpoint):,}"
            except Exception as err:
                at = f"an unreadable checkpoint ({type(err).__name__})"
            raise UsageError(f"--checkpoint-dir {directory} holds {at}: --resume to continue, or remove "
                             f"{directory} to start afresh")
        return None, handle.run_id if handle and handle.tracking_uri == uri else None
    if not checkpoint.exists():
        raise UsageError(f"--resume: no checkpoint at {checkpoint}")
    if handle is None:
        log.warning("%s has no %s (a checkpoint of an older auxrl): the resumed part is recorded in a new run",
                    directory, RUN_FILE)
        return None, None
    if handle.tracking_uri != uri:
        raise UsageError(f"--resume: the run of {directory} is recorded in {handle.tracking_uri}, not {uri}: resume "
                         f"with --tracking-uri {handle.tracking_uri}")
    if handle.experiment != args.experiment:
        raise UsageError(f"--resume: the run of {directory} is in experiment {handle.experiment!r}, not "
                         f"{args.experiment!r}: resume with --experiment {handle.experiment}")
    return handle.run_id, None


def cmd_run(args: argparse.Namespace) -> int:
    from orchestrator.errors import writable_dir_problem
    from orchestrator.tracking.recorders import RunRecorder, run_exists
    from orchestrator.tracking.store import check_store, resolve_tracking_uri
    from workers.guards import Diverged
    from workers.trial import CHECKPOINT_FILE, Trial

    if args.resume and not args.checkpoint_dir:
        raise UsageError("--resume needs --checkpoint-dir (where the checkpoint is)")
    cfg = trial_config_from_args(args)
    for warning in cfg.warnings:
        print(f"auxrl run: warning: {warning}", file=sys.stderr)
    uri = resolve_tracking_uri(args.tracking_uri)
    if problem := writable_dir_problem(cfg.checkpoint_dir):
        raise UsageError(f"--checkpoint-dir {cfg.checkpoint_dir}: {problem}")
    resume_run, supersedes = _run_handle(args, cfg, uri)
    try:
        trial = Trial(cfg)
    except Exception as err:  # env construction, device selection: bad input, nothing recorded
        raise UsageError(f"cannot build the trial: {err}") from None
    try:
        if args.resume:
            path = f"{cfg.checkpoint_dir}/{CHECKPOINT_FILE}"
            try:
                trial.load(path)
            except Exception as err:
                raise UsageError(f"--resume: cannot read the checkpoint {path} ({type(err).__name__}: "
                                 f"{str(err)[:200]}): remove {cfg.checkpoint_dir} to start afresh") from None
            log.info("resumed from %s at step %d", path, trial.step)
        log.info("%s on %s, tracking in %s (experiment %r)", cfg.run_name, trial.device, uri, args.experiment)
        check_store(uri)
        if resume_run and not run_exists(uri, resume_run):
            raise UsageError(f"--resume: {uri} holds no run {resume_run} (the run of {cfg.checkpoint_dir}): resume "
                             f"with the store it was recorded in, or remove {cfg.checkpoint_dir} to start afresh")
        run = RunRecorder(cfg, tracking_uri=uri, experiment=args.experiment, handle_dir=cfg.checkpoint_dir,
                          resume_run=resume_run, supersedes=supersedes)
        if resume_run:
            log.info("continuing MLflow run %s", resume_run)
        run.describe(trial.run_params, trial.run_tags)

        def sink(step: int, metrics) -> None:
            run.log(step, metrics)
            if cfg.checkpoint_every and step % cfg.checkpoint_every == 0:
                run.flush()  # what precedes a checkpoint is in the store before it is written: a resume misses none

        try:
            curve = trial.run(sink, progress=not args.no_progress,
                              on_evaluation=lambda _trial, _evaluation: run.flush())
        except KeyboardInterrupt:
            run.finish("KILLED", "interrupted by the user")
            hint = f" (resume with --resume --checkpoint-dir {cfg.checkpoint_dir})" if cfg.checkpoint_dir else ""
            print(f"auxrl run: interrupted{hint}", file=sys.stderr)
            return 130
        except Diverged as err:
            run.diverged(err.step, str(err))
            print(f"auxrl run: trial failed: {err}", file=sys.stderr)
            return 1
        except Exception as err:
            reason = f"{type(err).__name__}: {err}"
            run.finish("FAILED", reason)
            print(f"auxrl run: trial failed: {reason}", file=sys.stderr)
            return 1
        run.finish("FINISHED")
    finally:
        trial.close()
    best = max(e.ret for e in curve)
    print(f"{cfg.run_name}: step-0 return {curve[0].ret:.1f}, best {best:.1f}, final {curve[-1].ret:.1f} "
          f"(MLflow run {run.run_id})")
    return 0


def cmd_submit(args: argparse.Namespace) -> int:
    from orchestrator.spec import load_spec

    spec = load_spec(args.spec)  # a SpecError is a UserError: one line, exit 2
    for warning in spec.warnings():
        print(f"auxrl submit: warning: {warning}", file=sys.stderr)
    if args.dry_run:
        from orchestrator.driver import print_dry_run

        print_dry_run(spec)
        return 0
    from orchestrator.driver import submit

    result = submit(spec, Path(args.spec).read_text(), address=args.address, tracking_uri=args.tracking_uri,
                    resume=args.resume, max_concurrent=args.max_concurrent, progress=not args.no_progress)
    if result.undelivered:
        print(f"auxrl submit: the tracking server did not take {result.undelivered} writes (saved with the grid); "
              f"once it answers, deliver them with:\n  auxrl submit {args.spec} --resume", file=sys.stderr)
        return 75  # EX_TEMPFAIL
    if result.interrupted:
        print(f"auxrl submit: interrupted with {result.finished} trials finished; resume with:\n"
              f"  auxrl submit {args.spec} --resume", file=sys.stderr)
        return 130
    already = " (finished earlier)" if result.already_finished else ""
    diverged = f" ({result.diverged} diverged)" if result.diverged else ""
    print(f"grid {spec.name}{already}: {result.finished} trials finished, {result.failed} failed{diverged} "
          f"(MLflow parent run {result.parent_run_id} in {redact(result.tracking_uri)})")
    if result.already_finished:
        print(f"nothing to run; to run it afresh, remove {result.experiment_path} (its MLflow runs stay)")
    uri = f" --tracking-uri {result.tracking_uri}" if args.tracking_uri else ""
    print(f"figures and tables:  auxrl report {spec.name}{uri}\n"
          f"browse the runs:     auxrl ui{uri}")
    return 1 if result.failed else 0


def cmd_report(args: argparse.Namespace) -> int:
    from orchestrator.tracking.readback import attach_artifacts, load_experiment

    formats = [f.strip().lower() for f in args.format.split(",") if f.strip()]
    bad = [f for f in formats if f not in ("png", "svg", "pdf")]
    if bad or not formats:
        raise UsageError(f"--format: choose from png, svg, pdf (got {args.format!r})")
    record = load_experiment(args.experiment, tracking_uri=args.tracking_uri)
    from dashboards.report import build, close, write

    report = build(record, smooth_k=args.smooth)
    out = Path(args.out or Path("reports") / args.experiment)
    written = write(report, out, formats=formats, title=f"auxrl report: {args.experiment}")
    close(report)
    for note in report.notes:
        print(f"note: {note}")
    print(f"wrote {len(written)} files to {out} (open {out / 'index.html'})")
    if record.parent_run_id and not args.no_attach:
        attach_artifacts(record.parent_run_id, out, tracking_uri=args.tracking_uri)
        print(f"attached to the grid's parent run {record.parent_run_id} under report/")
    return 0


def cmd_tune(args: argparse.Namespace) -> int:
    from orchestrator.spec import load_spec

    spec = load_spec(args.spec)  # a SpecError is a UserError: one line, exit 2
    if spec.tune is None:
        raise UsageError(f"{args.spec}: no tune: section (see experiments/tune_widths.yaml)")
    from orchestrator.tuning import cells, snippet, tune_spec

    if not cells(spec):
        raise UsageError(f"{args.spec}: grid.aux has no OFENet task (rwp, fsp, fsdp): nothing to tune")
    results = tune_spec(spec, Path(args.spec).read_text(), address=args.address, tracking_uri=args.tracking_uri,
                        resume=args.resume)
    from dashboards.tuning import study_figures
    from orchestrator.tracking.readback import log_figures

    for result in results:  # history and importances of each study, attached to its parent run
        log_figures(result.parent_run_id, study_figures(result.optuna_study), tracking_uri=args.tracking_uri)
    text = snippet(results)
    out = Path(args.out or f"{spec.name}.best.yaml")
    out.write_text(text)
    print(text)
    print(f"wrote {out}")
    return 0


def cmd_cluster(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from orchestrator.cluster.local import LocalCluster
    from orchestrator.cluster.services import ClusterError

    if args.action in ("start", "stop", "restart", "kill") and not args.service:
        raise UsageError(f"cluster {args.action} needs a SERVICE ({', '.join(SERVICES)})")
    given = {k: getattr(args, f"{k}_port") for k in ("postgres", "mlflow", "ray", "dashboard")}
    cluster = LocalCluster(args.root, head_cpus=args.head_cpus, worker_cpus=args.worker_cpus)
    if any(v is not None for v in given.values()):
        cluster.ports = replace(cluster.ports, **{k: v for k, v in given.items() if v is not None})
    try:
        if args.action == "up":
            cluster.up()
            print(f"MLflow UI and API  {cluster.tracking_uri} (user {cluster.secrets['MLFLOW_TRACKING_USERNAME']}, "
                  f"password in {cluster.local_env})\nRay dashboard      {cluster.dashboard_url}\n"
                  f"Ray address        {cluster.address} (token in {cluster.token_file})\n"
                  f"submit with:       eval \"$(scripts/local-cluster env --root {args.root})\"; auxrl submit SPEC\n"
                  f"stop with:         scripts/local-cluster down --root {args.root}")
        elif args.action == "down":
            cluster.down()
        elif args.action == "secrets":
            names = ", ".join(cluster.secrets)  # generates the missing ones
            print(f"the cluster's secrets ({names}) are in {cluster.local_env}")
        elif args.action == "env":
            import shlex

            status = cluster.status()
            stopped = [name for name, pid in status.items() if pid is None]
            if len(stopped) == len(status):  # on stderr too: `eval "$(...)"` shows nothing of stdout
                down = f"the local cluster at {args.root} is down: these exports point at nothing until " \
                       f"`scripts/local-cluster up --root {args.root}`"
                print(f"auxrl cluster env: note: {down}", file=sys.stderr)
                print(f"# note: {down}")
            elif stopped:
                print(f"# note: not running: {', '.join(stopped)} (start with: scripts/local-cluster up)")
            for key, value in cluster.driver_env().items():
                print(f"export {key}={shlex.quote(value)}")
        elif args.action == "status":
            for name, pid in cluster.status().items():
                print(f"{name:<11} {'running (pid ' + str(pid) + ')' if pid else 'stopped'}")
        elif args.action == "start":
            cluster.start(args.service)
        elif args.action == "restart":
            cluster.restart(args.service)
        else:
            cluster.stop(args.service, kill=args.action == "kill")
    except ClusterError as err:
        raise UsageError(str(err)) from None
    return 0


def cmd_ui(args: argparse.Namespace) -> int:
    from orchestrator.browse import UI_WORKERS, experiment_links, start_ui
    from orchestrator.tracking.store import resolve_tracking_uri

    uri = resolve_tracking_uri(args.tracking_uri)
    served = uri.startswith(("http://", "https://"))
    base = uri.rstrip("/") if served else f"http://{args.host}:{args.port}"
    links = experiment_links(uri, base)  # also creates a new SQLite store safely before the UI opens it
    proc = None if served else start_ui(uri, host=args.host, port=args.port)
    print(f"MLflow UI on {base}" + (" (the tracking server's own)" if served else
                                     f" ({UI_WORKERS} worker; Ctrl-C stops it)"))
    if not links:
        print("  no experiments yet: run a grid (auxrl submit SPEC) or a trial (auxrl run ...)")
    for link in links:
        print(f"  {link.name:<24} {link.url}")
    if proc is None:
        return 0
    try:
        return proc.wait()
    except KeyboardInterrupt:
        proc.terminate()
        proc.wait(timeout=10)
        return 0


def cmd_status(args: argparse.Namespace) -> int:
    import time

    from dashboards.status import grid_status, render
    from orchestrator.tracking.readback import load_experiment

    while True:
        status = grid_status(load_experiment(args.grid, tracking_uri=args.tracking_uri, allow_empty=True))
        text = render(status)
        if args.watch is None:
            print(text)
            return 0
        stamp = time.strftime("%H:%M:%S")
        print(f"\033[H\033[J{text}\n(refreshed {stamp}, every {args.watch} s; Ctrl-C stops)", flush=True)
        if status.done:
            return 0
        try:
            time.sleep(args.watch)
        except KeyboardInterrupt:
            return 0


def cmd_envs(args: argparse.Namespace) -> int:
    import textwrap

    from workers.envs import PAPER_ALIASES, PRESETS, catalogue

    aliases = {new: old for old, new in PAPER_ALIASES.items()}
    print("The paper's environments (Table 1 presets; the paper's ids work as aliases):\n")
    print(f"  {'env':<20} {'paper id':<20} {'OFENet':<8} {'warm-up':>7}  {'predicted':<10} score")
    for env_id, p in PRESETS.items():
        print(f"  {env_id:<20} {aliases.get(env_id, env_id):<20} {f'{p.layers} x {p.units}':<8} "
              f"{p.warmup_steps:>7}  {p.target_dim or 'all'!s:<10} {p.score}")
    entries = catalogue()
    usable = [e for e in entries if e.usable and e.env_id not in PRESETS]
    print(f"\nOther ids TD3/SAC can run ({len(usable)}, continuous actions; OFENet 8 x 30, warm-up 10,000):")
    for family in sorted({e.family for e in usable}):
        ids = " ".join(e.env_id for e in usable if e.family == family)
        print(f"\n  {family}:")
        print(textwrap.fill(ids, width=100, initial_indent="    ", subsequent_indent="    "))
    discrete = [e.env_id for e in entries if e.why_not == "discrete actions"]
    unbuildable = [e.env_id for e in entries if e.why_not.startswith("cannot")]
    refused = (f"Refused: {len(discrete)} ids with discrete actions (TD3 and SAC act in a continuous Box), e.g. "
               f"{', '.join(discrete[:4])}; {len(unbuildable)} that cannot be built here (mujoco-py -v2/-v3 ids, "
               f"Box2D without its package), e.g. {', '.join(unbuildable[:4])}.")
    print("\n" + textwrap.fill(refused, width=100))
    return 0


def _redacting(record: logging.LogRecord) -> bool:
    record.msg, record.args = redact(record.getMessage()), None
    return True


def main(argv: Sequence[str] | None = None) -> int:
    from orchestrator.ray_runtime import configure_environment

    configure_environment()
    logging.basicConfig(level=logging.INFO, format="auxrl: %(message)s")
    for handler in logging.getLogger().handlers:  # no log line prints a password of a tracking URI
        handler.addFilter(_redacting)
    for noisy in ("alembic", "mlflow"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    # urllib3 warns at each retry of a request to a down tracking server; the recorder reports outages.
    logging.getLogger("urllib3").setLevel(logging.ERROR)
    args = build_parser().parse_args(argv)
    try:
        return args.handler(args)
    except UserError as err:
        print(f"auxrl {args.command}: error: {bounded(str(err))}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
