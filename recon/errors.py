"""The toolkit's error for bad input, shared by the readers and the command-line tools."""

from __future__ import annotations

import os
import reprlib
from pathlib import Path

#: The longest description an :class:`InputError` keeps whole.
MAX_WHAT_CHARS = 400


class InputError(ValueError):
    """A file or an option that cannot be used as given.

    The command-line tools report it in one line, ``<cli>: error: <what>, <file>``,
    and exit with status 2. Library callers can catch it as a ``ValueError``.

    Parameters
    ----------
    what : str
        What is wrong, in a few words. Longer than :data:`MAX_WHAT_CHARS` (a value quoted from a
        hostile file: a 5 MB camera model name), its middle is cut, so the line stays readable.
    path : path-like, optional
        The file (or folder) at fault, always given whole.
    """

    def __init__(self, what: str, path: "str | os.PathLike[str] | None" = None) -> None:
        if len(what) > MAX_WHAT_CHARS:
            keep = MAX_WHAT_CHARS // 2
            what = f"{what[:keep]} [... {len(what) - 2 * keep} characters ...] {what[-keep:]}"
        self.what = what
        self.path = None if path is None else Path(path)
        super().__init__(what if path is None else f"{what}, {path}")


def one_line(error: BaseException) -> str:
    """An error's message on one line (its type's name when it has none), as the tools print it."""
    return " ".join(str(error).split()) or type(error).__name__


def _short_repr() -> reprlib.Repr:
    short = reprlib.Repr()  # keyword arguments need Python 3.12
    short.maxlevel, short.maxdict, short.maxlist, short.maxtuple, short.maxset = 2, 4, 4, 4, 4
    short.maxstring, short.maxlong, short.maxother = 60, 40, 60
    return short


_SHOWN = _short_repr()


def shown(value) -> str:
    """A value quoted from a file, cut to a few dozen characters whatever its size or depth (a YAML alias bomb,
    a 10^20-digit number): messages quote what they refuse without formatting all of it."""
    return _SHOWN.repr(value)
