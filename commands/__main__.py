"""``python -m commands``: the ``auxrl`` command line."""

import sys

from commands.main import main

sys.exit(main())
