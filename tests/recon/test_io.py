import numpy as np
import pytest
from PIL import Image

from recon.core.conventions import CONVENTIONS, convert_normals
from recon.errors import InputError
from recon.io.atomic import write_bytes_atomic
from recon.io.maps import read_depth, read_normals, write_depth, write_normals
from recon.io.outputs import atomic_output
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
    from recon.io.images import _read_png_array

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
    with pytest.raises(ValueError, match=r"npy or \.png"):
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


def test_an_exr_is_bounded_by_its_samples_before_it_is_decoded(tmp_path):
    OpenEXR = pytest.importorskip("OpenEXR")
    from recon.io.maps import MAX_EXR_CHANNELS, read_exr_channels

    planes = {name: np.full((10, 10), i, np.float32) for i, name in enumerate("ABCDEF")}
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    OpenEXR.File(header, planes).write(str(tmp_path / "six.exr"))
    channels = read_exr_channels(tmp_path / "six.exr", what="depth map", max_pixels=100 * 6 // MAX_EXR_CHANNELS)
    assert {name: float(plane.mean()) for name, plane in channels.items()} == {n: i for i, n in enumerate("ABCDEF")}
    with pytest.raises(InputError, match="6 channels of 10x10 pixels, more samples than 4 channels") as refused:
        read_exr_channels(tmp_path / "six.exr", what="depth map", max_pixels=100 * 6 // MAX_EXR_CHANNELS - 1)
    assert refused.value.path == tmp_path / "six.exr"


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
    with pytest.raises(RuntimeError), atomic_output(target) as tmp:
        tmp.write_bytes(b"half")
        raise RuntimeError("boom")
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.bin"]
    with pytest.raises(FileNotFoundError, match="does not exist"), atomic_output(tmp_path / "missing" / "x.bin"):
        pass
    write_bytes_atomic(target, b"new")
    assert target.read_bytes() == b"new" and sorted(p.name for p in tmp_path.iterdir()) == ["out.bin"]


def test_atomic_writes_get_the_usual_permissions(tmp_path):
    import os
    import stat

    from recon.io.atomic import write_bytes_atomic

    write_bytes_atomic(tmp_path / "f.bin", b"x")
    mask = os.umask(0)
    os.umask(mask)
    assert stat.S_IMODE((tmp_path / "f.bin").stat().st_mode) == 0o666 & ~mask


# --------------------------------------------------------------------------- bounded readers


def png_header_only(path, width, height):
    """A PNG whose header claims ``width`` x ``height`` RGB pixels, with almost no data (a decompression bomb)."""
    import struct
    import zlib

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    path.write_bytes(
        b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(b"\0" * 64)) + chunk(b"IEND", b"")
    )
    return path


def npy_header_only(path, shape, dtype="<f4"):
    """A valid .npy header for ``shape`` followed by no data."""
    import io

    buffer = io.BytesIO()
    np.lib.format.write_array_header_1_0(buffer, {"descr": dtype, "fortran_order": False, "shape": shape})
    path.write_bytes(buffer.getvalue())
    return path


@pytest.mark.parametrize("size", [(10000, 10000), (30000, 30000)])
def test_image_pixel_limit_is_checked_from_the_header(tmp_path, size):
    from recon.errors import InputError
    from recon.io.images import image_size, read_image

    path = png_header_only(tmp_path / "bomb.png", *size)
    assert path.stat().st_size < 200
    with pytest.raises(InputError, match="megapixels, over the limit of 64"):
        read_image(path)
    with pytest.raises(InputError, match="over the limit"):
        image_size(path)
    assert image_size(path, max_pixels=10**10) == size  # raised limit: the size is known without decoding
    with pytest.raises(InputError, match="over the limit"):
        read_normals(png_header_only(tmp_path / "n.png", *size), "opengl")


def test_npy_headers_are_checked_against_the_file_before_reading(tmp_path):
    from recon.errors import InputError
    from recon.io.files import read_npy

    with pytest.raises(InputError, match=r"claims \(100000, 100000\) float32 \(40000000000 bytes\).*holds 0 bytes"):
        read_npy(npy_header_only(tmp_path / "huge.npy", (100000, 100000)))
    (tmp_path / "empty.npy").write_bytes(b"")
    with pytest.raises(InputError, match=r"not a readable \.npy file"):
        read_depth(tmp_path / "empty.npy")
    np.save(tmp_path / "ok.npy", np.zeros((4, 5), np.float32))
    data = (tmp_path / "ok.npy").read_bytes()
    (tmp_path / "truncated.npy").write_bytes(data[:-3])
    with pytest.raises(InputError, match="truncated or damaged"):
        read_depth(tmp_path / "truncated.npy")
    np.save(tmp_path / "pickled.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(InputError, match="pickled"):
        read_npy(tmp_path / "pickled.npy")
    with pytest.raises(InputError, match=r"expected shape \(H, W, 3\)"):
        read_normals(tmp_path / "ok.npy", "opencv")
    np.save(tmp_path / "text.npy", np.array(["a", "b"]))
    with pytest.raises(InputError, match="dtype <U1"):
        read_npy(tmp_path / "text.npy")
    with pytest.raises(InputError, match="over the limit of 1e-05"):
        read_npy(tmp_path / "ok.npy", max_pixels=10)
    with pytest.raises(InputError, match="no such depth map file"):
        read_depth(tmp_path / "missing.exr")
    np.testing.assert_array_equal(read_depth(tmp_path / "ok.npy"), np.zeros((4, 5), np.float32))


def test_damaged_pngs_and_exrs_are_one_line_errors(tmp_path, capfd):
    from recon.errors import InputError

    (tmp_path / "fake.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    (tmp_path / "fake.exr").write_bytes(b"v/1\x01 garbage")
    Image.fromarray(np.zeros((4, 4), np.uint8)).save(tmp_path / "really.jpg", format="JPEG")
    (tmp_path / "jpeg.png").write_bytes((tmp_path / "really.jpg").read_bytes())
    write_normals(tmp_path / "n.png", _normals(48, 64), "opengl", bits=16)
    data = (tmp_path / "n.png").read_bytes()
    (tmp_path / "cut.png").write_bytes(data[: len(data) // 2])
    for name, read in (
        ("fake.png", lambda p: read_depth(p, scale=1000.0)),
        ("fake.exr", read_depth),
        ("jpeg.png", lambda p: read_normals(p, "opengl")),
        ("cut.png", lambda p: read_normals(p, "opengl")),
    ):
        with pytest.raises(InputError) as raised:
            read(tmp_path / name)
        assert str(raised.value).endswith(name) and "\n" not in str(raised.value)
    assert "Open3D" not in capfd.readouterr().err  # open3d's own warnings are silenced


def test_images_are_read_upright_by_their_exif_orientation(tmp_path):
    from recon.io.images import image_size, read_image

    stored = np.zeros((30, 40, 3), np.uint8)
    stored[0, 0] = (255, 0, 0)  # top-left pixel as stored
    exif = Image.Exif()
    exif[0x0112] = 6  # rotate 90° clockwise to display
    Image.fromarray(stored).save(tmp_path / "portrait.jpg", exif=exif, format="PNG")  # lossless, EXIF kept
    rgb, alpha = read_image(tmp_path / "portrait.jpg")
    assert rgb.shape == (40, 30, 3) and alpha is None
    assert rgb[0, -1, 0] > 200 and rgb[0, 0, 0] < 50  # the stored top-left is now top-right
    assert image_size(tmp_path / "portrait.jpg") == (30, 40)
    assert image_size(tmp_path / "portrait.jpg", upright=False) == (40, 30)


@pytest.mark.parametrize("suffix, orientation", [(".png", 6), (".png", None), (".jpg", 6), (".webp", None)])
def test_image_size_reads_the_header_and_exif_block_without_decoding_a_pixel(
    tmp_path, monkeypatch, suffix, orientation
):
    """Pillow's PNG reader decodes the whole image to look for EXIF when the header has none."""
    from PIL import Image, ImageFile

    from recon.io.images import image_size

    exif = Image.Exif()
    exif[0x0112] = orientation  # 6: rotated, the upright image is 30 wide, 40 high
    path = tmp_path / f"photo{suffix}"
    Image.new("RGB", (40, 30)).save(path, **({} if orientation is None else {"exif": exif.tobytes()}))

    decoded = []  # recorded, not raised: a reader may catch what a damaged file raises
    monkeypatch.setattr(ImageFile.ImageFile, "load", lambda image: decoded.append(image))
    upright = (30, 40) if orientation == 6 else (40, 30)
    assert image_size(path) == upright and image_size(path, upright=False) == (40, 30)
    assert decoded == []
    with pytest.raises(InputError, match="over the limit"):
        image_size(path, max_pixels=100)
