"""The ``auxrl`` command line, one module per command (``commands.main`` holds the parser)."""
