"""Resizing a prediction to the ground truth's shape (``--resize-predictions``); the ground truth is never resized.

Depth: bilinear with half-pixel centres and no antialiasing (torch's
``interpolate(mode="bilinear", align_corners=False)``), or nearest. Normals:
nearest (torch's index ⌊i · in / out⌋), then renormalised. Done in numpy so
scoring needs no torch.
"""

from __future__ import annotations

import numpy as np


def _nearest_index(size_in: int, size_out: int) -> np.ndarray:
    return np.minimum(np.floor(np.arange(size_out) * (size_in / size_out)).astype(np.int64), size_in - 1)


def _linear_weights(size_in: int, size_out: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    source = np.maximum((np.arange(size_out) + 0.5) * (size_in / size_out) - 0.5, 0.0)
    low = np.minimum(np.floor(source).astype(np.int64), size_in - 1)
    high = np.minimum(low + 1, size_in - 1)
    return low, high, source - low


def resize_depth(depth: np.ndarray, shape: tuple[int, int], mode: str = "bilinear") -> np.ndarray:
    """(h, w) → ``shape`` by ``bilinear`` or ``nearest`` (module docstring), float64."""
    depth = np.asarray(depth, dtype=np.float64)
    height, width = shape
    if mode == "nearest":
        return depth[np.ix_(_nearest_index(depth.shape[0], height), _nearest_index(depth.shape[1], width))]
    r0, r1, fr = _linear_weights(depth.shape[0], height)
    c0, c1, fc = _linear_weights(depth.shape[1], width)
    rows = depth[r0] * (1 - fr)[:, None] + depth[r1] * fr[:, None]
    return rows[:, c0] * (1 - fc) + rows[:, c1] * fc


def resize_normals(normals: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """(h, w, 3) → ``shape`` by nearest, then unit length (zero vectors stay zero)."""
    normals = np.asarray(normals, dtype=np.float64)
    picked = normals[np.ix_(_nearest_index(normals.shape[0], shape[0]), _nearest_index(normals.shape[1], shape[1]))]
    norm = np.linalg.norm(picked, axis=-1, keepdims=True)
    return np.where(norm > 0, picked / np.where(norm > 0, norm, 1.0), 0.0)
