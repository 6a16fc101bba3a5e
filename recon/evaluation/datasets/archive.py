"""A benchmark root that is a folder or a tar archive, read by member name, with bounded decoders.

The benchmarks ship as tar files (Marigold's evaluation share, members
prefixed ``./``) or as extracted folders; readers ask for a relative path and
get bytes either way. A tar is indexed once, so random access costs one seek.
Every decoder checks what it reads and raises :class:`~recon.errors.InputError`
naming the member.
"""

from __future__ import annotations

import io
import os
import tarfile
import threading
from pathlib import Path, PurePosixPath

import numpy as np

from recon.core.config import DEFAULT_MAX_PIXELS
from recon.errors import InputError, one_line

#: The most bytes a pixel takes in any file a benchmark holds (four float32 channels, uncompressed): a member
from recon.io.files import check_pixel_count, pillow_pixel_limit_lifted

#: or file declaring more than this times the pixel limit cannot be a map the decoders accept.
MAX_BYTES_PER_PIXEL = 16
#: What a file may hold beyond its pixels (headers, metadata, a JSON listing).
HEADER_ALLOWANCE = 2**20


class DataRoot:
    """Files of a benchmark, from a folder or an (uncompressed or compressed) tar archive.

    Every file is checked by its declared size (the tar header's, or the file system's) before it is read:
    at most :data:`MAX_BYTES_PER_PIXEL` bytes per pixel of ``max_pixels`` plus :data:`HEADER_ALLOWANCE`, so a
    small compressed or sparse archive that declares gigabytes is refused before a byte of it is expanded.

    Parameters
    ----------
    path : path-like
        The folder or ``.tar`` (``.tar.gz`` works, slower: it is not seekable).
    max_pixels : int
        Largest image its decoders accept, checked from the header (``--max-pixels``).
    """

    def __init__(self, path: "str | os.PathLike[str]", *, max_pixels: int = DEFAULT_MAX_PIXELS) -> None:
        self.path = Path(path)
        self.max_pixels = max_pixels
        self._tar: tarfile.TarFile | None = None
        self._members: dict[str, tarfile.TarInfo] = {}
        # One open archive is one file position: the runner's reader threads take turns (decoding stays parallel).
        self._tar_lock = threading.Lock()
        if self.path.is_dir():
            return
        if not self.path.exists():
            raise InputError("no such dataset root", self.path)
        try:
            self._tar = tarfile.open(self.path)  # noqa: SIM115 (held open for the reader's lifetime)
            self._members = {_normalise(m.name): m for m in self._tar.getmembers() if m.isfile()}
        except (tarfile.TarError, OSError, EOFError) as error:
            reason = f"the dataset root is neither a folder nor a readable tar archive ({error})"
            raise InputError(reason, self.path) from None

    def __repr__(self) -> str:
        kind = "tar" if self._tar is not None else "folder"
        return f"DataRoot({kind}, {str(self.path)!r})"

    def where(self, relative: str) -> str:
        """How messages name a member: the folder path, or ``archive.tar:member``."""
        return f"{self.path}:{relative}" if self._tar is not None else str(self.path / relative)

    def check_inside(self, relative: str) -> str:
        """``relative`` if it names a file inside the root; absolute paths and ``..`` are refused.

        Sample ids come from these paths and predictions are saved under them, so a
        split line must not lead outside the root (or a run's folder) either way.
        """
        parts = PurePosixPath(relative.replace("\\", "/")).parts
        if not parts or relative.startswith(("/", "\\")) or ".." in parts or ":" in parts[0]:
            raise InputError(f"the path {relative!r} leaves the dataset root", self.path)
        return relative

    def exists(self, relative: str) -> bool:
        self.check_inside(relative)
        if self._tar is not None:
            return _normalise(relative) in self._members
        return (self.path / relative).is_file()

    @property
    def max_bytes(self) -> int:
        """The largest file this root reads (see the class)."""
        return MAX_BYTES_PER_PIXEL * self.max_pixels + HEADER_ALLOWANCE

    def read(self, relative: str, *, expect: str | None = None, exact_size: int | None = None) -> bytes:
        """The bytes of one file; a missing or oversized file is an :class:`InputError` naming it.

        ``expect`` ("image", "npy", "exr", "json": what the caller will decode): the file's first
        bytes are read before the rest, and a file that does not begin like one, or whose header does
        not account for its declared size (a small archive member that expands to hundreds of
        megabytes), is refused before the rest is read (:func:`content_limit`). ``exact_size``: a
        headerless file (a raw map) whose declared size must be this.
        """
        self.check_inside(relative)
        if self._tar is not None:
            member = self._members.get(_normalise(relative))
            if member is None:
                raise InputError("missing from the archive", self.where(relative))
            self._check_size(member.size, relative)
            with self._tar_lock:
                return self._read_checked(self._tar.extractfile(member), member.size, relative, expect, exact_size)
        path = self.path / relative
        if not path.is_file():
            raise InputError("missing from the dataset", path)
        size = path.stat().st_size
        self._check_size(size, relative)
        with open(path, "rb") as file:
            return self._read_checked(file, size, relative, expect, exact_size)

    def _read_checked(self, stream, size: int, relative: str, expect: str | None, exact_size: int | None) -> bytes:
        """Read ``size`` declared bytes of ``stream``, refusing them after the header when it cannot hold them."""
        if exact_size is not None and size != exact_size:
            raise InputError(f"declares {size:,} bytes where {exact_size:,} are expected", self.where(relative))
        if expect is None:
            return stream.read(self.max_bytes + 1)
        head = stream.read(min(size, HEADER_ALLOWANCE))
        limit, holds = content_limit(head, expect, self.where(relative))
        if limit is not None and size > limit:
            raise InputError(f"declares {size:,} bytes, more than {holds} holds ({limit:,})", self.where(relative))
        return head + stream.read(size - len(head))  # size <= max_bytes: checked by the callers

    def _check_size(self, size: int, relative: str) -> None:
        if size > self.max_bytes:
            raise InputError(
                f"declares {size:,} bytes, more than any map of at most {self.max_pixels:,} pixels holds "
                f"({self.max_bytes:,}; see --max-pixels)",
                self.where(relative),
            )

    def read_image(self, relative: str):
        """A member decoded by Pillow (:func:`decode_image`, this root's pixel limit)."""
        return decode_image(self.read(relative, expect="image"), self.where(relative), max_pixels=self.max_pixels)

    def read_rgb(self, relative: str) -> np.ndarray:
        """(H, W, 3) uint8 of an 8-bit image member (:func:`decode_rgb`)."""
        return decode_rgb(self.read(relative, expect="image"), self.where(relative), max_pixels=self.max_pixels)

    def read_uint16(self, relative: str) -> np.ndarray:
        """(H, W) float64 of a 16-bit PNG member's integers (:func:`decode_uint16`)."""
        return decode_uint16(self.read(relative, expect="image"), self.where(relative), max_pixels=self.max_pixels)

    def read_npy(self, relative: str, *, ndim: tuple[int, ...]) -> np.ndarray:
        """The numeric array of an ``.npy`` member of one of the ranks ``ndim`` (:func:`decode_npy`)."""
        return decode_npy(self.read(relative, expect="npy"), self.where(relative), ndim=ndim)

    def files(self) -> list[str]:
        """Every file's relative path (POSIX), sorted."""
        if self._tar is not None:
            return sorted(self._members)
        return sorted(p.relative_to(self.path).as_posix() for p in self.path.rglob("*") if p.is_file())


def _normalise(name: str) -> str:
    """Member names without a leading ``./`` or ``/``, so both spellings find the same file."""
    return PurePosixPath(name.lstrip("/")).as_posix().removeprefix("./")


# --------------------------------------------------------------------------- bounded decoders


#: An OpenEXR file's first four bytes.
EXR_MAGIC = b"\x76\x2f\x31\x01"
#: The largest JSON file a benchmark holds (metadata: cameras, settings).
MAX_JSON_BYTES = 16 * 2**20


def content_limit(head: bytes, expect: str, where: str) -> tuple[int | None, str]:
    """The most bytes a file beginning with ``head`` can hold (None: no tighter bound), and what it is.

    An image (``expect="image"``: any format Pillow identifies) holds at most twice its raw pixels
    plus :data:`HEADER_ALLOWANCE` of metadata (compression never doubles a map); an ``.npy`` file
    (``"npy"``) exactly its header plus its array; a JSON file (``"json"``) at most
    :data:`MAX_JSON_BYTES`. An EXR (``"exr"``) is bounded by the pixel limit alone
    (:attr:`DataRoot.max_bytes`). A file that does not begin like the expected format is refused at
    once.
    """
    if expect == "exr":
        if not head.startswith(EXR_MAGIC):
            raise InputError("not an EXR file (no EXR header)", where)
        return None, "an EXR file"
    if expect == "json":
        if not head.lstrip(b"\xef\xbb\xbf \t\r\n").startswith((b"{", b"[")):
            raise InputError("not a JSON file (it does not begin with an object or a list)", where)
        return MAX_JSON_BYTES, "a benchmark's JSON file"
    if expect == "image":
        from PIL import Image, UnidentifiedImageError

        try:
            with pillow_pixel_limit_lifted(), Image.open(io.BytesIO(head)) as image:
                width, height = image.size
                bands, bits = len(image.getbands()), 16 if image.mode.startswith("I;16") else 8
        except (UnidentifiedImageError, OSError, SyntaxError, ValueError):
            raise InputError("not a readable image (no image format recognised in its header)", where) from None
        return 2 * width * height * bands * bits // 8 + HEADER_ALLOWANCE, f"a {width}x{height} image"
    if expect == "npy":
        try:
            stream = io.BytesIO(head)
            version = np.lib.format.read_magic(stream)
            read_header = (
                np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
            )
            shape, _, dtype = read_header(stream)
        except Exception as error:  # numpy raises ValueError for damaged headers
            raise InputError(f"not a readable .npy file ({one_line(error)})", where) from None
        return stream.tell() + int(np.prod(shape, dtype=object)) * dtype.itemsize, f"its {shape} array"
    raise ValueError(f"expect must be 'image', 'npy', 'exr' or 'json', got {expect!r}")


def decode_image(data: bytes, where: str, *, max_pixels: int = DEFAULT_MAX_PIXELS):
    """A PIL image from encoded bytes, its pixel count checked from the header before decoding."""
    from PIL import Image, UnidentifiedImageError

    try:
        with pillow_pixel_limit_lifted():  # the toolkit's limit and message, not Pillow's bomb check
            image = Image.open(io.BytesIO(data))
        check_pixel_count(*image.size, max_pixels, where)
        image.load()
    except InputError:
        raise
    except UnidentifiedImageError:  # its message quotes the in-memory buffer's repr
        raise InputError("not a readable image (no image format recognised)", where) from None
    except Exception as error:  # Pillow raises OSError, SyntaxError, ValueError, ... for damaged files
        raise InputError(f"not a readable image ({one_line(error)})", where) from None
    return image


def decode_rgb(data: bytes, where: str, *, max_pixels: int = DEFAULT_MAX_PIXELS) -> np.ndarray:
    """(H, W, 3) uint8 from an 8-bit image file; no EXIF orientation (benchmarks store frames as captured)."""
    image = decode_image(data, where, max_pixels=max_pixels)
    if image.mode not in ("RGB", "RGBA", "L", "P"):
        raise InputError(f"expected an 8-bit colour image, got mode {image.mode}", where)
    return np.asarray(image.convert("RGB"))


def decode_uint16(data: bytes, where: str, *, max_pixels: int = DEFAULT_MAX_PIXELS) -> np.ndarray:
    """(H, W) of a 16-bit greyscale PNG, as float64 of the stored integers."""
    image = decode_image(data, where, max_pixels=max_pixels)
    if image.mode not in ("I;16", "I;16B", "I", "I;16L"):
        raise InputError(f"expected a 16-bit greyscale PNG, got mode {image.mode}", where)
    return np.asarray(image, dtype=np.float64)


def decode_npy(data: bytes, where: str, *, ndim: tuple[int, ...]) -> np.ndarray:
    """An ``.npy`` file's array (no pickles), its size checked against the header and its rank against ``ndim``."""
    try:
        array = np.load(io.BytesIO(data), allow_pickle=False)
    except Exception as error:  # numpy raises ValueError/EOFError/OSError for damaged files
        raise InputError(f"not a readable .npy file ({one_line(error)})", where) from None
    if not isinstance(array, np.ndarray) or array.dtype.kind not in "biuf":
        raise InputError("the .npy file holds no numeric array", where)
    if array.ndim not in ndim:
        raise InputError(f"expected an array of {' or '.join(map(str, ndim))} dimensions, got {array.shape}", where)
    return array


def decode_float32_raw(data: bytes, where: str, shape: tuple[int, int]) -> np.ndarray:
    """A headerless little-endian float32 row-major map (ETH3D's depth), its byte count checked."""
    expected = 4 * shape[0] * shape[1]
    if len(data) != expected:
        raise InputError(
            f"a raw float32 {shape[0]}x{shape[1]} map has {expected} bytes, this file has {len(data)}", where
        )
    return np.frombuffer(data, dtype="<f4").reshape(shape).astype(np.float64)


def decode_exr_rgb(data: bytes, where: str, *, what: str = "image", max_pixels: int = DEFAULT_MAX_PIXELS) -> np.ndarray:
    """(H, W, 3) float64 of an EXR's R, G, B channels (:func:`recon.io.decode_exr_channels`)."""
    from recon.io.maps import decode_exr_channels

    return exr_rgb(decode_exr_channels(data, where, what=what, max_pixels=max_pixels), where)


def exr_rgb(channels: dict[str, np.ndarray], where: str) -> np.ndarray:
    """(H, W, 3) float64 of the R, G, B channels among an EXR's ``channels``; refused when one is missing."""
    if not all(c in channels for c in "RGB"):
        raise InputError(f"not an RGB EXR: its channels are {', '.join(sorted(channels))}", where)
    return np.stack([channels[c].astype(np.float64) for c in "RGB"], axis=-1)
