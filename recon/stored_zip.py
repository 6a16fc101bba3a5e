"""A zip archive of stored (uncompressed) members whose central directory waits on disk, not in memory.

:mod:`zipfile` keeps a ``ZipInfo`` per member (some 340 bytes) until the
archive closes; MonoSDF's ``cameras.npz`` has two members a frame, so a long
video's would hold them all. Here each member's central-directory record
goes to a :class:`~recon.spill.SpilledRecords` as the member is written, and
is copied out at the end. The layout is the one ``np.savez`` writes through
:mod:`zipfile` (stored members, zip64 end records once there are 65,535 or
more), after PKWARE's APPNOTE.TXT §4.3. Members are dated 1980-01-01 00:00,
so the same members give the same bytes.
"""

from __future__ import annotations

import struct
import zlib
from typing import BinaryIO

from recon.spill import SpilledRecords

_LOCAL_HEADER = struct.Struct("<IHHHHHIIIHH")  # APPNOTE 4.3.7
_CENTRAL_HEADER = struct.Struct("<IHHHHHHIIIHHHHHII")  # 4.3.12
_END = struct.Struct("<IHHHHIIH")  # 4.3.16
_ZIP64_END = struct.Struct("<IQHHIIQQQQ")  # 4.3.14
_ZIP64_LOCATOR = struct.Struct("<IIQI")  # 4.3.15

_VERSION = 20  # 2.0: stored members
_VERSION_ZIP64 = 45  # 4.5: zip64 end records
_MADE_ON_UNIX = 3 << 8
_UTF8_NAME = 1 << 11  # general-purpose flag bit 11 (APPNOTE appendix D)
_DOS_DATE = (0 << 9) | (1 << 5) | 1  # 1980-01-01, the earliest DOS date
_FILE_MODE = 0o100644 << 16  # external attributes: a regular file, rw-r--r--
_LIMIT_32 = 0xFFFFFFFF


class StoredZipWriter:
    """Write a zip archive member by member into an open binary file.

    Use as a context manager; the central directory is written when the block ends without an
    error. Archives (or members) of 4 GiB and more are refused rather than written with zip64
    offsets, which nothing here needs.
    """

    def __init__(self, file: BinaryIO) -> None:
        self.file = file
        self.offset = 0
        self.directory = SpilledRecords()

    def add(self, name: str, data: bytes) -> None:
        """Append the member ``name`` holding ``data``, stored."""
        encoded = name.encode("utf-8")
        flags = 0 if encoded.isascii() else _UTF8_NAME
        crc, size = zlib.crc32(data), len(data)
        if self.offset + _LOCAL_HEADER.size + len(encoded) + size >= _LIMIT_32:
            raise ValueError(f"the archive would reach 4 GiB at {name!r}; not supported")
        header = (_VERSION, flags, 0, 0, _DOS_DATE, crc, size, size, len(encoded))
        self.file.write(_LOCAL_HEADER.pack(0x04034B50, *header, 0) + encoded)
        self.file.write(data)
        central = (_MADE_ON_UNIX | _VERSION, *header, 0, 0, 0, 0, _FILE_MODE, self.offset)
        self.directory.append(_CENTRAL_HEADER.pack(0x02014B50, *central) + encoded)
        self.offset += _LOCAL_HEADER.size + len(encoded) + size

    def finish(self) -> None:
        """Write the central directory and the end records."""
        start, count = self.offset, len(self.directory)
        for record in self.directory:
            self.file.write(record)
            self.offset += len(record)
        size = self.offset - start
        if self.offset >= _LIMIT_32:
            raise ValueError("the archive's directory would reach 4 GiB; not supported")
        if count >= 0xFFFF:  # too many for the 16-bit counts: zip64 records hold them
            version = _MADE_ON_UNIX | _VERSION_ZIP64
            self.file.write(_ZIP64_END.pack(0x06064B50, 44, version, _VERSION_ZIP64, 0, 0, count, count, size, start))
            self.file.write(_ZIP64_LOCATOR.pack(0x07064B50, 0, self.offset, 1))
        shown = min(count, 0xFFFF)
        self.file.write(_END.pack(0x06054B50, 0, 0, shown, shown, size, start, 0))

    def __enter__(self) -> "StoredZipWriter":
        return self

    def __exit__(self, exc_type, *exc) -> None:
        try:
            if exc_type is None:
                self.finish()
        finally:
            self.directory.close()
