"""Schedules trials (Ray Tune) and records them (MLflow, tracking.py only)."""

import logging
import os

# Set before any module of this package imports ray.
os.environ.setdefault("TUNE_DISABLE_AUTO_CALLBACK_LOGGERS", "1")  # MLflow is our logger; no CSV/TB files
os.environ.setdefault("RAY_AIR_NEW_OUTPUT", "1")
# Trials checkpoint at every evaluation by design; Tune's warning about frequent snapshots is noise here.
os.environ.setdefault("TUNE_WARN_EXCESSIVE_EXPERIMENT_CHECKPOINT_SYNC_THRESHOLD_S", "0")
# MLflow prints a "View run ... at" line (and reads the run back) at every run's end on a server.
os.environ.setdefault("MLFLOW_SUPPRESS_PRINTING_URL_TO_STDOUT", "true")
# With Tune's file loggers off, its result analysis warns that it found no result files.
logging.getLogger("ray.tune.analysis.experiment_analysis").setLevel(logging.ERROR)


def http_ok(url: str, timeout: float = 2.0) -> bool:
    """Whether ``url`` answers 200 right now (one try, no retries): a service's health probe."""
    import urllib.request

    try:
        with urllib.request.urlopen(url, timeout=timeout) as response:
            return response.status == 200
    except OSError:
        return False


def init_ray(address: str | None = None, **kwargs) -> None:
    """Join ``address`` (else $RAY_ADDRESS, else start a local Ray) unless Ray is already up."""
    import ray

    if not ray.is_initialized():
        ray.init(address=address or os.environ.get("RAY_ADDRESS"), include_dashboard=False, log_to_driver=False,
                 logging_level=logging.WARNING, **kwargs)
