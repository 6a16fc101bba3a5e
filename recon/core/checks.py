"""Input validation shared by the public entry points.

Every public function checks its arrays here before computing, so a wrong
shape or dtype fails with one message that names the argument, the expected
layout and what was received.
"""

from __future__ import annotations

from typing import Any

import numpy as np


class ShapeError(ValueError):
    """An array does not have the layout a function expects."""


def check_shape(x: Any, layout: str, *, name: str) -> dict[str, int]:
    """Check the shape of ``x`` against a space-separated layout string.

    Parameters
    ----------
    x : array-like
        Anything with a ``.shape`` (numpy array, torch tensor).
    layout : str
        Axis names separated by spaces, e.g. ``"H W 3"``. Integer tokens must
        match exactly; letter tokens bind to the size found and must agree
        when repeated. A leading ``"*"`` accepts any number of extra leading
        axes.
    name : str
        Argument name used in the error message.

    Returns
    -------
    dict
        The sizes bound to the letter tokens, e.g. ``{"H": 480, "W": 640}``.

    Raises
    ------
    ShapeError
        When the number of axes or a size does not match.

    Examples
    --------
    >>> import numpy as np
    >>> check_shape(np.zeros((4, 6, 3)), "H W 3", name="normals")
    {'H': 4, 'W': 6}
    >>> check_shape(np.zeros((4, 6)), "H W 3", name="normals")
    Traceback (most recent call last):
    ...
    recon.core.checks.ShapeError: normals: expected shape (H, W, 3), got (4, 6)
    """
    shape = tuple(getattr(x, "shape", ()))
    tokens = layout.split()
    if tokens and tokens[0] == "*":
        tokens = tokens[1:]
        if len(shape) < len(tokens):
            raise ShapeError(f"{name}: expected shape (..., {', '.join(tokens)}), got {shape}")
        shape = shape[len(shape) - len(tokens) :]
    elif len(shape) != len(tokens):
        raise ShapeError(f"{name}: expected shape ({', '.join(tokens)}), got {shape}")
    bound: dict[str, int] = {}
    for token, size in zip(tokens, shape):
        if token.isdigit():
            if int(token) != size:
                raise ShapeError(f"{name}: expected shape ({', '.join(tokens)}), got {shape}")
        elif bound.setdefault(token, size) != size:
            raise ShapeError(f"{name}: axis {token} is {bound[token]} and {size} in shape {shape}")
    return bound


def check_same_hw(a: Any, b: Any, *, names: tuple[str, str]) -> None:
    """Raise ``ShapeError`` unless ``a`` and ``b`` share their first two axes (H, W)."""
    if tuple(a.shape[:2]) != tuple(b.shape[:2]):
        raise ShapeError(
            f"{names[0]} is {tuple(a.shape[:2])} but {names[1]} is {tuple(b.shape[:2])}; "
            "they must have the same height and width"
        )


def check_intrinsics(intrinsics: Any, shape: tuple[int, int], *, name: str) -> None:
    """Raise ``ShapeError`` unless ``intrinsics`` (:class:`~recon.core.camera.Intrinsics`) fit a map of ``shape``.

    Parameters
    ----------
    intrinsics : Intrinsics
    shape : (H, W)
        The map's height and width.
    name : str
        What the map is, for the message ("depth", "the normal map").
    """
    height, width = shape[:2]
    if (intrinsics.width, intrinsics.height) != (width, height):
        raise ShapeError(
            f"the intrinsics are for {intrinsics.width}x{intrinsics.height} but {name} is {width}x{height}"
        )


def as_bool_mask(mask: Any, shape: tuple[int, int], *, name: str = "mask") -> np.ndarray:
    """Return ``mask`` as a (H, W) bool array, or all True when ``mask`` is None."""
    if mask is None:
        return np.ones(shape, dtype=bool)
    mask = np.asarray(mask)
    check_shape(mask, "H W", name=name)
    if mask.shape != tuple(shape):
        raise ShapeError(f"{name}: expected shape {tuple(shape)}, got {mask.shape}")
    return mask.astype(bool, copy=False)
