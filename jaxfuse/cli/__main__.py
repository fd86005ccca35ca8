"""``python -m jaxfuse.cli``."""

import sys

from . import main

sys.exit(main())
