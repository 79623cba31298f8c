"""``python -m posenoise.cli``."""

import sys

from posenoise.cli import main

sys.exit(main())
