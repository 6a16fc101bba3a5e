"""The toolkit's error for bad input, shared by the readers and the command-line tools."""

from __future__ import annotations

import os
from pathlib import Path


class InputError(ValueError):
    """A file or an option that cannot be used as given.

    The command-line tools report it in one line, ``<cli>: error: <what>, <file>``,
    and exit with status 2. Library callers can catch it as a ``ValueError``.

    Parameters
    ----------
    what : str
        What is wrong, in a few words.
    path : path-like, optional
        The file (or folder) at fault.
    """

    def __init__(self, what: str, path: "str | os.PathLike[str] | None" = None) -> None:
        self.what = what
        self.path = None if path is None else Path(path)
        super().__init__(what if path is None else f"{what}, {path}")


def one_line(error: BaseException) -> str:
    """An error's message on one line (its type's name when it has none), as the tools print it."""
    return " ".join(str(error).split()) or type(error).__name__
