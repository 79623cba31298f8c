"""The one base class of the errors a user can cause (bad file, impossible config).

The CLI turns any :class:`PosenoiseError` into one line on stderr and exit status 2; every other
exception is a bug and keeps its traceback. Each module raises its own subclass.
"""


class PosenoiseError(Exception):
    """An error in the user's input: a malformed file, an impossible option or configuration."""
