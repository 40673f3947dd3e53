"""``python -m vsplam.tools.cli``: the ``vsplam`` command."""

import sys

from vsplam.tools.cli import main

sys.exit(main())
