"""``python -m posenoise.cli``."""

import sys

from posenoise.cli import console

sys.exit(console())
