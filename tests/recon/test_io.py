import numpy as np
import pytest

from recon.conventions import CONVENTIONS, convert_normals
from recon.io import atomic_output, read_depth, write_bytes_atomic, read_normals, write_depth, write_normals
from tests.conftest import shared_path


def _normals(h=12, w=17, seed=0):
    v = np.random.default_rng(seed).normal(size=(h, w, 3))
    v /= np.linalg.norm(v, axis=-1, keepdims=True)
    v[..., 2] = -np.abs(v[..., 2])
    return v.astype(np.float32)


@pytest.mark.parametrize("convention", CONVENTIONS)
@pytest.mark.parametrize("bits,tol", [(8, 1.0 / 255), (16, 1.0 / 65535)])
def test_png_round_trip_within_quantisation(tmp_path, convention, bits, tol):
    n = _normals()
    path = tmp_path / "n.png"
    write_normals(path, n, convention, bits=bits)
    back = read_normals(path, convention)
    assert back.shape == n.shape and back.dtype == np.float32
    # (n+1)/2 is quantised to 1/(2^bits - 1); n itself to twice that.
    assert np.abs(back - n).max() <= tol * 1.0001 + 1e-7


@pytest.mark.parametrize("convention", CONVENTIONS)
def test_npy_round_trip_exact_and_stored_in_convention(tmp_path, convention):
    n = _normals()
    path = tmp_path / "n.npy"
    write_normals(path, n, convention)
    np.testing.assert_array_equal(np.load(path), convert_normals(n, "opencv", convention))
    np.testing.assert_allclose(read_normals(path, convention), n, atol=1e-7)


def test_png_encoding_is_plus_one_over_two(tmp_path):
    n = np.zeros((2, 2, 3), np.float32)
    n[..., 2] = -1.0  # camera-facing wall, OpenCV
    write_normals(tmp_path / "w.png", n, "opengl", bits=8)
    from recon.io import _read_png_array

    stored = _read_png_array(tmp_path / "w.png")
    assert stored.dtype == np.uint8
    np.testing.assert_array_equal(stored[0, 0], [128, 128, 255])  # OpenGL wall = (0, 0, 1)


def test_reads_bini_16bit_normal_map():
    path = shared_path("diligent", "bear", "normal_map.png")
    n = read_normals(path, "opengl")
    assert n.shape == (512, 612, 3)
    from PIL import Image

    mask = np.asarray(Image.open(path.with_name("mask.png"))) > 0
    length = np.linalg.norm(n[mask], axis=-1)
    assert np.abs(length - 1).max() < 1e-3  # 16-bit precision, not Pillow's 8-bit truncation
    assert (n[mask][:, 2] < 0).mean() > 0.99  # facing the camera once in OpenCV


def test_normal_write_rejects_bad_values(tmp_path):
    n = _normals()
    n[0, 0] = np.nan
    with pytest.raises(ValueError, match="finite"):
        write_normals(tmp_path / "bad.png", n, "opencv")
    assert not list(tmp_path.iterdir())
    with pytest.raises(ValueError, match="npy or .png"):
        write_normals(tmp_path / "bad.jpg", _normals(), "opencv")
    with pytest.raises(ValueError, match="bit depth"):
        write_normals(tmp_path / "bad.png", _normals(), "opencv", bits=12)
    with pytest.raises(ValueError, match="unknown normal convention"):
        read_normals(tmp_path / "x.npy", "blender")


def test_depth_round_trips(tmp_path):
    rng = np.random.default_rng(3)
    depth = rng.uniform(0.5, 20.0, (9, 11)).astype(np.float32)
    depth[2, 3] = np.nan
    write_depth(tmp_path / "d.npy", depth)
    np.testing.assert_array_equal(read_depth(tmp_path / "d.npy"), depth)
    write_depth(tmp_path / "d.png", depth, scale=1000.0)
    back = read_depth(tmp_path / "d.png", scale=1000.0)
    assert np.isnan(back[2, 3])
    finite = np.isfinite(depth)
    assert np.abs(back[finite] - depth[finite]).max() <= 0.5e-3 + 1e-6
    write_depth(tmp_path / "d.exr", depth)
    np.testing.assert_array_equal(read_depth(tmp_path / "d.exr"), depth)


def test_depth_png_needs_scale_and_range(tmp_path):
    depth = np.full((4, 4), 70.0, np.float32)
    with pytest.raises(ValueError, match="scale"):
        write_depth(tmp_path / "d.png", depth)
    with pytest.raises(ValueError, match="65535"):
        write_depth(tmp_path / "d.png", depth, scale=1000.0)
    assert not list(tmp_path.iterdir())
    write_depth(tmp_path / "ok.png", depth, scale=100.0)
    with pytest.raises(ValueError, match="scale"):
        read_depth(tmp_path / "ok.png")


def test_atomic_output_leaves_nothing_on_failure(tmp_path):
    target = tmp_path / "out.bin"
    target.write_bytes(b"old")
    with pytest.raises(RuntimeError):
        with atomic_output(target) as tmp:
            tmp.write_bytes(b"half")
            raise RuntimeError("boom")
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.bin"]
    with pytest.raises(FileNotFoundError, match="does not exist"):
        with atomic_output(tmp_path / "missing" / "x.bin"):
            pass
    write_bytes_atomic(target, b"new")
    assert target.read_bytes() == b"new" and sorted(p.name for p in tmp_path.iterdir()) == ["out.bin"]


def test_atomic_writes_get_the_usual_permissions(tmp_path):
    import os
    import stat

    from recon.io import write_bytes_atomic

    write_bytes_atomic(tmp_path / "f.bin", b"x")
    mask = os.umask(0)
    os.umask(mask)
    assert stat.S_IMODE((tmp_path / "f.bin").stat().st_mode) == 0o666 & ~mask
