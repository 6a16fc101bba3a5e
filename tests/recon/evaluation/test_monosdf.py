"""The MonoSDF mesh protocol on analytic shapes: concentric spheres and a box hiding an inner cube."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from recon.evaluation.mesh_protocol import read_scene, refuse, render_depth, score_scene, vertex_metrics
from tests.recon.test_cues import look_at  # OpenCV camera-to-world (world y down)


def sphere(radius):
    mesh = trimesh.creation.icosphere(subdivisions=6)  # 40962 vertices, ~1.9 cm apart at r = 1
    return mesh.vertices * radius


def test_concentric_spheres():
    near = vertex_metrics(sphere(1.03), sphere(1.0))
    assert near.acc == pytest.approx(0.03, abs=0.003) and near.comp == pytest.approx(0.03, abs=0.003)
    assert near.precision == 1.0 and near.recall == 1.0 and near.fscore == 1.0
    assert near.chamfer_l1 == pytest.approx((near.acc + near.comp) / 2)
    far = vertex_metrics(sphere(1.06), sphere(1.0))
    assert far.precision == 0.0 and far.recall == 0.0 and far.fscore == 0.0


K = np.array([[80.0, 0, 59.5], [0, 80.0, 44.5], [0, 0, 1]])
POSES = np.array(
    [look_at(np.array(e, float), [0, 0, 0]) for e in ([2.5, 0, 0], [-2.5, 0, 0], [0, 0, 2.5], [0, 0, -2.5])]
)


def test_rendered_depth_is_z_depth():
    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(box.vertices.astype(np.float32)), o3d.core.Tensor(box.faces.astype(np.uint32)))
    depth = render_depth(scene, K, POSES[0], 120, 90)
    # the face x = 0.5 seen from x = 2.5 straight on: z-depth 2.0 wherever it is hit, not the ray length
    hit = depth > 0
    assert hit[45, 60] and np.allclose(depth[hit], 2.0, atol=1e-5)


def test_refusion_keeps_visible_faces_and_drops_a_hidden_inner_cube():
    outer = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    inner = trimesh.creation.box(extents=(0.3, 0.3, 0.3))
    both = trimesh.util.concatenate([outer, inner])
    vertices, faces = refuse(both.vertices, both.faces, POSES, K, width=120, height=90)
    assert len(faces) > 0
    on_inner = np.max(np.abs(vertices), axis=1) < 0.3
    assert not on_inner.any()  # nothing near the inner cube survives
    # the four side faces the cameras look at are kept
    for axis, sign in ((0, 1), (0, -1), (2, 1), (2, -1)):
        assert np.sum(np.abs(vertices[:, axis] - sign * 0.5) < 0.02) > 100


def write_scene(folder):
    """A MonoSDF scan folder: 40 pose files (every 10th valid, the rest -inf), colour intrinsics, scale 2."""
    (folder / "pose").mkdir(parents=True)
    (folder / "intrinsic").mkdir()
    for k in range(40):
        pose = POSES[k // 10] if k % 10 == 0 else np.full((4, 4), -np.inf)
        np.savetxt(folder / "pose" / f"{k}.txt", pose)
    K4 = np.eye(4)
    K4[:3, :3] = K
    np.savetxt(folder / "intrinsic" / "intrinsic_color.txt", K4)
    np.savez(folder / "cameras.npz", scale_mat_0=np.diag([2.0, 2.0, 2.0, 1.0]))
    return folder


def dense_box(size):
    box = trimesh.creation.box(extents=(size, size, size))
    return trimesh.Trimesh(*trimesh.remesh.subdivide_to_size(box.vertices, box.faces, max_edge=0.01))


@pytest.fixture
def small_renders(monkeypatch):
    """The protocol at 120x90 instead of ScanNet's 1296x968, so the tests run in seconds."""
    import recon.evaluation.mesh_protocol as monosdf

    original = monosdf.refuse
    monkeypatch.setattr(monosdf, "refuse", lambda v, f, poses, K, **kw: original(v, f, poses, K, width=120, height=90))


def test_a_scene_folder_and_the_whole_protocol(tmp_path, small_renders):
    scene = read_scene(write_scene(tmp_path))
    assert len(scene.poses) == 4  # every 10th of 0, 1, ..., 39 in numeric order (not 0, 1, 10, 11, ...)
    np.testing.assert_array_equal(scene.poses[1], POSES[1])
    pred = trimesh.creation.box(extents=(0.5, 0.5, 0.5))  # normalised coordinates: half size
    scores = score_scene(pred, dense_box(1.0), scene)
    assert scores.acc < 0.02 and scores.precision > 0.95


def test_recon_eval_mesh(tmp_path, small_renders, capsys):
    from recon.evaluation.cli import main

    trimesh.creation.box(extents=(0.5, 0.5, 0.5)).export(tmp_path / "pred.ply")
    trimesh.creation.box(extents=(0.45, 0.45, 0.45)).export(tmp_path / "smaller.ply")  # 5 cm inside, after scaling
    dense_box(1.0).export(tmp_path / "gt.obj")
    triples = []
    for name, pred in (("scan1", "pred.ply"), ("scan2", "smaller.ply")):
        scene = write_scene(tmp_path / name)
        triples += ["--pred-mesh", str(tmp_path / pred), "--gt-mesh", str(tmp_path / "gt.obj"), "--scene", str(scene)]
    assert main(["mesh", *triples, "--out", str(tmp_path / "out")]) == 0
    printed = capsys.readouterr().out
    assert "| GeoWizard (paper, mean of 4 scenes) | 0.033 | 0.042 | 0.038 | 80.0 | 70.7 | 75.1 |" in printed
    record = json.loads((tmp_path / "out" / "summary.json").read_text())
    scan1, scan2 = record["scenes"]["scan1"], record["scenes"]["scan2"]
    assert scan1["precision"] > 0.95 and scan2["acc"] > scan1["acc"] + 0.03  # the shrunken box is ~5 cm off
    assert record["mean"]["acc"] == pytest.approx((scan1["acc"] + scan2["acc"]) / 2)
    assert "| mean of 2 |" in printed
    assert main(["mesh", *triples[:6], "--scene", str(tmp_path / "scan2")]) == 2  # one --scene too many
    (tmp_path / "bad.ply").write_bytes(b"ply\nformat nonsense\n")
    assert main(["mesh", "--pred-mesh", str(tmp_path / "bad.ply"), *triples[2:6]]) == 2
    assert capsys.readouterr().err.count("recon-eval: error: ") == 2


@pytest.mark.parametrize(
    "file, content, message",
    [
        ("pose/10.txt", np.zeros((4, 4)), "not a rigid camera-to-world pose"),
        ("pose/20.txt", np.diag([2.0, 2.0, 2.0, 1.0]), "not a rigid camera-to-world pose"),
        ("intrinsic/intrinsic_color.txt", np.zeros((4, 4)), "finite, positive focal lengths"),
    ],
)
def test_a_singular_pose_or_camera_is_refused_naming_its_file(tmp_path, file, content, message):
    from recon.errors import InputError

    folder = write_scene(tmp_path / "scan1")
    np.savetxt(folder / file, content)
    with pytest.raises(InputError, match=message) as refused:
        read_scene(folder)
    assert refused.value.path == folder / file
    np.savez(write_scene(tmp_path / "scan2") / "cameras.npz", scale_mat_0=np.zeros((4, 4)))
    with pytest.raises(InputError, match="finite, invertible similarity"):
        read_scene(tmp_path / "scan2")
