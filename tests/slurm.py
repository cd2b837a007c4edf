"""A real single-node Slurm for the job-array tests: Debian's slurm-wlm (22.05) and munge, started here as
plain processes (no systemd in the container) and stopped afterwards, so a grid's shards run as a real
``sbatch --array`` would run them on a cluster.

``slurm_cluster(root)`` writes a slurm.conf under ``root`` naming this host (``slurmd -C``'s own line: its
CPUs, sockets and memory, so slurmd does not drain itself for a mismatch), starts a munged with its own key
(``AuthInfo=socket=`` points Slurm at it, never the system's), then slurmctld and slurmd in the foreground
(``-D``) on ports chosen free, and yields a ``Cluster`` once ``sinfo`` shows the node idle. Plugins are the
ones a container allows: ``proctrack/linuxproc`` and ``task/none`` (cgroups are not delegated here), no
accounting database (``sacct`` answers "accounting storage is disabled": job states come from
``scontrol``, which keeps finished jobs for MinJobAge, 300 s). On exit it cancels what is queued, stops the
daemons it started by process group, then ends any process that still carries this cluster's SLURM_CONF
(slurmstepd, job scripts): nothing is left running.

The munge socket lives in a short directory of its own under /tmp: munged refuses a socket whose every
parent is not world-executable (pytest's /tmp/pytest-of-root is 0700), and a Unix socket's path has a
108-byte limit that a test's tmp_path can pass.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import signal
import socket
import subprocess
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

BINARIES = ("munged", "slurmctld", "slurmd", "sbatch", "squeue", "sinfo", "scontrol", "scancel")
INSTALL = "apt-get install -y slurm-wlm munge"


class NoSlurm(Exception):
    """Slurm cannot be started here (the reason is the message)."""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Cluster:
    root: Path
    env: dict[str, str]  # this process's environment with SLURM_CONF: pass it to every Slurm command

    def run(self, *argv: str, timeout: float = 30, check: bool = True) -> subprocess.CompletedProcess:
        done = subprocess.run(argv, env=self.env, capture_output=True, text=True, timeout=timeout)
        if check and done.returncode != 0:
            raise AssertionError(f"{' '.join(argv)} exited {done.returncode}: {(done.stderr or done.stdout)[-2000:]}")
        return done

    def sbatch(self, script: str | Path, *args: str) -> str:
        """Submits ``script`` (a file, or a script's text, written under root) and returns the job's id."""
        if not isinstance(script, Path):
            path = Path(tempfile.mkstemp(prefix="job.", suffix=".sh", dir=self.root)[1])
            path.write_text(script)
            script = path
        return self.run("sbatch", "--parsable", *args, str(script)).stdout.strip().split(";")[0]

    def wait(self, job_id: str, timeout: float = 120) -> dict[str, str]:
        """Waits until ``squeue`` no longer lists the job (each of its array tasks), then returns each task's
        final state keyed by its array task id (the job's id for a job that is not an array)."""
        deadline = time.monotonic() + timeout
        while self.run("squeue", "-h", "-j", job_id, "-o", "%i", check=False).stdout.strip():
            if time.monotonic() > deadline:
                raise AssertionError(f"job {job_id} still queued after {timeout} s: "
                                     + self.run("squeue", check=False).stdout)
            time.sleep(0.5)
        acct = self.run("sacct", "-n", "-X", "-P", "-j", job_id, "-o", "JobID,State", check=False)
        if acct.returncode == 0 and "disabled" not in acct.stdout + acct.stderr and acct.stdout.strip():
            rows = (line.split("|") for line in acct.stdout.split())
            return {jid.split("_")[-1]: state.split()[0] for jid, state in rows}
        states = {}
        for line in self.run("scontrol", "-o", "show", "job", job_id).stdout.splitlines():
            fields = dict(re.findall(r"(\w+)=(\S*)", line))
            states[fields.get("ArrayTaskId", fields["JobId"])] = fields["JobState"]
        return states


def _config(root: Path, sock: Path) -> str:
    node = subprocess.run(["slurmd", "-C"], capture_output=True, text=True, timeout=30).stdout.splitlines()[0]
    host = re.search(r"NodeName=(\S+)", node).group(1)
    return "\n".join([
        "ClusterName=auxrltest", f"SlurmctldHost={host}", "SlurmUser=root", "SlurmdUser=root",
        f"SlurmctldPort={_free_port()}", f"SlurmdPort={_free_port()}",
        "AuthType=auth/munge", "CredType=cred/munge", f"AuthInfo=socket={sock}",
        f"StateSaveLocation={root}/state", f"SlurmdSpoolDir={root}/spool",
        f"SlurmctldPidFile={root}/slurmctld.pid", f"SlurmdPidFile={root}/slurmd.pid",
        f"SlurmctldLogFile={root}/log/slurmctld.log", f"SlurmdLogFile={root}/log/slurmd.log",
        "ProctrackType=proctrack/linuxproc", "TaskPlugin=task/none", "JobAcctGatherType=jobacct_gather/none",
        "AccountingStorageType=accounting_storage/none", "SelectType=select/cons_tres",
        "SelectTypeParameters=CR_Core", "MpiDefault=none", "ReturnToService=2", "MailProg=/bin/true",
        f"{node} State=UNKNOWN", f"PartitionName=debug Nodes={host} Default=YES MaxTime=INFINITE State=UP", ""])


def _ours(conf: Path) -> list[int]:
    """Processes whose environment names this cluster's slurm.conf: what the daemons and jobs started."""
    marker, pids = f"SLURM_CONF={conf}".encode(), []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit() and int(entry.name) != os.getpid():
            with contextlib.suppress(OSError):
                if marker in (entry / "environ").read_bytes().split(b"\0"):
                    pids.append(int(entry.name))
    return pids


def _stop(procs: list[subprocess.Popen]) -> None:
    for proc in reversed(procs):  # slurmd, slurmctld, then munged
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)


@contextlib.contextmanager
def slurm_cluster(root: Path) -> Iterator[Cluster]:
    missing = [b for b in BINARIES if shutil.which(b) is None]
    if missing:
        raise NoSlurm(f"{', '.join(missing)} not installed (Debian: {INSTALL})")
    if os.geteuid() != 0:
        raise NoSlurm("starting munged, slurmctld and slurmd as SlurmUser=root needs root")
    root = Path(root).resolve()
    for sub in ("state", "spool", "log", "munge"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    (root / "munge").chmod(0o700)
    key = root / "munge" / "munge.key"
    key.write_bytes(os.urandom(1024))
    key.chmod(0o400)
    sockdir = Path(tempfile.mkdtemp(prefix="auxrl-munge."))
    sockdir.chmod(0o755)
    sock = sockdir / "munge.sock"
    conf = root / "slurm.conf"
    conf.write_text(_config(root, sock))
    cluster = Cluster(root, {**os.environ, "SLURM_CONF": str(conf)})
    procs: list[subprocess.Popen] = []
    logs = []

    def start(name: str, *argv: str) -> None:
        logs.append(open(root / "log" / f"{name}.out", "ab"))  # noqa: SIM115 (closed in finally)
        procs.append(subprocess.Popen(argv, env=cluster.env, stdout=logs[-1], stderr=subprocess.STDOUT,
                                      start_new_session=True))

    try:
        start("munged", "munged", "-F", f"--key-file={key}", f"--socket={sock}",
              f"--pid-file={root}/munge/munged.pid", f"--seed-file={root}/munge/seed",
              f"--log-file={root}/log/munged.log")
        deadline = time.monotonic() + 20
        while not sock.exists():
            if procs[0].poll() is not None or time.monotonic() > deadline:
                raise NoSlurm(f"munged did not start: {(root / 'log' / 'munged.out').read_text()[-500:]}")
            time.sleep(0.2)
        start("slurmctld", "slurmctld", "-D", "-f", str(conf))
        start("slurmd", "slurmd", "-D", "-f", str(conf))
        deadline = time.monotonic() + 60
        while cluster.run("sinfo", "-h", "-N", "-o", "%T", check=False).stdout.strip() != "idle":
            dead = [p.args[0] for p in procs if p.poll() is not None]
            if dead or time.monotonic() > deadline:
                why = f"{', '.join(dead)} exited" if dead else "the node is not idle after 60 s"
                tail = " / ".join((root / "log" / "slurmctld.out").read_text(errors="replace").splitlines()[-3:])
                raise NoSlurm(f"Slurm did not start: {why} ({tail})")
            time.sleep(0.5)
        yield cluster
    finally:
        with contextlib.suppress(subprocess.TimeoutExpired):  # a hung slurmctld: the kills below still run
            if len(procs) > 1:
                cluster.run("scancel", "--full", "-u", "root", check=False)
                deadline = time.monotonic() + 10  # let slurmd end the cancelled steps before it stops
                while cluster.run("squeue", "-h", check=False).stdout.strip() and time.monotonic() < deadline:
                    time.sleep(0.5)
        _stop(procs)
        for pid in _ours(conf):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        for log in logs:
            log.close()
        shutil.rmtree(sockdir, ignore_errors=True)


@pytest.fixture(name="cluster")
def slurm_fixture(tmp_path):
    """A started single-node Slurm for one test, skipped (with the reason) where it cannot start."""
    try:
        with slurm_cluster(tmp_path / "slurm") as started:
            yield started
    except NoSlurm as err:
        pytest.skip(f"no Slurm here: {err}")
