"""Figures of an Optuna study (``auxrl tune``): its optimisation history and parameter importances."""

from __future__ import annotations

import warnings
from typing import Any

import matplotlib

matplotlib.use("Agg")


def study_figures(study: Any) -> dict[str, Any]:
    """name -> matplotlib figure, or name -> why it could not be drawn (importances need at least
    two complete trials with varying parameters)."""
    from optuna.exceptions import ExperimentalWarning
    from optuna.visualization import matplotlib as ovm

    warnings.filterwarnings("ignore", category=ExperimentalWarning)
    out: dict[str, Any] = {}
    for name, draw in (("optimization_history", ovm.plot_optimization_history),
                       ("param_importances", ovm.plot_param_importances)):
        try:
            out[name] = draw(study).figure
        except Exception as err:
            out[name] = str(err)
    return out
