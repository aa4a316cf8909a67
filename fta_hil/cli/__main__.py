"""``python -m fta_hil.cli``: the same as the ``fta-hil`` command."""

import sys

from fta_hil.cli import main

sys.exit(main())
