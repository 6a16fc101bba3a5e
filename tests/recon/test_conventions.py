import itertools

import numpy as np
import pytest

from recon.core.conventions import CONVENTIONS, convert_normals


def _unit_normals(n=64, seed=0):
    v = np.random.default_rng(seed).normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    v[:, 2] = -np.abs(v[:, 2])  # facing the camera in OpenCV
    return v


# Independent description of each convention: where the OpenCV axes go.
# A camera-facing fronto-parallel wall in OpenCV is (0, 0, -1).
WALL = {
    "opencv": (0.0, 0.0, -1.0),
    "opengl": (0.0, 0.0, 1.0),
    "geowizard": (0.0, 0.0, 1.0),
    "omnidata": (0.5, 0.5, 0.0),
    "dsine": (0.0, 0.0, 1.0),
}
# A surface facing right (its normal points to image right, +x in OpenCV), tilted to the camera.
RIGHTWARD = np.array([0.6, 0.0, -0.8])
RIGHTWARD_IN = {
    "opencv": (0.6, 0.0, -0.8),
    "opengl": (0.6, 0.0, 0.8),
    "geowizard": (-0.6, 0.0, 0.8),
    "omnidata": (0.8, 0.5, 0.1),
    "dsine": (-0.6, 0.0, 0.8),
}
# A floor seen from above: its normal points up in the image, -y in OpenCV.
FLOOR_IN = {
    "opencv": (0.0, -0.6, -0.8),
    "opengl": (0.0, 0.6, 0.8),
    "geowizard": (0.0, 0.6, 0.8),
    "omnidata": (0.5, 0.2, 0.1),
    "dsine": (0.0, 0.6, 0.8),
}


@pytest.mark.parametrize("name", CONVENTIONS)
def test_known_vectors(name):
    for table, cv in ((WALL, (0.0, 0.0, -1.0)), (RIGHTWARD_IN, RIGHTWARD), (FLOOR_IN, (0.0, -0.6, -0.8))):
        np.testing.assert_allclose(convert_normals(np.array(cv), "opencv", name), table[name], atol=1e-12)
        np.testing.assert_allclose(convert_normals(np.array(table[name]), name, "opencv"), cv, atol=1e-12)


@pytest.mark.parametrize("src,dst", list(itertools.permutations(CONVENTIONS, 2)))
def test_round_trip_every_pair(src, dst):
    stored = convert_normals(_unit_normals(), "opencv", src)
    there = convert_normals(stored, src, dst)
    back = convert_normals(there, dst, src)
    np.testing.assert_allclose(back, stored, atol=1e-12)


def test_dtype_kept_and_input_not_modified():
    n = _unit_normals().astype(np.float32).reshape(8, 8, 3)
    before = n.copy()
    out = convert_normals(n, "opencv", "geowizard")
    assert out.dtype == np.float32 and out.shape == (8, 8, 3)
    np.testing.assert_array_equal(n, before)
    assert convert_normals(n, "opencv", "opencv") is not n


def test_unknown_convention_and_bad_shape():
    with pytest.raises(ValueError, match="unknown normal convention 'blender'"):
        convert_normals(np.zeros((2, 3)), "blender", "opencv")
    with pytest.raises(ValueError, match="normals"):
        convert_normals(np.zeros((2, 4)), "opengl", "opencv")
