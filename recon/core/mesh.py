"""Meshes from depth maps: grid triangulation with discontinuity cuts, cleaning, export.

Vertices are back-projected pixels (OpenCV camera frame, z-depth); each
2×2 pixel block gives two triangles split along its shorter 3-D diagonal
(one triangle where only three corners are valid). Faces are cut where the
surface is not continuous, by three independent tests, each with a
documented threshold in :class:`MeshConfig`:

* the BiNI discontinuity weights (an edge whose difference row was switched
  off, where the depth also steps),
* the relative depth range of a face (occlusion edges),
* the angle between the predicted normals at a face's corners (creases
  seen edge-on, mixed foreground/background pixels).

Then connected pieces with too few faces are dropped, and the mesh is
optionally decimated (:func:`decimate`). The hand-written triangulation is
vectorised numpy (trimesh/open3d have no grid triangulator with these cuts).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from recon.core.camera import Intrinsics, backproject
from recon.core.checks import check_shape
from recon.core.config import Frame, MeshConfig

__all__ = ["Frame", "GridMesh", "MeshConfig", "decimate", "depth_to_mesh", "poisson_mesh", "to_trimesh"]


@dataclass(frozen=True)
class GridMesh:
    """A triangle mesh made from a depth map.

    Attributes
    ----------
    vertices : (V, 3) float64
        Camera-frame points in ``frame`` (depth units).
    faces : (F, 3) int64
        Triangles, counter-clockwise seen from the camera.
    pixels : (V, 2) int64
        (row, col) of each vertex in the depth map.
    uv : (V, 2) float64
        Texture coordinates (origin bottom-left, pixel centres).
    colors : (V, 3) uint8 or None
    normals : (V, 3) float64 or None
        Vertex normals in ``frame``, from the predicted normal map.
    frame : {'opencv', 'opengl'}
    """

    vertices: np.ndarray
    faces: np.ndarray
    pixels: np.ndarray
    uv: np.ndarray
    colors: np.ndarray | None
    normals: np.ndarray | None
    frame: str

    def __repr__(self) -> str:
        extras = "".join(f", {name}" for name in ("colors", "normals") if getattr(self, name) is not None)
        return f"GridMesh({len(self.vertices)} vertices, {len(self.faces)} faces, frame {self.frame}{extras})"


def depth_to_mesh(
    depth: np.ndarray,
    intrinsics: Intrinsics,
    valid: np.ndarray | None = None,
    *,
    normals_cv: np.ndarray | None = None,
    colors: np.ndarray | None = None,
    weight_right: np.ndarray | None = None,
    weight_up: np.ndarray | None = None,
    frame: Frame = "opengl",
    config: MeshConfig = MeshConfig(),
) -> GridMesh:
    """Triangulate a z-depth map.

    Parameters
    ----------
    depth : (H, W) float
        z-depth (metric or pseudo-metric); non-finite or <= 0 is invalid.
    intrinsics : Intrinsics
    valid : (H, W) bool, optional
        Pixels to use; default all with a positive finite depth.
    normals_cv : (H, W, 3) float, optional
        Predicted normals (OpenCV frame): normal-jump cuts and vertex normals.
    colors : (H, W, 3) uint8, optional
        Vertex colours.
    weight_right, weight_up : (H, W) float, optional
        BiNI weights (:class:`recon.core.bini.BiniResult`): edge cuts.
    frame : {'opengl', 'opencv'}, default 'opengl'
        Output frame: OpenGL (x right, y up, z toward the viewer; what mesh
        viewers expect) or OpenCV (x right, y down, z forward).
    config : MeshConfig
    """
    check_shape(depth, "H W", name="depth")
    height, width = depth.shape
    ok = np.isfinite(depth) & (depth > 0)
    if valid is not None:
        ok &= np.asarray(valid, dtype=bool)
    points = backproject(np.where(ok, depth, 1.0), intrinsics)  # (H, W, 3)
    faces = _grid_faces(ok, points)  # pixel-index triangles
    faces = faces[~_cut_faces(faces, depth, normals_cv, weight_right, weight_up, config, width)]
    faces = _drop_small_pieces(faces, config.min_component_fraction)
    used, faces = _compact(faces, height * width)
    rows, cols = np.divmod(used, width)
    vertices = points[rows, cols]
    vertex_normals = None
    if normals_cv is not None:
        n = np.asarray(normals_cv, dtype=np.float64)[rows, cols]
        vertex_normals = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    if frame == "opengl":
        flip = np.array([1.0, -1.0, -1.0])  # 180° about x: a rotation, so windings stay front-facing
        vertices = vertices * flip
        vertex_normals = None if vertex_normals is None else vertex_normals * flip
    elif frame != "opencv":
        raise ValueError(f"frame must be 'opengl' or 'opencv', got {frame!r}")
    uv = np.stack([(cols + 0.5) / width, 1.0 - (rows + 0.5) / height], axis=1)
    vertex_colors = None if colors is None else np.asarray(colors)[rows, cols, :3].astype(np.uint8)
    mesh = GridMesh(vertices, faces, np.stack([rows, cols], 1), uv, vertex_colors, vertex_normals, frame)
    return mesh if config.face_fraction == 1 else decimate(mesh, intrinsics, config.face_fraction)


def decimate(mesh: GridMesh, intrinsics: Intrinsics, face_fraction: float) -> GridMesh:
    """Keep about ``face_fraction`` of the faces by quadric edge collapse (fast-simplification).

    The mesh's open borders (its silhouette and the discontinuity cuts) are
    kept in place. Collapsed vertices move, so each new vertex is projected
    into the image for its texture coordinate (the mesh is a depth map seen by
    ``intrinsics``, whose size the texture has), and takes the pixel, colour
    and normal of the nearest original vertex.

    Parameters
    ----------
    mesh : GridMesh
    intrinsics : Intrinsics
        The camera the mesh's depth map was made with.
    face_fraction : float
        In (0, 1]; the result has about ``face_fraction * len(mesh.faces)`` faces.
    """
    import fast_simplification
    from scipy.spatial import cKDTree

    if not 0 < face_fraction <= 1:
        raise ValueError(f"face_fraction must lie in (0, 1], got {face_fraction}")
    if face_fraction == 1 or len(mesh.faces) == 0:
        return mesh
    vertices, faces = fast_simplification.simplify(
        mesh.vertices, mesh.faces.astype(np.int32), target_reduction=1.0 - face_fraction, preserve_border=True
    )
    nearest = cKDTree(mesh.vertices).query(vertices)[1]
    points_cv = vertices * ([1.0, -1.0, -1.0] if mesh.frame == "opengl" else 1.0)
    z = np.maximum(points_cv[:, 2], 1e-12)
    cols = intrinsics.fx * points_cv[:, 0] / z + intrinsics.cx
    rows = intrinsics.fy * points_cv[:, 1] / z + intrinsics.cy
    uv = np.stack([(cols + 0.5) / intrinsics.width, 1.0 - (rows + 0.5) / intrinsics.height], axis=1)
    return GridMesh(
        vertices,
        faces.astype(np.int64),
        mesh.pixels[nearest],
        np.clip(uv, 0.0, 1.0),
        None if mesh.colors is None else mesh.colors[nearest],
        None if mesh.normals is None else mesh.normals[nearest],
        mesh.frame,
    )


def _grid_faces(ok: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(F, 3) flat pixel indices: two triangles per fully valid 2×2 block, one per block with 3 valid corners."""
    height, width = ok.shape
    index = np.arange(height * width).reshape(height, width)
    a, b = index[:-1, :-1].ravel(), index[:-1, 1:].ravel()  # top-left, top-right
    c, d = index[1:, :-1].ravel(), index[1:, 1:].ravel()  # bottom-left, bottom-right
    flat_ok, flat_p = ok.ravel(), points.reshape(-1, 3)
    va, vb, vc, vd = flat_ok[a], flat_ok[b], flat_ok[c], flat_ok[d]
    full = va & vb & vc & vd
    # Split along the shorter 3-D diagonal: fewer slivers across creases.
    ad_shorter = np.linalg.norm(flat_p[a] - flat_p[d], axis=1) <= np.linalg.norm(flat_p[b] - flat_p[c], axis=1)
    split_ad = full & ad_shorter
    split_bc = full & ~ad_shorter
    triangles = [
        np.stack([a, c, d], 1)[split_ad],
        np.stack([a, d, b], 1)[split_ad],
        np.stack([a, c, b], 1)[split_bc],
        np.stack([b, c, d], 1)[split_bc],
        # Blocks with exactly three valid corners keep the triangle they span.
        np.stack([a, c, b], 1)[~vd & va & vb & vc],
        np.stack([b, c, d], 1)[~va & vb & vc & vd],
        np.stack([a, d, b], 1)[~vc & va & vb & vd],
        np.stack([a, c, d], 1)[~vb & va & vc & vd],
    ]
    return np.concatenate(triangles)


def _cut_faces(faces, depth, normals_cv, weight_right, weight_up, config: MeshConfig, width: int) -> np.ndarray:
    """(F,) bool: faces crossing a discontinuity by any of the three tests (compiled: :mod:`recon.core._mesh_kernels`).

    A face is cut when its relative depth range exceeds ``config.max_rel_depth_jump``, when two of its
    corners' normals are more than ``config.max_normal_jump_deg`` apart, or when one of its grid edges
    has a BiNI weight below ``config.min_bini_weight`` (from either end) while its depth range exceeds
    ``config.bini_min_rel_depth_jump``.
    """
    from recon.core._mesh_kernels import cut_faces

    unit_normals = np.zeros((0, 3))
    if normals_cv is not None:
        n = np.asarray(normals_cv, dtype=np.float64).reshape(-1, 3)
        unit_normals = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    use_weights = weight_right is not None and weight_up is not None
    empty = np.zeros(0)
    return cut_faces(
        np.ascontiguousarray(faces, dtype=np.int64),
        np.ascontiguousarray(depth, dtype=np.float64).ravel(),
        unit_normals,
        np.asarray(weight_right, dtype=np.float64).ravel() if use_weights else empty,
        np.asarray(weight_up, dtype=np.float64).ravel() if use_weights else empty,
        width,
        config.max_rel_depth_jump,
        float(np.cos(np.radians(config.max_normal_jump_deg))),
        config.min_bini_weight,
        config.bini_min_rel_depth_jump,
    )


def _compact(faces: np.ndarray, n_pixels: int) -> tuple[np.ndarray, np.ndarray]:
    """The pixel indices the faces use (sorted) and the faces renumbered into them: ``np.unique(faces,
    return_inverse=True)`` without its sort, since the indices are bounded by ``n_pixels``."""
    used = np.zeros(n_pixels, dtype=bool)
    used[faces.ravel()] = True
    new_index = np.cumsum(used) - 1
    return np.flatnonzero(used), new_index[faces]


def _drop_small_pieces(faces: np.ndarray, min_fraction: float) -> np.ndarray:
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    if len(faces) == 0:
        return faces
    nodes, local = _compact(faces, int(faces.max()) + 1)
    edges = np.concatenate([local[:, [0, 1]], local[:, [1, 2]]])
    graph = sp.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(len(nodes), len(nodes)))
    _, labels = connected_components(graph, directed=False)
    face_label = labels[local[:, 0]]
    sizes = np.bincount(face_label)
    keep = sizes >= min(max(10, min_fraction * len(faces)), sizes.max())
    return faces[keep[face_label]]


# --------------------------------------------------------------------------- conversions (files: recon.io.meshes)


def to_trimesh(mesh: GridMesh, texture: np.ndarray | None = None):
    """A ``trimesh.Trimesh`` (process=False: data kept as is), textured when ``texture`` (H, W, 3) is given."""
    import trimesh
    from PIL import Image

    # trimesh locks the arrays it is given (read-only flags): hand it copies.
    normals = None if mesh.normals is None else mesh.normals.copy()
    result = trimesh.Trimesh(mesh.vertices.copy(), mesh.faces.copy(), vertex_normals=normals, process=False)
    if texture is not None:
        # Base colour 1 and metallic 0: the texture is the surface colour (SimpleMaterial's
        # defaults render dark and fully metallic in PBR viewers).
        material = trimesh.visual.material.PBRMaterial(
            baseColorTexture=Image.fromarray(np.asarray(texture)[..., :3]),
            baseColorFactor=[255, 255, 255, 255],
            metallicFactor=0.0,
            roughnessFactor=1.0,
        )
        result.visual = trimesh.visual.TextureVisuals(uv=mesh.uv, material=material)
    elif mesh.colors is not None:
        result.visual = trimesh.visual.ColorVisuals(result, vertex_colors=mesh.colors.copy())
    return result


def poisson_mesh(mesh: GridMesh, *, depth: int = 9, density_quantile: float = 0.02) -> GridMesh:
    """Watertight surface by screened Poisson reconstruction (open3d) from the oriented vertices.

    Vertices in the lowest ``density_quantile`` of Poisson density (the
    extrapolated far side) are removed. UVs and pixels do not exist for the
    new vertices (zeros).
    """
    from recon.extras import require

    require("open3d", "a watertight (Poisson) mesh")
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(mesh.vertices))
    if mesh.normals is None:
        raise ValueError("Poisson reconstruction needs vertex normals")
    cloud.normals = o3d.utility.Vector3dVector(mesh.normals)
    if mesh.colors is not None:
        cloud.colors = o3d.utility.Vector3dVector(mesh.colors / 255.0)
    surface, density = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(cloud, depth=depth)
    density = np.asarray(density)
    surface.remove_vertices_by_mask(density < np.quantile(density, density_quantile))
    vertices = np.asarray(surface.vertices)
    colors = (
        (np.clip(np.asarray(surface.vertex_colors), 0, 1) * 255).astype(np.uint8) if mesh.colors is not None else None
    )
    surface.compute_vertex_normals()
    zeros = np.zeros((len(vertices), 2))
    return GridMesh(
        vertices,
        np.asarray(surface.triangles, dtype=np.int64),
        zeros.astype(np.int64),
        zeros,
        colors,
        np.asarray(surface.vertex_normals),
        mesh.frame,
    )
