"""``python -m fowljax``: the same as the ``fowljax`` command."""

import sys

from .cli import console

sys.exit(console())
