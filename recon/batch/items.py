"""The units of a batch: one input file under a unique key, complete when every output file of its key exists."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from recon.errors import InputError


@dataclass(frozen=True)
class BatchItem:
    """One input of a batch.

    Attributes
    ----------
    key : str
        Names the item's outputs (an image's stem, or its path relative to a folder); unique in a batch.
    path : Path
        The input file.
    """

    key: str
    path: Path

    def row(self) -> dict:
        """The item as the plain row a worker receives (paths, not pixels)."""
        return {"key": self.key, "path": str(self.path)}


def check_unique_keys(items: Sequence[BatchItem]) -> None:
    """Refuse two inputs with one key: their outputs would be the same files (and workers would race)."""
    first: dict[str, Path] = {}
    clashes: dict[str, list[Path]] = {}
    for item in items:
        if item.key in first:
            clashes.setdefault(item.key, [first[item.key]]).append(item.path)
        else:
            first[item.key] = item.path
    if clashes:
        listed = "; ".join(f"{key}: {', '.join(map(str, paths))}" for key, paths in list(clashes.items())[:5])
        more = f" and {len(clashes) - 5} more" if len(clashes) > 5 else ""
        raise InputError(
            f"{len(clashes)} names are used by several inputs, so their outputs would collide ({listed}{more}): "
            "rename them or process them into different folders",
            next(iter(clashes.values()))[-1],
        )


def is_complete(outputs: Iterable[Path]) -> bool:
    """Whether every output exists: the writers are atomic, so an existing file is a complete one."""
    return all(path.is_file() for path in outputs)
