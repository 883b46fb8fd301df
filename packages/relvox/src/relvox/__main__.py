"""``python -m relvox``."""

import sys

from relvox.cli import main

sys.exit(main())
