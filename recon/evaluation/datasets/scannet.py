"""ScanNet depth, Marigold's 800-frame validation sample: ``color/*.jpg`` and ``depth/*.png`` (uint16 mm).

Valid: 1e-3 < g < 10 m. The tar's colour frames are already 640×480; raw
1296×968 colour needs ``--resize-predictions`` (recorded in ``run.json``).
"""

from __future__ import annotations

from recon.evaluation.datasets import RootReader, strip_suffix
from recon.evaluation.samples import Sample

MIN_DEPTH, MAX_DEPTH = 1e-3, 10.0


class ScanNet(RootReader):
    """ScanNet; split lines ``color depth`` relative to the root."""

    columns = 2

    def load(self, line: str) -> Sample:
        rgb_path, depth_path = self.columns_of(line)[:2]
        rgb = self.read_rgb(rgb_path)
        depth = self.root.read_uint16(depth_path) / 1000.0
        valid = (depth > MIN_DEPTH) & (depth < MAX_DEPTH)
        return Sample(strip_suffix(rgb_path), rgb, "indoor", depth_gt=depth, depth_valid=valid)
