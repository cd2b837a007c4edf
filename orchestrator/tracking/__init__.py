"""Tracking in MLflow: the only package that imports mlflow. One job a module:

- ``schema``: every tag, run kind, run status and machine param auxrl writes and reads, said once (imports
  nothing: the scorer and the dashboards import it too);
- ``store``: the tracking URI, a store's client (SQLite made once, under a lock), a trial run's
  tags and dotted params, the store's errors as one line;
- ``outbox``: writes in order through outages, journaled on disk as versioned JSON lines;
- ``grid``: ``GridRecorder``, the grid's parent and trial runs, written from the driver; ``trial_state``: what
  it knows of each trial's run; ``grid_summary``: the grid's scored rows (``summary.csv``);
- ``recorders``: ``StudyRecorder`` (``auxrl tune``) and ``RunRecorder`` (``auxrl run``);
- ``counting``: which run of a trial counts (the tag ``auxrl.counted``);
- ``views``: MLflow's task views and addresses;
- ``readback``: what the dashboards and the tuner read back (runs, curves, expected counts).

Scoring (SE80, normalised max return) is not here: ``orchestrator.rules.scoring`` is pure.
"""
