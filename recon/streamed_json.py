"""Reading a JSON object whose one list member is too long to hold: a 10,000-frame ``transforms.json``.

:func:`json.load` holds the whole text and every parsed object at once.
Here the file is read in chunks, and the items of one list member are
parsed one at a time; each value is decoded by :mod:`json` itself
(``raw_decode``), so values, ``NaN`` and error messages are the standard
library's. Only the top level's structure (``{``, keys, ``:``, ``,``, and
the streamed list's brackets) is scanned here: no maintained streaming JSON
parser is installable in this environment (``ijson`` is not in its
registry). A top-level key that appears twice is refused, where
:func:`json.load` would keep the last one silently.

    members, count = read_json_members(path, "frames")   # one pass, the frames parsed and dropped
    for frame in iter_json_items(path, "frames"):         # a second pass, one frame at a time
        ...
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator

#: Characters read at a time; a value longer than this is read in growing chunks until it is whole.
CHUNK_CHARS = 1 << 16

_WHITESPACE = " \t\n\r"
_NUMBER_CHARS = "0123456789.eE+-"


def read_json_members(path: "str | os.PathLike[str]", streamed: str) -> tuple[dict, int | None]:
    """The members of a JSON file's top-level object except the list ``streamed``, and its item count.

    Returns
    -------
    members : dict
        Every member in file order; ``streamed`` is among them only when its value is not a list.
    count : int or None
        How many items the list ``streamed`` holds (None: no such member, or not a list).

    Raises
    ------
    ValueError
        Not JSON, not an object at the top, or a top-level key twice. ``UnicodeDecodeError`` (a
        ``ValueError``) for a file that is not UTF-8.
    """
    members: dict = {}
    count = None
    for name, value, kind in _top_level(path, streamed):
        if kind == "member":
            members[name] = value
        else:
            count = 0 if kind == "list" else count + 1
    return members, count


def iter_json_items(path: "str | os.PathLike[str]", streamed: str) -> Iterator:
    """The items of the top-level list member ``streamed`` of a JSON file, parsed one at a time.

    Nothing is yielded when there is no such list. The whole file is checked as it is read, so a
    damaged end raises :class:`ValueError` after the items before it.
    """
    for _, value, kind in _top_level(path, streamed):
        if kind == "item":
            yield value


def _top_level(path, streamed: str) -> Iterator[tuple[str, object, str]]:
    """(key, value, "member") for each top-level member; the list ``streamed`` comes as
    (key, None, "list"), then (key, item, "item") for each of its items."""
    with open(path, encoding="utf-8", newline="") as stream:  # the text as written: no newline translation
        text = _Text(stream)
        text.expect("{")
        seen: set[str] = set()
        if text.peek() == "}":
            text.expect("}")
        else:
            while True:
                name = text.value()
                if not isinstance(name, str):
                    raise text.error("expected a string key")
                if name in seen:
                    raise text.error(f"the key {name!r} appears twice")
                seen.add(name)
                text.expect(":")
                if name == streamed and text.peek() == "[":
                    yield name, None, "list"
                    yield from ((name, item, "item") for item in text.list_items())
                else:
                    yield name, text.value(), "member"
                if text.expect(",}") == "}":
                    break
        if text.peek() != "":
            raise text.error("extra data after the object")


class _Text:
    """A text stream read in chunks: whitespace skipped, one character expected, one value decoded."""

    def __init__(self, stream) -> None:
        self.stream = stream
        self.buffer = ""
        self.at = 0  # the next character's index in buffer
        self.dropped = 0  # characters before buffer, for positions in messages
        self.ended = False
        self.decoder = json.JSONDecoder()

    def _read_more(self) -> bool:
        """Append a chunk (at least as long as what is held, so a long value takes few re-reads)."""
        chunk = "" if self.ended else self.stream.read(max(CHUNK_CHARS, len(self.buffer) - self.at))
        if not chunk:
            self.ended = True
            return False
        self.dropped += self.at
        self.buffer, self.at = self.buffer[self.at :] + chunk, 0
        return True

    def peek(self) -> str:
        """The next character that is not whitespace ('' at the end of the file)."""
        while True:
            while self.at < len(self.buffer) and self.buffer[self.at] in _WHITESPACE:
                self.at += 1
            if self.at < len(self.buffer) or not self._read_more():
                return self.buffer[self.at : self.at + 1]

    def expect(self, allowed: str) -> str:
        char = self.peek()
        if not char or char not in allowed:
            raise self.error(f"expected {' or '.join(map(repr, allowed))}")
        self.at += 1
        return char

    def value(self):
        """The next JSON value, decoded by :mod:`json`; read further while it may go on past the chunk."""
        self.peek()
        while True:
            try:
                value, end = self.decoder.raw_decode(self.buffer, self.at)
            except json.JSONDecodeError as error:
                if self._read_more():
                    continue
                raise ValueError(f"{error.msg} at character {self.dropped + error.pos}") from None
            # A number can go on in the next chunk ("1." then "5"); any other value ends itself.
            if isinstance(value, (int, float)) and self._runs_to_end(end) and self._read_more():
                continue
            self.at = end
            return value

    def _runs_to_end(self, end: int) -> bool:
        """Whether only number characters follow ``end`` to the end of the buffer."""
        while end < len(self.buffer) and self.buffer[end] in _NUMBER_CHARS:
            end += 1
        return end == len(self.buffer)

    def list_items(self) -> Iterator:
        self.expect("[")
        if self.peek() == "]":
            self.expect("]")
            return
        while True:
            yield self.value()
            if self.expect(",]") == "]":
                return

    def error(self, message: str) -> ValueError:
        return ValueError(f"{message} at character {self.dropped + self.at}")
