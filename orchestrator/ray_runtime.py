"""Joining Ray from a driver: the environment Tune runs in here, and ``init_ray``."""

from __future__ import annotations

import logging
import os


def configure_environment() -> None:
    """Settings read by Ray Tune and MLflow when a grid runs (set once, before Tune builds its loop;
    a user's own values win)."""
    os.environ.setdefault("TUNE_DISABLE_AUTO_CALLBACK_LOGGERS", "1")  # MLflow is our logger; no CSV/TB files
    os.environ.setdefault("RAY_AIR_NEW_OUTPUT", "1")
    # Trials checkpoint at every evaluation by design; Tune's warning about frequent snapshots is noise here.
    os.environ.setdefault("TUNE_WARN_EXCESSIVE_EXPERIMENT_CHECKPOINT_SYNC_THRESHOLD_S", "0")
    # MLflow prints a "View run ... at" line (and reads the run back) at every run's end on a server.
    os.environ.setdefault("MLFLOW_SUPPRESS_PRINTING_URL_TO_STDOUT", "true")
    # MLflow draws a progress bar for every artifact download (the spec a report reads): third-party noise.
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    # With Tune's file loggers off, its result analysis warns that it found no result files.
    logging.getLogger("ray.tune.analysis.experiment_analysis").setLevel(logging.ERROR)


def init_ray(address: str | None = None, **kwargs) -> None:
    """Join ``address`` (else $RAY_ADDRESS, else start a local Ray) unless Ray is already up.

    A cluster that refuses this driver (token authentication, nothing listening) is a UserError.
    """
    import ray

    from orchestrator.errors import UserError, first_line

    configure_environment()
    if ray.is_initialized():
        return
    address = address or os.environ.get("RAY_ADDRESS") or None
    try:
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
