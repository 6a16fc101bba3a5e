"""Per-item records too many to hold, kept in an anonymous temporary file: a long video's frame tables.

A :class:`SpilledRecords` holds byte strings on disk and, in memory, only
where each one ends (8 bytes a record), so what a command keeps per frame
(its name, camera, written files) does not grow its memory with the number
of frames. The file is unlinked when made (``tempfile.TemporaryFile``), so
it goes with the process however the process ends.
"""

from __future__ import annotations

import io
import operator
import tempfile
import weakref
from array import array
from collections.abc import Callable, Hashable, Iterable, Iterator, Sequence


class SpilledRecords(Sequence):
    """Byte strings appended to an anonymous temporary file; ``records[i]`` reads one back.

    Parameters
    ----------
    records : iterable of bytes, optional
        The first records.

    Where no temporary folder is writable the same bytes are kept in memory.
    """

    def __init__(self, records: Iterable[bytes] = ()) -> None:
        try:
            self._file = tempfile.TemporaryFile()  # noqa: SIM115 (held open by the object; closed by close())
        except OSError:
            self._file = io.BytesIO()
        # Closed with the object, whenever it goes: a file dropped unclosed would warn (ResourceWarning).
        self._close = weakref.finalize(self, self._file.close)
        self._ends = array("Q")
        self._at_end = True  # the file position is at the end of the data (no seek before writing)
        self.extend(records)

    def append(self, record: bytes) -> None:
        if not self._at_end:
            self._file.seek(self._ends[-1] if self._ends else 0)
            self._at_end = True
        self._file.write(record)
        self._ends.append((self._ends[-1] if self._ends else 0) + len(record))

    def extend(self, records: Iterable[bytes]) -> None:
        for record in records:
            self.append(record)

    def __getitem__(self, index: int) -> bytes:
        index = operator.index(index)
        index = index + len(self) if index < 0 else index
        if not 0 <= index < len(self):
            raise IndexError(index)
        start = self._ends[index - 1] if index else 0
        self._file.seek(start)
        self._at_end = False
        return self._file.read(self._ends[index] - start)

    def __iter__(self) -> Iterator[bytes]:
        for index in range(len(self)):
            yield self[index]

    def __len__(self) -> int:
        return len(self._ends)

    def clear(self) -> None:
        self._file.seek(0)
        self._file.truncate()
        self._ends = array("Q")
        self._at_end = True

    def close(self) -> None:
        self._close()

    def __enter__(self) -> "SpilledRecords":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __reduce__(self):
        # The file cannot travel; its records can (to a worker process, or with a pickled export's file list).
        return type(self), (list(self),)

    def __repr__(self) -> str:
        return f"SpilledRecords({len(self)} records)"


def first_repeat(entries: "Callable[[], Iterable[tuple[Hashable, object]]]", hashes=None) -> tuple | None:
    """The first two items whose keys are equal, as (earlier, later), or None.

    Parameters
    ----------
    entries : callable
        ``entries()`` walks the (key, item) pairs afresh. "First" is by the later item.
    hashes : (N,) int64 ndarray, optional
        ``hash(key)`` of every entry, when the caller has them already (sorted in place); else one
        walk computes them. The pairs are walked (again) only when two hashes agree, keeping just
        the keys of those hashes.

    A long video's names or paths are checked holding 8 bytes each, not a set of them.
    """
    import numpy as np

    if hashes is None:
        hashes = np.fromiter((hash(key) for key, _ in entries()), np.int64)
    hashes.sort()
    repeated = set(hashes[1:][hashes[1:] == hashes[:-1]].tolist())
    if not repeated:
        return None
    earlier: dict = {}  # key -> the first item with it
    for key, item in entries():
        if hash(key) in repeated:
            if key in earlier:  # not a 64-bit hash collision
                return earlier[key], item
            earlier[key] = item
    return None
