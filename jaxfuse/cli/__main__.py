"""``python -m jaxfuse.cli``: the same as the ``jaxfuse`` console script."""

import sys

from . import main

sys.exit(main())
