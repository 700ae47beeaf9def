"""``python -m nmr6d``: the ``nmr6d`` command line (:mod:`nmr6d.cli`)."""

import sys

from nmr6d.cli import main

sys.exit(main())
