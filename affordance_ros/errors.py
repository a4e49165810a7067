"""The one base of every error a user can cause (bad file, option, message, parameter).

The command line and the node catch :class:`AffordanceError` alone and print it as one
line; each subpackage's error class derives from it, keeping ``ValueError`` or
``RuntimeError`` as a second base where callers catch those.
"""

from __future__ import annotations

from collections.abc import Sequence


class AffordanceError(Exception):
    """An error whose message is one line naming what failed and where.

    Whitespace (including the newlines of wrapped library errors, such as OpenCV's) is
    collapsed, so the message prints as one line however it was built.
    """

    def __init__(self, message: object = "") -> None:
        super().__init__(" ".join(str(message).split()))


def some(names: Sequence[str], shown: int = 5) -> str:
    """``a, b, c, d, e and 4 more``: a list of names short enough for a one-line message."""
    more = f" and {len(names) - shown} more" if len(names) > shown else ""
    return ", ".join(names[:shown]) + more
