"""Joining Ray from a driver: the environment Tune runs in here, ``init_ray``, and the clean-up of what
a killed driver's local Ray left behind."""

from __future__ import annotations

import contextlib
import logging
import os
import re
import signal
import sys
import threading
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger("auxrl")


def configure_environment() -> None:
    """Settings read by Ray Tune and MLflow when a grid runs (set once, before Tune builds its loop;
    a user's own values win)."""
    os.environ.setdefault("TUNE_DISABLE_AUTO_CALLBACK_LOGGERS", "1")  # MLflow is our logger; no CSV/TB files
    # Tune's newer output engine prints its configuration box and "View detailed results here: <its storage>" even
    # at verbose=0 (ray/tune/experimental/output.py: experiment_started), pointing away from MLflow; the older
    # engine at verbose=0 prints nothing. auxrl's own progress bar and lines say what runs and where it is recorded.
    os.environ.setdefault("RAY_AIR_NEW_OUTPUT", "0")
    # Trials checkpoint at every evaluation by design; Tune's warning about frequent snapshots is noise here.
    os.environ.setdefault("TUNE_WARN_EXCESSIVE_EXPERIMENT_CHECKPOINT_SYNC_THRESHOLD_S", "0")
    # MLflow prints a "View run ... at" line (and reads the run back) at every run's end on a server.
    os.environ.setdefault("MLFLOW_SUPPRESS_PRINTING_URL_TO_STDOUT", "true")
    # MLflow draws a progress bar for every artifact download (the spec a report reads): third-party noise.
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    # With Tune's file loggers off, its result analysis warns that it found no result files.
    logging.getLogger("ray.tune.analysis.experiment_analysis").setLevel(logging.ERROR)
    # Tune logs each failed attempt of a trial with the remote traceback; the driver's callback says the
    # same in one line ("trial KEY failed (reason); retrying") and the traceback stays in the trial's error.txt.
    controller = logging.getLogger("ray.tune.execution.tune_controller")
    if not any(isinstance(f, _TrialFailureTraceback) for f in controller.filters):
        controller.addFilter(_TrialFailureTraceback())


class _TrialFailureTraceback(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith("Trial task failed for trial")


# A local Ray's own processes (raylet, agents, every worker) otherwise collect and export metrics for a
# dashboard auxrl does not start: 0.5 CPU s a minute idle on the 2-core EPYC, more as trials come and go
# (docs/performance.md, "A grid of small trials against its ideal").
LOCAL_SYSTEM_CONFIG = {"enable_metrics_collection": False}


def init_ray(address: str | None = None, *, plugins: list[str] | tuple[str, ...] = (), **kwargs) -> None:
    """Join ``address`` (else $RAY_ADDRESS, else start a local Ray) unless Ray is already up, shipping the
    ``plugins``' code with the job (runtime_env py_modules: every worker of a cluster imports them, not only
    the driver's machine).

    A cluster that refuses this driver (token authentication, nothing listening) is a UserError.
    """
    import ray

    from orchestrator.rules.errors import UserError, first_line

    configure_environment()
    if ray.is_initialized():
        return
    stop_strays()
    address = address or os.environ.get("RAY_ADDRESS") or None
    if plugins:
        from workers.plugins import load_plugins

        env = dict(kwargs.pop("runtime_env", None) or {})
        shipped = [str(plugin.source) for plugin in load_plugins(plugins)]
        env["py_modules"] = list(dict.fromkeys([*env.get("py_modules", []), *shipped]))
        kwargs["runtime_env"] = env
    if address is None:  # a Ray this driver starts: nothing reads its metrics (no dashboard), so none are kept
        kwargs["_system_config"] = {**LOCAL_SYSTEM_CONFIG, **kwargs.get("_system_config", {})}
    # ray.init puts its own SIGTERM handler in (sys.exit(15)) over the caller's: a grid stopped by SIGTERM (a
    # batch scheduler's time limit, `kill`) then died with its runs left RUNNING. The caller's go back after it.
    handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGHUP)} \
        if threading.current_thread() is threading.main_thread() else {}
    try:
        with cpp_info_left_out():
            ray.init(address=address, include_dashboard=False, log_to_driver=False, logging_level=logging.WARNING,
                     **kwargs)
    except ray.exceptions.AuthenticationError as err:
        token = os.environ.get("RAY_AUTH_TOKEN_PATH") or ("$RAY_AUTH_TOKEN" if os.environ.get("RAY_AUTH_TOKEN")
                                                          else "~/.ray/auth_token")
        raise UserError(f"the Ray cluster at {address} refused this driver's token ({token}): use the cluster's "
                        f"token (for the local cluster: eval \"$(scripts/local-cluster env)\"); "
                        f"{first_line(err, 120)}") from None
    except ConnectionError as err:
        raise UserError(f"cannot join the Ray cluster at {address}: {first_line(err)}") from None
    finally:
        for sig, handler in handlers.items():
            if handler is not None:
                signal.signal(sig, handler)


CPP_INFO = re.compile(rb"^\[[0-9 :,.-]+ I \d+ \d+\] ")  # Ray's C++ core at INFO: "[date time I pid tid] ..."


@contextlib.contextmanager
def cpp_info_left_out():
    """While Ray starts, the INFO lines its C++ core writes to this process's stderr are left out ("Generated new
    authentication token and saved to ~/.ray/auth_token" on a new machine; RAY_BACKEND_LOG_LEVEL would print a
    line of its own saying so); every other line, its warnings and errors, goes through once it has started."""
    import tempfile

    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as caught:
        os.dup2(caught.fileno(), 2)
        try:
            yield
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
            caught.seek(0)
            kept = b"".join(line for line in caught if not CPP_INFO.match(line))
            if kept:
                os.write(2, kept)


@dataclass(frozen=True)
class Stray:
    """A process of a local Ray session whose driver is dead, left running under PID 1."""

    pid: int
    name: str  # ray::DashboardAgent, ray::RuntimeEnvAgent, ...
    session: str  # session_<date>_<driver pid>

    @property
    def driver_pid(self) -> int:
        return int(self.session.rsplit("_", 1)[-1])


_SESSION = re.compile(r"/(session_\d{4}-\d{2}-\d{2}_\d{2}-\d{2}-\d{2}_\d+_(\d+))/")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def strays() -> list[Stray]:
    """This user's Ray processes that outlived their session: ``ray::`` processes re-parented to PID 1
    of a session whose driver (the pid that names the session directory: the process that started the
    local Ray) is gone and whose raylet and GCS are gone too. A live cluster's processes (a raylet or GCS
    of their session runs: ``ray start`` exits once it started them) are never listed. Ray's agents stay
    behind so when a driver is SIGKILLed, and ignore SIGTERM. Linux only (/proc); elsewhere none are found."""
    candidates, live = [], set()
    for proc in Path("/proc").glob("[0-9]*"):
        try:
            if proc.stat().st_uid != os.getuid():
                continue
            args = (proc / "cmdline").read_bytes().split(b"\0")
            name = args[0].decode(errors="replace").strip()
            if name.endswith(("/raylet", "/gcs_server")):  # a session that still runs
                live.update(m.group(1) for m in _SESSION.finditer(b" ".join(args).decode(errors="replace") + "/"))
                continue
            if not name.startswith("ray::"):
                continue
            status = (proc / "status").read_text()
            if re.search(r"^PPid:\s*1$", status, re.M) is None or re.search(r"^State:\s*Z", status, re.M):
                continue
            links = " ".join(os.readlink(fd) for fd in (proc / "fd").iterdir() if fd.is_symlink())
        except OSError:  # gone meanwhile, or not readable: not ours to touch
            continue
        if session := _SESSION.search(links + "/"):
            candidates.append(Stray(pid=int(proc.name), name=name, session=session.group(1)))
    return [c for c in candidates if c.session not in live and not _alive(c.driver_pid)]


def stop_strays() -> None:
    """SIGKILL the processes a killed driver's local Ray left behind (``strays``; SIGTERM does not stop
    them), each session said in one line; where that is not allowed, say how."""
    left = strays()
    for session in sorted({s.session for s in left}):
        procs = [s for s in left if s.session == session]
        stopped, refused = [], []
        for proc in procs:
            try:
                os.kill(proc.pid, signal.SIGKILL)
                stopped.append(proc)
            except ProcessLookupError:
                pass
            except PermissionError:
                refused.append(proc)
        what = ", ".join(f"{p.name.removeprefix('ray::')} {p.pid}" for p in stopped)
        if stopped:
            log.warning("stopped %d processes that Ray session %s left behind when its driver (pid %d) was killed: "
                        "%s", len(stopped), session, procs[0].driver_pid, what)
        if refused:
            log.warning("Ray session %s (driver pid %d, killed) left processes this user cannot stop; stop them "
                        "with: kill -9 %s", session, procs[0].driver_pid, " ".join(str(p.pid) for p in refused))
