"""ETH3D (Marigold's 454-image list): ground truth is raw float32 named ``.JPG``.

The depth file has no header: little-endian float32, row-major, the size of
the paired RGB (4032×6048); +inf means no measurement. Valid: g > 1e-5, no
upper cap. Marigold fits the alignment at ≤ 1024 px and scores at full size.
"""

from __future__ import annotations

import numpy as np

from recon.evaluation.datasets import RootReader, strip_suffix
from recon.evaluation.datasets.archive import decode_float32_raw
from recon.evaluation.samples import Sample

MIN_DEPTH = 1e-5
#: ETH3D's indoor scenes (its own categories); the other scenes are outdoor.
INDOOR_SCENES = frozenset({"kicker", "office", "pipes", "relief", "relief_2", "terrains"})


def scene_domain(rgb_path: str) -> str:
    """GeoWizard's domain for an ETH3D frame, from its scene folder (``rgb/<scene>/...``)."""
    parts = rgb_path.split("/")
    scene = parts[1] if len(parts) > 1 and parts[0] == "rgb" else parts[0]
    return "indoor" if scene in INDOOR_SCENES else "outdoor"


class Eth3d(RootReader):
    """ETH3D; split lines ``rgb depth`` relative to the root."""

    columns = 2

    def load(self, line: str) -> Sample:
        rgb_path, depth_path = self.columns_of(line)[:2]
        rgb = self.read_rgb(rgb_path)
        raw = self.root.read(depth_path, exact_size=4 * rgb.shape[0] * rgb.shape[1])  # float32 per pixel
        depth = decode_float32_raw(raw, self.root.where(depth_path), rgb.shape[:2])
        depth = np.where(np.isfinite(depth), depth, 0.0)
        return Sample(
            strip_suffix(rgb_path), rgb, scene_domain(rgb_path), depth_gt=depth, depth_valid=depth > MIN_DEPTH
        )
