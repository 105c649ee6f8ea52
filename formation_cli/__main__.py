"""``python -m formation_cli ...``: the same as the ``formation-env`` command."""

import sys

from . import main

sys.exit(main())
