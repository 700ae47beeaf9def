"""``python -m nmr6d.synth``: the ``nmr6d synth`` command."""

import sys

from .cli import main

sys.exit(main(sys.argv[1:]))
