"""The MonoSDF ScanNet mesh protocol (GeoWizard's Table 4): TSDF re-fusion, then vertex distances at 5 cm.

1. The predicted mesh is mapped to world coordinates with ``scale_mat_0`` of the
   scene's ``cameras.npz``.
2. It is **re-fused**: depth is rendered from every 10th pose of ``pose/*.txt``
   (numeric order, finite poses only) at 968×1296 with
   ``intrinsic/intrinsic_color.txt``, integrated into a TSDF (1 cm voxels, 3 cm
   truncation, 5 m depth cut-off) and the surface extracted. Surfaces no camera
   sees are dropped.
3. Both meshes' **vertices** (not area samples) are down-sampled on a 2 cm
   voxel grid and compared by nearest neighbours: Acc = mean prediction → GT,
   Comp = mean GT → prediction, Prec / Recall = shares under 5 cm, F = 2PR/(P+R),
   C-L1 = (Acc + Comp)/2.

MonoSDF renders with pyrender, which needs a π rotation about x to go from the
OpenCV poses to OpenGL; rays are cast here by Open3D in the OpenCV frame
directly, through integer pixel centres. These scores are not those of
:mod:`recon.testing.quality` (median-scaled, area samples, 1 % of the diagonal): never
mix the two.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from recon.core.plausibility import is_rigid
from recon.errors import InputError, one_line

SCANNET_HEIGHT, SCANNET_WIDTH = 968, 1296
SCENES = ("scene0050_00", "scene0084_00", "scene0580_00", "scene0616_00")
#: GeoWizard's Table 4 (MonoSDF with each method's cues): Acc, Comp, C-L1 in m; Prec, Recall, F in %.
PAPER = {
    "Omnidata v2": {
        "acc": 0.035,
        "comp": 0.048,
        "chamfer_l1": 0.042,
        "precision": 79.9,
        "recall": 68.1,
        "fscore": 73.3,
    },
    "DSINE": {"acc": 0.036, "comp": 0.045, "chamfer_l1": 0.040, "precision": 80.1, "recall": 70.2, "fscore": 74.7},
    "GeoWizard": {"acc": 0.033, "comp": 0.042, "chamfer_l1": 0.038, "precision": 80.0, "recall": 70.7, "fscore": 75.1},
}


@dataclass(frozen=True)
class MeshScores:
    """Vertex distances between a predicted and a ground-truth mesh (metres; shares 0–1)."""

    acc: float
    comp: float
    chamfer_l1: float
    precision: float
    recall: float
    fscore: float
    threshold: float

    def as_dict(self) -> dict:
        return {k: getattr(self, k) for k in ("acc", "comp", "chamfer_l1", "precision", "recall", "fscore")}


def _down_sample(points: np.ndarray, voxel: float) -> np.ndarray:
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    return np.asarray(cloud.voxel_down_sample(voxel).points) if voxel else np.asarray(cloud.points)


def vertex_metrics(
    pred_vertices: np.ndarray, gt_vertices: np.ndarray, *, threshold: float = 0.05, down_sample: float = 0.02
) -> MeshScores:
    """Step 3 of the protocol on two vertex sets, (N, 3) and (M, 3), in metres."""
    from scipy.spatial import cKDTree

    pred = _down_sample(pred_vertices, down_sample)
    gt = _down_sample(gt_vertices, down_sample)
    if len(pred) == 0 or len(gt) == 0:
        raise ValueError("a mesh to score has no vertices")
    to_gt = cKDTree(gt).query(pred)[0]
    to_pred = cKDTree(pred).query(gt)[0]
    precision = float(np.mean(to_gt < threshold))
    recall = float(np.mean(to_pred < threshold))
    fscore = 0.0 if precision + recall == 0 else 2 * precision * recall / (precision + recall)
    acc, comp = float(to_gt.mean()), float(to_pred.mean())
    return MeshScores(acc, comp, (acc + comp) / 2, precision, recall, fscore, threshold)


def render_depth(scene, K: np.ndarray, cam_to_world: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H, W) float32 z-depth of an Open3D ``RaycastingScene`` seen from an OpenCV camera; 0 where nothing is hit."""
    import open3d as o3d

    cols, rows = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    pixels = np.stack([cols, rows, np.ones_like(cols)], axis=-1).reshape(-1, 3)
    # direction with z = 1 in the camera frame, so the hit distance is the z-depth
    directions = (np.linalg.inv(K) @ pixels.T).T @ cam_to_world[:3, :3].T
    origins = np.broadcast_to(cam_to_world[:3, 3], directions.shape)
    rays = o3d.core.Tensor(np.concatenate([origins, directions], axis=1).astype(np.float32))
    hit = scene.cast_rays(rays)["t_hit"].numpy().reshape(height, width)
    return np.where(np.isfinite(hit), hit, 0.0).astype(np.float32)


def refuse(
    vertices: np.ndarray,
    faces: np.ndarray,
    poses: np.ndarray,
    K: np.ndarray,
    *,
    width: int = SCANNET_WIDTH,
    height: int = SCANNET_HEIGHT,
    voxel: float = 0.01,
    truncation: float = 0.03,
    depth_max: float = 5.0,
    tile_voxels: int = 256,
) -> tuple[np.ndarray, np.ndarray]:
    """Step 2 of the protocol: render depth from ``poses`` (N, 4, 4 camera-to-world, OpenCV) and fuse it.

    MonoSDF fuses into Open3D's ``ScalableTSDFVolume``; with open3d 0.20.0 (measured
    here) that volume and the tensor ``VoxelBlockGrid`` extract no surface even from
    a flat plane that ``UniformTSDFVolume`` fuses correctly, so the mesh's bounding box is
    covered by uniform tiles of ``tile_voxels``³ voxels, one voxel apart, each
    fused from every rendered depth map. The depth maps are kept in memory
    (N × H × W × 4 bytes: about 1 GB for 200 ScanNet poses).

    Returns
    -------
    vertices (V, 3) float64, faces (F, 3) int64 of the fused surface.
    """
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.asarray(vertices, np.float32)), o3d.core.Tensor(np.asarray(faces, np.uint32))
    )
    camera = o3d.camera.PinholeCameraIntrinsic(width, height, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    colour = o3d.geometry.Image(np.zeros((height, width, 3), dtype=np.uint8))
    frames = []
    for pose in poses:
        depth = o3d.geometry.Image(render_depth(scene, K, pose, width, height))
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            colour, depth, depth_scale=1.0, depth_trunc=depth_max, convert_rgb_to_intensity=False
        )
        frames.append((rgbd, np.linalg.inv(pose)))
    low = np.min(vertices, axis=0) - truncation - voxel
    high = np.max(vertices, axis=0) + truncation + voxel
    step = (tile_voxels - 1) * voxel  # neighbouring tiles share one voxel layer, so no seam is left open
    out_vertices, out_faces, count = [], [], 0
    for origin in _tile_origins(low, high, step):
        volume = o3d.pipelines.integration.UniformTSDFVolume(
            length=tile_voxels * voxel,
            resolution=tile_voxels,
            sdf_trunc=truncation,
            color_type=o3d.pipelines.integration.TSDFVolumeColorType.NoColor,
            origin=origin.reshape(3, 1),
        )
        for rgbd, extrinsic in frames:
            volume.integrate(rgbd, camera, extrinsic)
        mesh = volume.extract_triangle_mesh()
        tile_vertices = np.asarray(mesh.vertices)
        out_vertices.append(tile_vertices)
        out_faces.append(np.asarray(mesh.triangles, dtype=np.int64) + count)
        count += len(tile_vertices)
    return np.concatenate(out_vertices), np.concatenate(out_faces)


def _tile_origins(low: np.ndarray, high: np.ndarray, step: float) -> list[np.ndarray]:
    """Corners of the tiles that cover the box [low, high]."""
    axes = [np.arange(lo, hi, step) if hi > lo else np.array([lo]) for lo, hi in zip(low, high)]
    return [np.array([x, y, z], dtype=np.float64) for x in axes[0] for y in axes[1] for z in axes[2]]


@dataclass(frozen=True, repr=False)
class MonoSdfScene:
    """What the protocol needs of a MonoSDF ``scan<k>/`` folder."""

    scale_mat: np.ndarray  # (4, 4): normalised MonoSDF coordinates -> ScanNet world
    poses: np.ndarray  # (N, 4, 4) camera-to-world, every 10th finite pose
    K: np.ndarray  # (3, 3) colour intrinsics

    def __repr__(self) -> str:
        return f"MonoSdfScene({len(self.poses)} poses, fx={self.K[0, 0]:.1f})"


def read_scene(folder: "str | os.PathLike[str]", *, every: int = 10) -> MonoSdfScene:
    """``cameras.npz`` (``scale_mat_0``), ``pose/*.txt`` and ``intrinsic/intrinsic_color.txt`` of a scene folder."""
    folder = Path(folder)
    try:
        with np.load(folder / "cameras.npz", allow_pickle=False) as cameras:
            scale_mat = np.asarray(cameras["scale_mat_0"], dtype=np.float64)
    except (OSError, KeyError, ValueError) as error:
        raise InputError(f"no scale_mat_0 in cameras.npz ({error})", folder / "cameras.npz") from None
    pose_files = sorted((folder / "pose").glob("*.txt"), key=_numeric_stem)
    if not pose_files:
        raise InputError("no pose/*.txt in the scene folder", folder)
    poses = []
    for path in pose_files[::every]:
        pose = _read_matrix(path, (4, 4))
        if not np.all(np.isfinite(pose)):  # ScanNet marks lost tracking with -inf
            continue
        if not is_rigid(pose, tolerance=1e-3):
            raise InputError("not a rigid camera-to-world pose (rotation, translation, last row 0 0 0 1)", path)
        poses.append(pose)
    if not poses:
        raise InputError("every selected pose is invalid (ScanNet marks lost tracking with -inf)", folder / "pose")
    intrinsics_path = folder / "intrinsic" / "intrinsic_color.txt"
    K = _read_matrix(intrinsics_path, (4, 4), allow=(3, 3))[:3, :3]
    if not (np.all(np.isfinite(K)) and K[0, 0] > 0 and K[1, 1] > 0):
        raise InputError("the intrinsics need finite, positive focal lengths", intrinsics_path)
    if scale_mat.shape != (4, 4):
        raise InputError(f"scale_mat_0 is {scale_mat.shape}, expected (4, 4)", folder / "cameras.npz")
    if not (np.all(np.isfinite(scale_mat)) and abs(np.linalg.det(scale_mat[:3, :3])) > 0):
        raise InputError("scale_mat_0 must be a finite, invertible similarity", folder / "cameras.npz")
    return MonoSdfScene(scale_mat, np.array(poses), K)


def _numeric_stem(path: Path):
    return (0, int(path.stem)) if path.stem.isdigit() else (1, path.stem)


def _read_matrix(path: Path, shape: tuple[int, int], allow: tuple[int, int] | None = None) -> np.ndarray:
    try:
        matrix = np.loadtxt(path, ndmin=2)
    except (OSError, ValueError) as error:
        raise InputError(f"not a text matrix ({error})", path) from None
    if matrix.shape != shape and matrix.shape != allow:
        raise InputError(f"expected a {shape[0]}x{shape[1]} matrix, got {matrix.shape}", path)
    return matrix


def score_scene(pred_mesh, gt_mesh, scene: MonoSdfScene, *, refuse_mesh: bool = True) -> MeshScores:
    """The whole protocol for one scene: ``pred_mesh`` in MonoSDF's normalised frame, ``gt_mesh`` in world metres.

    Parameters
    ----------
    pred_mesh, gt_mesh : trimesh.Trimesh
    """
    vertices = np.asarray(pred_mesh.vertices, dtype=np.float64) @ scene.scale_mat[:3, :3].T + scene.scale_mat[:3, 3]
    faces = np.asarray(pred_mesh.faces)
    if refuse_mesh:
        vertices, faces = refuse(vertices, faces, scene.poses, scene.K)
    return vertex_metrics(vertices, np.asarray(gt_mesh.vertices))


def read_mesh(path: Path):
    """A mesh file (any format trimesh reads) as a ``trimesh.Trimesh``; an unreadable or empty one is refused."""
    import trimesh

    try:
        mesh = trimesh.load(path, force="mesh")
    except Exception as error:  # trimesh raises many types for unreadable files
        raise InputError(f"not a readable mesh ({one_line(error)})", path) from None
    if len(mesh.vertices) == 0:
        raise InputError("the mesh has no vertices", path)
    return mesh


def scores_table(rows: dict[str, dict], *, refused: bool = True) -> tuple[dict[str, float], str]:
    """The mean of per-scene scores (:meth:`MeshScores.as_dict` by scene name), and a Markdown table of
    the scenes, their mean and the paper's rows (precision, recall and F-score in %)."""
    names = list(next(iter(rows.values())))
    table_value = lambda name, value: 100 * value if name in ("precision", "recall", "fscore") else value
    mean = {name: float(np.mean([row[name] for row in rows.values()])) for name in names}
    lines = ["| cues | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    label = "" if refused else ", not re-fused"
    for scene, row in [*rows.items(), (f"mean of {len(rows)}", mean)]:
        lines.append(f"| {scene}{label} | " + " | ".join(f"{table_value(n, row[n]):.3f}" for n in names) + " |")
    lines += [
        f"| {method} (paper, mean of 4 scenes) | " + " | ".join(f"{values[n]}" for n in names) + " |"
        for method, values in PAPER.items()
    ]
    table = "\n".join(lines) + "\n"
    return mean, table
