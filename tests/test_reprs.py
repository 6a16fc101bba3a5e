"""Results print short: sizes and counts, never the arrays they hold."""

import numpy as np
import pytest

import recon
from geowizard.output import Prediction
from recon.cues.frames import CueFrame, CueScene
from recon.io.maps import BiniInput
from recon.testing.synthetic import Sphere, render

K = recon.Intrinsics.from_fov(width=40, height=30, fov_x_deg=50.0)


def _short(value) -> str:
    text = repr(value)
    assert len(text) < 200 and "array(" not in text and "\n" not in text, text
    return text


@pytest.fixture(scope="module")
def sphere():
    depth, normals, mask = render(K, [Sphere((0.0, 0.0, 3.0), 1.0)])
    return depth, normals, mask


def test_stage_results(sphere):
    depth, normals, mask = sphere
    result = recon.integrate(normals, mask, K)
    assert _short(result).startswith(f"BiniResult(40x30, {result.iterations} iterations")
    mesh = recon.depth_to_mesh(np.where(mask, depth, np.nan), K, mask, normals_cv=normals)
    assert _short(mesh) == f"GridMesh({len(mesh.vertices)} vertices, {len(mesh.faces)} faces, frame opengl, normals)"
    assert "cue noise ratio" in _short(recon.fuse(normals, mask, K, depth_prior=np.where(mask, depth, 0.0))[1])


def test_inputs_and_scenes(sphere):
    depth, normals, mask = sphere
    frame = CueFrame(
        "rig/view_2.png",
        np.zeros((30, 40, 3), np.uint8),
        depth.astype(np.float32),
        normals.astype(np.float32),
        K,
        np.eye(4),
        mask,
    )
    assert _short(frame) == f"CueFrame('rig/view_2.png', 40x30, fx={K.fx:.1f}, {int(mask.sum())} mask pixels)"
    scene = CueScene.create([frame], "metric", points=np.zeros((5, 3)))
    assert _short(scene) == "CueScene(1 frames, metric depth, 5 points)"
    assert _short(BiniInput(normals, mask, None)) == f"BiniInput(40x30, {int(mask.sum())} mask pixels, orthographic)"


def test_prediction():
    members = np.zeros((3, 30, 40), np.float32)
    prediction = Prediction(
        members[0],
        np.zeros((30, 40, 3), np.float32),
        np.zeros((30, 40, 3), np.float32),
        uncertainty=members[0],
        depth_members=members,
        unet_evaluations=10,
    )
    assert _short(prediction) == (
        "Prediction(40x30, affine depth, normals in the opencv frame, uncertainty, 3 members, 10 UNet calls)"
    )
