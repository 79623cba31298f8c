"""posenoise: visual odometry and pose-noise robustness of embodied scene memory.

Layers (imports point one way): the core (``geometry``, ``metrics``, ``config``, ``paper``, ...) <-
``datasets`` <- ``noise`` <- ``vo`` <- ``emqa`` <- ``robustness`` <- ``sim2real`` <- ``cli``.
See docs/architecture.md; tests/test_architecture.py checks it.
"""

from importlib import metadata as _metadata

try:
    __version__ = _metadata.version("posenoise")
except _metadata.PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"
