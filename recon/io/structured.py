"""The one reader of structured files (JSON, YAML): bounded in size, nesting and expansion, errors naming the file.

Every JSON or YAML file a tool reads (predictions.json, eval.json, run
files, manifests, trainer states, model indexes) goes through
:func:`read_json` or :func:`read_yaml` (or :func:`stream_json`, for a list too
long to hold parsed), so a hostile file of a few
kilobytes can neither exhaust the memory nor the time of a command, nor
end it with an internal error:

- the file is refused above ``max_bytes`` before it is read;
- nesting deeper than :data:`MAX_DEPTH` is refused (the parsers recurse, and
  so does the code that walks the values);
- a YAML alias shares one object among many places, and a "billion laughs"
  file expands to more values than memory holds once anything walks it:
  more than :data:`MAX_VALUES` values, aliases counted where they are used,
  are refused before anything walks them.
"""

from __future__ import annotations

import contextlib
import functools
import json
import os
import stat
from collections.abc import Iterable, Iterator
from pathlib import Path

from recon.errors import InputError, one_line, shown

__all__ = ["MAX_DEPTH", "MAX_VALUES", "check_bounded", "field", "parse_json", "read_json", "read_yaml", "stream_json"]

#: The deepest nesting of lists and mappings accepted: no file of the toolkit needs more than a few levels.
MAX_DEPTH = 64
#: The most values (scalars, lists, mappings, each alias use counted again) a YAML file may expand to.
MAX_VALUES = 1_000_000
#: The largest structured file read, in bytes (a predictions.json of a million samples is about 200 MB).
MAX_BYTES = 512 * 2**20


def read_json(path: "str | os.PathLike[str]", *, max_bytes: int = MAX_BYTES):
    """The value of the JSON file ``path``, checked by :func:`check_bounded`.

    Raises
    ------
    InputError
        The file is missing, larger than ``max_bytes``, not UTF-8, not JSON, or nested too deep.
    """
    return parse_json(_read_bytes(Path(path), max_bytes), path)


def parse_json(data: "bytes | str", path: "str | os.PathLike[str] | None" = None):
    """The value of JSON text ``data`` (a file's or an archive member's bytes), named ``path`` in errors."""
    text = _decoded(data, path) if isinstance(data, bytes) else data
    # Without aliases, the values are bounded by the size: only the nesting is checked.
    loads = functools.partial(json.loads, object_pairs_hook=_unique_keys)
    return _parsed(loads, text, (json.JSONDecodeError, _RepeatedKey), "JSON", path, max_values=None)


class _RepeatedKey(ValueError):
    pass


def _unique_keys(pairs: list[tuple[str, object]]) -> dict:
    """An object's members; a key given twice is refused (``json.loads`` would keep the last silently)."""
    members = dict(pairs)
    if len(members) < len(pairs):
        seen = set()
        repeated = next(key for key, _ in pairs if key in seen or seen.add(key))
        raise _RepeatedKey(f"the key {shown(repeated)} appears twice")
    return members


def stream_json(path: "str | os.PathLike[str]", items: str, *, max_bytes: int = MAX_BYTES) -> tuple[dict, Iterator]:
    """A JSON object whose list member ``items`` is read one element at a time (a transforms.json of a long video).

    A first pass over the file checks what :func:`read_json` checks (size, nesting, repeated keys)
    and keeps the object's scalar members; the elements of ``items`` are then parsed one at a time
    (ijson), so memory does not grow with their number.

    Returns
    -------
    scalars : dict
        The object's members that are strings, numbers, booleans or null.
    elements : iterator
        The elements of the list ``items``, each parsed whole (non-integers as float).

    Raises
    ------
    InputError
        As :func:`read_json`, and when the file is not an object; iterating the elements, when it has
        no list ``items``.
    """
    import ijson

    path = Path(path)
    _checked_size(path, max_bytes)
    with _json_stream_errors(path), open(path, "rb") as file:
        scalars, kinds = _top_level_members(ijson.basic_parse(file, use_float=True), path)

    def elements() -> Iterator:  # the caller checks the scalars first, as it would those of read_json's value
        if kinds.get(items) != "start_array":
            raise InputError(f"no {items!r} list", path)
        with _json_stream_errors(path), open(path, "rb") as file:
            yield from ijson.items(file, f"{items}.item", use_float=True)

    return scalars, elements()


def _top_level_members(events: Iterable[tuple[str, object]], path: Path) -> tuple[dict, dict]:
    """(scalar members, the first event of each member's value) of the JSON object whose ijson events are
    ``events``; nesting deeper than :data:`MAX_DEPTH` and a key repeated in any object are refused."""
    scalars: dict = {}
    kinds: dict = {}
    open_keys: list[set | None] = []  # per open container, the keys of an object so far (None for a list)
    key = None
    for event, value in events:
        if not open_keys and event != "start_map":
            raise InputError("a JSON object was expected", path)
        if len(open_keys) == 1 and event not in ("map_key", "end_map"):
            kinds[key] = event  # the value of the top-level member ``key`` starts here
            if event not in ("start_map", "start_array"):
                scalars[key] = value
        if event in ("start_map", "start_array"):
            if len(open_keys) >= MAX_DEPTH:
                raise InputError(f"nested deeper than {MAX_DEPTH} levels", path)
            open_keys.append(set() if event == "start_map" else None)
        elif event in ("end_map", "end_array"):
            open_keys.pop()
        elif event == "map_key":
            if value in open_keys[-1]:
                raise InputError(f"not valid JSON (the key {shown(value)} appears twice)", path)
            open_keys[-1].add(value)
            key = value
    return scalars, kinds


@contextlib.contextmanager
def _json_stream_errors(path: Path) -> Iterator[None]:
    """ijson's failures (invalid JSON, not UTF-8) as :class:`InputError` naming ``path``."""
    import ijson

    try:
        yield
    except ijson.JSONError as error:
        reason = str(error).splitlines()[0] if str(error) else type(error).__name__
        raise InputError(f"not valid JSON ({one_line(reason)})", path) from None
    except UnicodeDecodeError as error:
        raise InputError(f"not UTF-8 text (byte {error.start})", path) from None
    except OSError as error:
        raise InputError(f"cannot read it ({one_line(error)})", path) from None


def read_yaml(path: "str | os.PathLike[str]", *, max_bytes: int = 16 * 2**20):
    """The value of the YAML file ``path`` (safe loading: plain data only), checked by :func:`check_bounded`."""
    import yaml

    path = Path(path)
    text = _decoded(_read_bytes(path, max_bytes), path)
    return _parsed(yaml.safe_load, text, (yaml.YAMLError,), "YAML", path, max_values=MAX_VALUES)


def _parsed(loads, text: str, invalid: "tuple[type[Exception], ...]", kind: str, path, *, max_values: int | None):
    """``loads(text)``, its failures as :class:`InputError` naming ``path``, checked by :func:`check_bounded`."""
    try:
        value = loads(text)
    except invalid as error:
        raise InputError(f"not valid {kind} ({one_line(error)})", path) from None
    except RecursionError:  # the parsers recurse: a deep file ends them before check_bounded could
        raise InputError(f"nested deeper than {MAX_DEPTH} levels", path) from None
    check_bounded(value, path, max_values=max_values)
    return value


def check_bounded(value, path: "str | os.PathLike[str] | None" = None, *, max_values: int | None = MAX_VALUES) -> None:
    """Refuse ``value`` if it nests deeper than :data:`MAX_DEPTH` or expands to more than ``max_values`` values.

    Walks with a stack of its own (no recursion) and stops at the first bound crossed, so a shared
    object reached a billion times costs ``max_values`` steps at most.
    """
    stack = [(value, 1)]
    count = 0
    while stack:
        item, depth = stack.pop()
        count += 1
        if max_values is not None and count > max_values:
            raise InputError(f"expands to more than {max_values:,} values (YAML aliases?)", path)
        if isinstance(item, dict):
            children = [*item.keys(), *item.values()]
        elif isinstance(item, (list, tuple)):
            children = item
        else:
            continue
        if depth > MAX_DEPTH:
            raise InputError(f"nested deeper than {MAX_DEPTH} levels", path)
        stack.extend((child, depth + 1) for child in children)


_KIND_NAMES = {
    bool: "true or false",
    int: "an integer",
    float: "a number",
    str: "a string",
    list: "a list",
    dict: "a mapping",
    type(None): "null",
}
_REQUIRED = object()


def field(values, name: str, kinds, path, *, default=_REQUIRED, low: float | None = None):
    """``values[name]``, checked to be of one of ``kinds`` (a type or a tuple; int counts as float, bool as
    neither) and at least ``low``; else an :class:`InputError` naming the file and the field.

    ``default`` is returned when the field is absent (absent without a default is refused).
    """
    kinds = kinds if isinstance(kinds, tuple) else (kinds,)
    if not isinstance(values, dict):
        raise InputError(f"expected a mapping with the field {name}, got {shown(values)}", path)
    if name not in values:
        if default is _REQUIRED:
            raise InputError(f"the field {name} is missing", path)
        return default
    value = values[name]
    allowed = (*kinds, int) if float in kinds else kinds
    if (isinstance(value, bool) and bool not in kinds) or not isinstance(value, allowed):
        wanted = " or ".join(_KIND_NAMES.get(kind, kind.__name__) for kind in kinds)
        raise InputError(f"the field {name} must be {wanted}, got {shown(value)}", path)
    if low is not None and isinstance(value, (int, float)) and not value >= low:
        raise InputError(f"the field {name} must be at least {low:g}, got {shown(value)}", path)
    return value


def _checked_size(path: Path, max_bytes: int) -> int:
    """The size of the file ``path``, refused above ``max_bytes``."""
    try:
        status = path.stat()
    except FileNotFoundError:
        raise InputError("no such file", path) from None
    except OSError as error:
        raise InputError(f"cannot read it ({one_line(error)})", path) from None
    if stat.S_ISDIR(status.st_mode):
        raise InputError("a folder, not a file", path)
    size = status.st_size
    if size > max_bytes:
        raise InputError(
            f"{size / 2**20:.1f} MiB, more than a file of this kind may be ({max_bytes / 2**20:g} MiB)", path
        )
    return size


def _read_bytes(path: Path, max_bytes: int) -> bytes:
    size = _checked_size(path, max_bytes)
    try:
        with open(path, "rb") as file:
            # read(n) reserves n bytes up front: ask for the size found, and for more only if the file grew.
            data = file.read(size + 1)
            if len(data) > size:
                data += file.read(max_bytes + 1 - len(data))
    except FileNotFoundError:
        raise InputError("no such file", path) from None
    except IsADirectoryError:
        raise InputError("a folder, not a file", path) from None
    except OSError as error:
        raise InputError(f"cannot read it ({one_line(error)})", path) from None
    if len(data) > max_bytes:
        raise InputError(f"more than a file of this kind may be ({max_bytes / 2**20:g} MiB)", path)
    return data


def _decoded(data: bytes, path) -> str:
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as error:
        raise InputError(f"not UTF-8 text (byte {error.start})", path) from None
