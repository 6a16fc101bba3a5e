"""Compiled discontinuity cuts for :mod:`recon.core.mesh` (numba).

Why a hand-written loop: the three cut tests of a face read its corners' depth,
normals and BiNI weights, which numpy gathers into (faces, 3, 3) temporaries
(about 60 MB for the example's 877,639 faces, 0.8 s); one pass per face
computes the same quantities in registers with the same arithmetic, so the
same faces are cut.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange


@njit(cache=True, parallel=True)
def cut_faces(faces, depth, unit_normals, weight_right, weight_up, width, max_rel_jump, cos_min, min_weight, bini_jump):
    """(F,) bool: the faces to cut (see ``recon.core.mesh._cut_faces``).

    faces is (F, 3) flat pixel indices; depth (N,) z-depth; unit_normals (N, 3)
    unit normals or (0, 3) to skip that test; weight_right, weight_up (N,) BiNI
    weights (NaN read as 0.5) or empty to skip that test.
    """
    use_normals = unit_normals.shape[0] > 0
    use_weights = weight_right.shape[0] > 0
    cut = np.zeros(faces.shape[0], dtype=np.bool_)
    for f in prange(faces.shape[0]):
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        za, zb, zc = depth[a], depth[b], depth[c]
        low = min(za, min(zb, zc))
        rel_jump = (max(za, max(zb, zc)) - low) / low
        if rel_jump > max_rel_jump:
            cut[f] = True
            continue
        if use_normals and (
            _dot(unit_normals, a, b) < cos_min
            or _dot(unit_normals, b, c) < cos_min
            or _dot(unit_normals, a, c) < cos_min
        ):
            cut[f] = True
            continue
        if use_weights and rel_jump > bini_jump:
            cut[f] = (
                _edge_cut(a, b, weight_right, weight_up, width, min_weight)
                or _edge_cut(b, c, weight_right, weight_up, width, min_weight)
                or _edge_cut(a, c, weight_right, weight_up, width, min_weight)
            )
    return cut


@njit(cache=True)
def _dot(unit_normals, i, j):
    return (
        unit_normals[i, 0] * unit_normals[j, 0]
        + unit_normals[i, 1] * unit_normals[j, 1]
        + (unit_normals[i, 2] * unit_normals[j, 2])
    )


@njit(cache=True)
def _edge_cut(i, j, weight_right, weight_up, width, min_weight):
    """Whether the grid edge i–j's BiNI difference row (from either end) has a weight below ``min_weight``."""
    p, q = min(i, j), max(i, j)
    if q - p == 1:  # p left of q: p's rightward row, q's leftward row (1 - w_right)
        return _weight(weight_right[p]) < min_weight or 1.0 - _weight(weight_right[q]) < min_weight
    if q - p == width:  # p above q: p's downward row (1 - w_up), q's upward row
        return 1.0 - _weight(weight_up[p]) < min_weight or _weight(weight_up[q]) < min_weight
    return False


@njit(cache=True)
def _weight(w):
    return 0.5 if math.isnan(w) else w
