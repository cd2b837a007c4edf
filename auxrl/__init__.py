"""auxrl's Python API for notebooks: ``from auxrl import results`` (results.runs, results.curves, results.scores),
the numbers the report shows, as pandas DataFrames. The command line is the ``commands`` package."""
