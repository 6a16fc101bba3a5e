import numpy as np
import pytest
import trimesh

from recon.core.camera import Intrinsics, backproject
from recon.core.mesh import MeshConfig, depth_to_mesh, poisson_mesh
from recon.io.meshes import export_mesh, export_points, ply_bytes
from recon.testing.synthetic import Plane, Sphere, render


def plane_scene(width=20, height=16):
    K = Intrinsics.from_fov(width, height, 60.0)
    depth, normals, _ = render(K, (Plane((0.1, -0.2, 1.0), 2.0),))
    return K, depth, normals


def test_grid_mesh_of_a_plane_is_complete_and_faces_the_camera():
    K, depth, normals = plane_scene()
    for frame in ("opencv", "opengl"):
        mesh = depth_to_mesh(depth, K, normals_cv=normals, frame=frame)
        assert len(mesh.vertices) == 20 * 16 and len(mesh.faces) == 2 * 19 * 15
        tri = mesh.vertices[mesh.faces]
        face_normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        toward_camera = -np.einsum("fc,fc->f", face_normals, tri.mean(1))  # camera at the origin
        assert np.all(toward_camera > 0)
    opencv = depth_to_mesh(depth, K, frame="opencv")
    np.testing.assert_allclose(opencv.vertices, backproject(depth, K).reshape(-1, 3))


def test_split_along_the_shorter_diagonal():
    K = Intrinsics.from_focal(2, 2, 100.0)
    depth = np.array([[1.0, 1.0], [1.0, 1.5]])  # the a-d diagonal is long: split along b-c
    mesh = depth_to_mesh(depth, K, frame="opencv", config=MeshConfig(max_rel_depth_jump=1.0))
    edges = {tuple(sorted(e)) for f in mesh.faces for e in ((f[0], f[1]), (f[1], f[2]), (f[0], f[2]))}
    assert (1, 2) in edges and (0, 3) not in edges


def test_depth_jump_cuts_and_small_pieces_are_dropped():
    K = Intrinsics.from_fov(40, 30, 60.0)
    depth, normals, _hit = render(K, (Sphere((0.0, 0.0, 2.0), 0.5), Plane((0, 0, 1), 4.0)))
    mesh = depth_to_mesh(depth, K, normals_cv=normals, frame="opencv")
    z = depth.ravel()[mesh.pixels[:, 0] * 40 + mesh.pixels[:, 1]]
    corner = z[mesh.faces]
    assert np.all(corner.max(1) - corner.min(1) <= 0.08 * corner.min(1))  # no face spans sphere and wall
    isolated = depth.copy()
    isolated[:] = np.nan
    isolated[2:4, 2:4] = 1.0  # a 2x2 speck: 2 faces, dropped
    isolated[10:30, 5:35] = 2.0  # a large piece: kept
    mesh = depth_to_mesh(isolated, K, frame="opencv")
    assert mesh.pixels[:, 0].min() >= 10


def test_bini_weight_cuts():
    K, depth, _normals = plane_scene()
    weight_right = np.full(depth.shape, 0.5)
    weight_up = np.full(depth.shape, 0.5)
    weight_right[:, 9] = 0.0  # the rightward rows of column 9 are switched off: no face between columns 9 and 10
    mesh = depth_to_mesh(
        depth,
        K,
        weight_right=weight_right,
        weight_up=weight_up,
        frame="opencv",
        config=MeshConfig(min_component_fraction=0.0, bini_min_rel_depth_jump=0.0),
    )
    cols = mesh.pixels[mesh.faces][..., 1]
    assert not np.any((cols.min(1) == 9) & (cols.max(1) == 10))
    assert len(mesh.faces) == 2 * 18 * 15
    # By default a BiNI cut also needs a depth step: this plane has none, so nothing is cut.
    assert len(depth_to_mesh(depth, K, weight_right=weight_right, weight_up=weight_up).faces) == 2 * 19 * 15


@pytest.mark.parametrize("suffix", [".ply", ".glb", ".obj", ".stl"])
def test_export_round_trips_through_trimesh(tmp_path, suffix):
    K, depth, normals = plane_scene()
    colors = np.random.default_rng(0).integers(0, 255, (16, 20, 3), dtype=np.uint8)
    mesh = depth_to_mesh(depth, K, normals_cv=normals, colors=colors)
    written = export_mesh(mesh, tmp_path / f"m{suffix}", texture=colors)
    assert written[-1] == tmp_path / f"m{suffix}"
    loaded = trimesh.load(tmp_path / f"m{suffix}", force="mesh", process=False)
    assert len(loaded.faces) == len(mesh.faces)
    if suffix == ".ply":
        np.testing.assert_array_equal(loaded.visual.vertex_colors[:, :3], mesh.colors)
        np.testing.assert_allclose(loaded.vertices, mesh.vertices, rtol=1e-6)
    if suffix == ".obj":
        assert (tmp_path / "m.mtl").is_file() and (tmp_path / "m_texture.png").is_file()
    assert not list(tmp_path.glob(".*"))  # no temporary files left


def test_unknown_extension_writes_nothing(tmp_path):
    K, depth, _ = plane_scene()
    with pytest.raises(ValueError, match="unknown mesh format"):
        export_mesh(depth_to_mesh(depth, K), tmp_path / "m.fbx")
    assert not list(tmp_path.iterdir())


def test_points_and_poisson(tmp_path):
    K = Intrinsics.from_fov(48, 40, 50.0)
    depth, normals, hit = render(K, (Sphere((0.0, 0.0, 2.0), 0.6),))
    mesh = depth_to_mesh(depth, K, normals_cv=normals, colors=np.full((40, 48, 3), 200, np.uint8))
    export_points(mesh, tmp_path / "p.ply")
    cloud = trimesh.load(tmp_path / "p.ply", process=False)
    assert len(cloud.vertices) == hit.sum()
    surface = poisson_mesh(mesh, depth=6)
    radius = np.linalg.norm(surface.vertices - np.array([0.0, 0.0, -2.0]), axis=1)  # sphere centre, OpenGL frame
    assert len(surface.faces) > 100 and np.median(np.abs(radius - 0.6)) < 0.03


@pytest.mark.parametrize("with_faces", [True, False])
def test_the_ply_writer_is_read_back_by_trimesh_and_open3d(tmp_path, with_faces):
    rng = np.random.default_rng(1)
    vertices, normals = rng.normal(size=(50, 3)), rng.normal(size=(50, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    colors, faces = rng.integers(0, 256, (50, 3), dtype=np.uint8), rng.integers(0, 50, (40, 3))
    path = tmp_path / "m.ply"
    path.write_bytes(
        ply_bytes(vertices, faces if with_faces else None, normals=normals, colors=colors, comments=["a: b"])
    )
    read = trimesh.load(path, process=False)
    np.testing.assert_array_equal(read.vertices, vertices.astype(np.float32))  # float32 positions, exactly
    visual = read.visual.vertex_colors if with_faces else read.colors
    np.testing.assert_array_equal(visual, np.column_stack([colors, np.full(50, 255)]))
    if with_faces:
        np.testing.assert_array_equal(read.faces, faces)
        np.testing.assert_allclose(read.vertex_normals, normals, atol=1e-6)
    open3d = pytest.importorskip("open3d")
    cloud = open3d.io.read_point_cloud(str(path))
    np.testing.assert_allclose(np.asarray(cloud.normals), normals, atol=1e-6)
    np.testing.assert_allclose(np.asarray(cloud.colors), colors / 255.0, atol=1e-9)
    assert b"comment a: b\n" in path.read_bytes()[:200]


def boundary_vertices(faces: np.ndarray) -> np.ndarray:
    """Indices of the vertices on edges used by one face only."""
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [0, 2]]]), axis=1)
    unique, counts = np.unique(edges, axis=0, return_counts=True)
    return np.unique(unique[counts == 1])


@pytest.mark.parametrize("frame", ["opencv", "opengl"])
def test_decimation_keeps_the_surface_the_border_and_the_texture_mapping(frame):
    K = Intrinsics.from_fov(192, 144, 60.0)
    depth, normals, _ = render(K, (Plane((0.1, -0.2, 1.0), 2.0),))
    depth[40:80, 60:100] = np.nan  # a hole: a second border
    colors = np.random.default_rng(0).integers(0, 255, (144, 192, 3), dtype=np.uint8)
    full = depth_to_mesh(depth, K, normals_cv=normals, colors=colors, frame=frame)
    mesh = depth_to_mesh(depth, K, normals_cv=normals, colors=colors, frame=frame, config=MeshConfig(face_fraction=0.2))
    # About the fraction asked for; the border vertices stay, so a little above it.
    # About the fraction asked for; the border vertices stay, so a little above it.
    assert 0.19 * len(full.faces) <= len(mesh.faces) <= 0.25 * len(full.faces)
    points_cv = mesh.vertices * ([1, -1, -1] if frame == "opengl" else 1)
    np.testing.assert_allclose(points_cv @ [0.1, -0.2, 1.0], 2.0, atol=1e-6)  # still on the plane n·p = 2
    # The border (silhouette and hole) stays where the grid put it: every border vertex is a grid vertex.
    grid = {tuple(v) for v in np.round(full.vertices, 9)}
    assert all(tuple(v) in grid for v in np.round(mesh.vertices[boundary_vertices(mesh.faces)], 9))
    # A vertex that did not move keeps the grid's texture coordinate, pixel and colour.
    index = {tuple(v): i for i, v in enumerate(np.round(full.vertices, 9))}
    kept = [(i, index[tuple(v)]) for i, v in enumerate(np.round(mesh.vertices, 9)) if tuple(v) in index]
    assert len(kept) > 0.5 * len(mesh.vertices)
    new, old = np.array(kept).T
    np.testing.assert_allclose(mesh.uv[new], full.uv[old], atol=1e-9)
    np.testing.assert_array_equal(mesh.pixels[new], full.pixels[old])
    np.testing.assert_array_equal(mesh.colors[new], full.colors[old])
    tri = mesh.vertices[mesh.faces]
    face_normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert np.all(-np.einsum("fc,fc->f", face_normals, tri.mean(1)) > 0)  # still facing the camera


def test_face_fraction_is_checked():
    with pytest.raises(ValueError, match="face_fraction"):
        MeshConfig(face_fraction=0.0)


def test_compacting_faces_equals_numpys_unique_with_inverse():
    from recon.core.mesh import _compact

    rng = np.random.default_rng(0)
    faces = rng.integers(0, 5000, (3000, 3))
    used, renumbered = _compact(faces, 5000)
    expected_used, inverse = np.unique(faces, return_inverse=True)
    np.testing.assert_array_equal(used, expected_used)
    np.testing.assert_array_equal(renumbered, inverse.reshape(-1, 3))


def numpy_cuts(faces, depth, normals_cv, weight_right, weight_up, config, width):
    """The three cut tests in plain numpy, gathered per face: the oracle of the compiled kernel."""
    z = depth.ravel()[faces]
    rel_jump = (z.max(1) - z.min(1)) / z.min(1)
    cut = rel_jump > config.max_rel_depth_jump
    n = normals_cv.reshape(-1, 3)[faces]
    n = n / np.maximum(np.linalg.norm(n, axis=2, keepdims=True), 1e-12)
    for i, j in ((0, 1), (1, 2), (0, 2)):
        cut |= np.sum(n[:, i] * n[:, j], axis=1) < np.cos(np.radians(config.max_normal_jump_deg))
    wr, wu = np.nan_to_num(weight_right, nan=0.5).ravel(), np.nan_to_num(weight_up, nan=0.5).ravel()
    edge = np.zeros(len(faces), dtype=bool)
    for i, j in ((0, 1), (1, 2), (0, 2)):
        p, q = np.minimum(faces[:, i], faces[:, j]), np.maximum(faces[:, i], faces[:, j])
        t = config.min_bini_weight
        edge |= (q - p == 1) & ((wr[p] < t) | (1 - wr[q] < t))
        edge |= (q - p == width) & ((1 - wu[p] < t) | (wu[q] < t))
    return cut | (edge & (rel_jump > config.bini_min_rel_depth_jump))


def test_the_compiled_cuts_equal_the_numpy_tests_face_for_face():
    from recon.core.mesh import _cut_faces, _grid_faces

    rng = np.random.default_rng(5)
    height, width = 60, 80
    depth = 2 + 0.05 * rng.standard_normal((height, width)) + 0.3 * (np.arange(width) > 40)
    normals = rng.standard_normal((height, width, 3)) * [0.3, 0.3, 1] - [0, 0, 2]
    weight_right, weight_up = rng.random((height, width)), rng.random((height, width))
    weight_right[rng.random((height, width)) < 0.1] = np.nan
    ok = rng.random((height, width)) > 0.05
    K = Intrinsics.from_fov(width, height, 60.0)
    faces = _grid_faces(ok, backproject(depth, K))
    config = MeshConfig()
    expected = numpy_cuts(faces, depth, normals, weight_right, weight_up, config, width)
    assert 0.05 < expected.mean() < 0.95
    np.testing.assert_array_equal(_cut_faces(faces, depth, normals, weight_right, weight_up, config, width), expected)
