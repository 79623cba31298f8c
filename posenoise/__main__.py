"""``python -m posenoise`` (and ``torchrun ... -m posenoise``): the ``posenoise`` command."""

import sys

from posenoise.cli import console

if __name__ == "__main__":
    sys.exit(console())
