"""Schedules trials (Ray Tune) and records them (MLflow: the tracking package only), in three floors.

- ``rules/`` (pure: no ray, no mlflow): what a spec says (``spec``, ``yaml_files``, ``tune_spec``,
  ``run_flags``), how a grid is priced, cut and scored (``costs``, ``shards``, ``scoring``), what its parts
  pass each other and write (``trial_messages``, ``state_files``), how a failure is said (``errors``) and a
  service probed (``http``).
- ``tracking/`` (the only mlflow imports) and ``cluster/`` (the local cluster), on ``rules/``.
- These modules, on all three: ``planning`` (the trial table, footprints, resource checks, ``--dry-run``),
  ``driver`` (``auxrl submit``), ``single_run`` (``auxrl run``), ``grid_state`` (the grid's record and
  whether it resumes), ``grid_callback`` (Tune -> MLflow), ``trainable`` (a trial on Tune),
  ``checkpoints``, ``tuning`` (``auxrl tune``), ``browse`` (``auxrl ui``), ``ray_runtime`` (joining Ray).

The command line is the ``commands`` package, above this one.
"""
