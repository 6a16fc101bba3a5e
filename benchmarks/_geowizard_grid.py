"""GeoWizard's released shift/scale search (``bini/util.py``), re-implemented as the benchmarks' baseline.

scale ∈ {0.1, 0.3, …, 4.9} × shift ∈ {1.1, 1.3, 1.5, 1.7}; normals of
scale·d + shift from a 3×3 zero-padded average pool and a 5×5
least-squares fit at f = 500 px with the principal point at (W/2, H/2),
scored by the mean angle over all pixels (the caller fills the background).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from recon.core.camera import Intrinsics
from recon.core.normals import angular_error_deg, normals_from_depth

#: The focal length (pixels) the released search hard-codes.
GRID_FOCAL_PX = 500.0


def grid_baseline(depth: np.ndarray, normals: np.ndarray) -> float:
    """t/s chosen by GeoWizard's 100-cell grid (see the module docstring)."""
    height, width = depth.shape
    camera = Intrinsics(GRID_FOCAL_PX, GRID_FOCAL_PX, width / 2.0, height / 2.0, width, height)
    best, best_ratio = np.inf, None
    for scale in np.arange(0.1, 5.0, 0.2):
        for shift in (1.1, 1.3, 1.5, 1.7):
            scaled = torch.from_numpy(depth * scale + shift)[None, None]
            pooled = F.avg_pool2d(scaled, 3, stride=1, padding=1, count_include_pad=True)[0, 0].numpy()
            fitted, _ = normals_from_depth(pooled, camera, 5)
            score = angular_error_deg(fitted, normals).mean()
            if score < best:
                best, best_ratio = score, shift / scale
    return best_ratio
