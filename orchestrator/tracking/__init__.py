"""Tracking in MLflow: the only package that imports mlflow. One job a module:

- ``store``: the tracking URI, a store's client (SQLite made once, under a lock), a trial run's
  tags and dotted params, the store's errors as one line;
- ``outbox``: writes in order through outages, journaled on disk as versioned JSON lines;
- ``grid``: ``GridRecorder``, the grid's parent and trial runs, written from the driver;
- ``recorders``: ``StudyRecorder`` (``auxrl tune``) and ``RunRecorder`` (``auxrl run``);
- ``readback``: what the dashboards and the tuner read back (runs, curves, expected counts).

Scoring (SE80, normalised max return) is not here: ``orchestrator.scoring`` is pure.
"""
