"""The one base class of the errors a user can cause (bad file, impossible config).

The CLI turns any :class:`PosenoiseError` into one line on stderr and exit status 2; every other
exception is a bug and keeps its traceback. Each module raises its own subclass.

Library messages never name a command-line flag: an error about one argument says which with
``param`` (the library parameter's name, e.g. ``"tours_dir"``), and the CLI puts the flag it maps
that parameter from in front of the message (``--tours``).
"""

from __future__ import annotations


class PosenoiseError(Exception):
    """An error in the user's input: a malformed file, an impossible option or configuration.

    Args:
        message: what was expected, what came, and how to fix it.
        param: the library parameter the error is about, if it is about one.
    """

    def __init__(self, message: str = "", *, param: str | None = None) -> None:
        super().__init__(message)
        self.param = param
