"""Schedules trials (Ray Tune) and records them (MLflow: the tracking package only).

Packages and modules: ``spec`` (grid specs), ``driver`` (``auxrl submit``), ``tuning``
(``auxrl tune``), ``scoring`` (the one scorer), ``tracking/`` (MLflow), ``cluster/`` (the local
cluster), ``ray_runtime`` (joining Ray), ``run_flags`` and ``cli`` (the command line),
``costs`` (cost estimates), ``errors`` (one-line errors), ``trainable`` (the Tune trainable).
"""


def http_ok(url: str, timeout: float = 2.0) -> bool:
    """Whether ``url`` answers 200 right now (one try, no retries): a service's health probe."""
    import urllib.request

    try:
        with urllib.request.urlopen(url, timeout=timeout) as response:
            return response.status == 200
    except OSError:
        return False
