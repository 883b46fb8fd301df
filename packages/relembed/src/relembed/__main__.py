"""``python -m relembed``."""

import sys

from relembed.cli import main

sys.exit(main())
