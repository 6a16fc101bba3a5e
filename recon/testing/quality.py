"""Mesh quality against ground truth, for the tests and ``benchmarks/mesh_quality.py``.

A reconstruction from monocular cues has an arbitrary global scale, so it
is first scaled about the camera centre by the median ratio of true to
reconstructed depth (the BiNI/DiLiGenT protocol); then both meshes are
sampled uniformly by area and compared by F-score at 1% of the true
scene's bounding-box diagonal.
"""

from __future__ import annotations

import numpy as np

from recon.core.camera import Intrinsics
from recon.core.mesh import GridMesh, MeshConfig, depth_to_mesh, to_trimesh
from recon.core.metrics import FScore, surface_fscore


def ground_truth_mesh(depth_true: np.ndarray, intrinsics: Intrinsics, frame: str = "opengl") -> GridMesh:
    """The true surface as a grid mesh (cut only at true depth jumps)."""
    return depth_to_mesh(depth_true, intrinsics, frame=frame, config=MeshConfig(max_normal_jump_deg=180.0))


def mesh_fscore(
    mesh: GridMesh,
    depth: np.ndarray,
    depth_true: np.ndarray,
    intrinsics_true: Intrinsics,
    *,
    samples: int = 100_000,
    tau_fraction: float = 0.01,
    seed: int = 0,
) -> FScore:
    """F-score of ``mesh`` (made from ``depth``) against the true depth map's surface.

    ``mesh`` is scaled by median(depth_true / depth) over pixels where both
    are finite; the true surface uses ``intrinsics_true``.
    """
    import trimesh

    both = np.isfinite(depth) & np.isfinite(depth_true) & (depth > 0)
    scale = float(np.median(depth_true[both] / depth[both]))
    truth = to_trimesh(ground_truth_mesh(depth_true, intrinsics_true, mesh.frame))
    pred = to_trimesh(mesh)
    pred.vertices = pred.vertices * scale
    rng = np.random.default_rng(seed)
    gt_points = trimesh.sample.sample_surface(truth, samples, seed=int(rng.integers(1 << 31)))[0]
    pred_points = trimesh.sample.sample_surface(pred, samples, seed=int(rng.integers(1 << 31)))[0]
    diagonal = float(np.linalg.norm(truth.bounds[1] - truth.bounds[0]))
    return surface_fscore(pred_points, gt_points, tau_fraction * diagonal)
