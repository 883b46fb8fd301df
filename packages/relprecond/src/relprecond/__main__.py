"""``python -m relprecond``: the same as the ``relprecond`` command."""

import sys

from relprecond.cli import main

sys.exit(main())
