"""Every reader on a format-faithful fixture: the (row, col) layout test and the planted-garbage test."""

from __future__ import annotations

import dataclasses
import re

import numpy as np
import pytest

from recon.errors import InputError
from recon.evaluation.datasets.archive import DataRoot
from recon.evaluation.datasets.kitti import KB_HEIGHT, KB_WIDTH
from recon.evaluation.datasets.nyuv2 import NyuMat, read_mat_split
from recon.evaluation.predictions import PredictionFolder
from recon.evaluation.protocols import get_benchmark, load_split
from recon.evaluation.runs import Source, evaluate
from recon.evaluation.scoring import EvalSettings
from recon.testing import miniatures as fixtures


def planted_score(tmp_path, benchmark, reader, split, samples, **settings):
    folder = fixtures.write_planted_predictions(samples, tmp_path / "pred")
    source = Source(folder=PredictionFolder(folder))
    return evaluate(benchmark, reader, split, source, tmp_path / "out", EvalSettings(**settings), progress=False)


def assert_perfect_depth(summary):
    assert summary["n_scored"] == summary["n"] and summary["n_missing"] == 0
    assert summary["metrics"]["abs_rel"] < 1e-12
    assert summary["metrics"]["delta1"] == 1.0


def assert_rgb_origin(sample, top=0, left=0):
    """The RGB pixel (i, j) holds the original frame's (row, col) = (i + top, j + left) mod 256."""
    height, width = sample.shape
    rows, cols = np.mgrid[0:height, 0:width]
    np.testing.assert_array_equal(sample.rgb[..., 0], (rows + top) % 256)
    np.testing.assert_array_equal(sample.rgb[..., 1], (cols + left) % 256)


@pytest.mark.parametrize("tar", [False, True])
def test_nyu_extract(tmp_path, tar):
    fixture = fixtures.write_nyu_folder(tmp_path, tar=tar)
    benchmark, reader, split, samples = fixtures.open_fixture("nyuv2-depth", fixture)
    assert [s.id for s in samples] == ["test/kitchen_0001/rgb_0001", "test/kitchen_0002/rgb_0003"]
    sample = samples[0]
    assert_rgb_origin(sample)
    rows, cols = np.mgrid[0:480, 0:640]
    inside = (rows >= 45) & (rows < 471) & (cols >= 41) & (cols < 601)
    assert not sample.depth_valid[~inside].any()  # Eigen crop
    assert not sample.depth_valid[100:110, 100:110].any()  # 10.5 m: above the cap
    good = sample.depth_valid
    # raw depth (not the constant 3 m filled map), millimetre-quantised
    np.testing.assert_allclose(sample.depth_gt[good], fixtures.encoded_depth(480, 640)[good], atol=5e-4)
    assert_perfect_depth(planted_score(tmp_path, benchmark, reader, split, samples))


@pytest.mark.parametrize("user_block", [True, False])
def test_nyu_mat_agrees_with_the_extract(tmp_path, user_block):
    fixture = fixtures.write_nyu_mat(tmp_path, user_block=user_block)
    reader = NyuMat(fixture.root)
    lines = read_mat_split(fixture.split)
    assert [reader.sample_id(line) for line in lines] == ["test/kitchen_0001/rgb_0001", "test/kitchen_0001/rgb_0003"]
    sample = reader.load(lines[0])
    assert_rgb_origin(sample)
    assert not sample.depth_valid[200:210, 300:310].any()  # raw depth's holes: the filled map was not used
    extract = fixtures.open_fixture("nyuv2-depth", fixtures.write_nyu_folder(tmp_path / "extract"))[3][0]
    both = sample.depth_valid & extract.depth_valid
    assert both.sum() > 0.9 * extract.depth_valid.sum()
    # half a millimetre of PNG quantisation, plus the float32 storage of the .mat
    assert np.abs(sample.depth_gt[both] - extract.depth_gt[both]).max() <= 5e-4 + 1e-6


def test_kitti_kb_crop_then_eigen_crop(tmp_path):
    fixture = fixtures.write_kitti(tmp_path)
    benchmark, reader, split, samples = fixtures.open_fixture("kitti-eigen", fixture)
    assert len(split.lines) == 2  # the None line is dropped
    for sample, (height, width) in zip(samples, fixture.sizes.values()):
        assert sample.shape == (KB_HEIGHT, KB_WIDTH)  # the prediction input is the crop
        top, left = height - KB_HEIGHT, (width - KB_WIDTH) // 2
        assert_rgb_origin(sample, top, left)
        rows, cols = np.mgrid[0:KB_HEIGHT, 0:KB_WIDTH]
        inside = (rows >= 117) & (rows < 321) & (cols >= 43) & (cols < 1172)
        assert not sample.depth_valid[~inside].any()
        expected = fixtures.encoded_depth(height, width)[top:, left : left + KB_WIDTH] * 2
        good = sample.depth_valid
        np.testing.assert_allclose(sample.depth_gt[good], expected[good], atol=1 / 512)
        assert sample.depth_gt.max() == 85.0 and not sample.depth_valid[sample.depth_gt >= 80].any()
    assert_perfect_depth(planted_score(tmp_path, benchmark, reader, split, samples))


def test_eth3d_raw_float_with_inf_and_subsampled_alignment(tmp_path):
    fixture = fixtures.write_eth3d(tmp_path)
    benchmark, reader, split, samples = fixtures.open_fixture("eth3d", fixture)
    sample = samples[0]
    assert sample.domain == "indoor"  # kicker
    assert not sample.depth_valid[::3, ::4].any() and sample.depth_valid.sum() == 40 * 60 - 14 * 15
    np.testing.assert_allclose(
        sample.depth_gt[sample.depth_valid], fixtures.encoded_depth(40, 60)[sample.depth_valid], rtol=1e-6
    )
    small = dataclasses.replace(benchmark, max_resolution=32)  # the subsampling path, at fixture size
    assert_perfect_depth(planted_score(tmp_path, small, reader, split, samples))
    (fixture.root / split.lines[0].split()[1]).write_bytes(b"\0" * 100)
    with pytest.raises(InputError, match="declares 100 bytes where 9,600 are expected"):
        reader.load(split.lines[0])


def test_scannet(tmp_path):
    fixture = fixtures.write_scannet(tmp_path)
    benchmark, reader, split, samples = fixtures.open_fixture("scannet-depth", fixture)
    sample = samples[0]
    assert sample.id == "scene0001_00/color/000000" and not sample.depth_valid[5:8, 5:8].any()
    good = sample.depth_valid  # layout: the depth of pixel (i, j) encodes (i, j), to the millimetre
    np.testing.assert_allclose(sample.depth_gt[good], fixtures.encoded_depth(48, 64)[good], atol=5e-4 + 1e-9)
    assert_perfect_depth(planted_score(tmp_path, benchmark, reader, split, samples))


def test_diode_file_mask_only_and_clip(tmp_path):
    fixture = fixtures.write_diode(tmp_path)
    benchmark, reader, split, samples = fixtures.open_fixture("diode-depth", fixture)
    assert [s.domain for s in samples] == ["indoor", "outdoor"]
    sample = samples[0]
    assert sample.depth_valid[3, 4] and sample.depth_gt[3, 4] == pytest.approx(0.4)  # under 0.6 m, mask 1: valid
    assert not sample.depth_valid[:2].any()
    assert_rgb_origin(sample)
    good = sample.depth_valid.copy()
    good[3, 4] = False
    np.testing.assert_allclose(sample.depth_gt[good], fixtures.encoded_depth(24, 32)[good], rtol=1e-6)
    summary = planted_score(tmp_path, benchmark, reader, split, samples)
    # the 0.4 m pixel: the aligned prediction is clipped up to 0.6 m, so that pixel alone errs by 50 %
    n_valid = sample.depth_valid.sum()
    assert summary["metrics"]["abs_rel"] == pytest.approx(
        (0.6 - sample.depth_gt[3, 4]) / sample.depth_gt[3, 4] / n_valid, rel=1e-9
    )


def test_dsine_png_and_ibims_exr(tmp_path):
    for exr, benchmark_id in ((False, "nyuv2-normal"), (True, "ibims-normal")):
        fixture = fixtures.write_dsine(tmp_path / benchmark_id, exr=exr)
        benchmark, reader, split, samples = fixtures.open_fixture(benchmark_id, fixture)
        sample = samples[0]
        assert not sample.normal_valid[:3].any() and sample.normal_valid[3:].all()
        expected = fixtures.random_normals((30, 40))
        tolerance = 1e-6 if exr else 1 / 255 + 1e-9
        np.testing.assert_allclose(sample.normal_gt[3:], expected[3:], atol=tolerance)  # converted to OpenCV
        assert sample.intrinsics.fx == 40.0 and sample.intrinsics.cx == 19.5
        summary = planted_score(tmp_path / benchmark_id, benchmark, reader, split, samples)
        assert summary["aggregation"] == "pooled" and summary["metrics"]["mean"] < 1e-5
        assert summary["metrics"]["a5"] == 100.0


def test_marigold_normals_layout_and_chw_predictions(tmp_path):
    fixture = fixtures.write_marigold_normals(tmp_path)
    benchmark, reader, split, samples = fixtures.open_fixture("nyuv2-normal-marigold", fixture)
    sample = samples[0]
    np.testing.assert_allclose(sample.normal_gt[2:], fixtures.random_normals((30, 40), seed=1)[2:], atol=1e-6)
    # a Marigold-layout prediction: <id>.npy in CHW order, OpenGL frame
    pred = tmp_path / "marigold_pred"
    (pred / "test").mkdir(parents=True)
    from recon.core.conventions import convert_normals

    np.save(pred / "test/000000_img.npy", convert_normals(sample.normal_gt, "opencv", "opengl").transpose(2, 0, 1))
    (pred / "predictions.json").write_text('{"layout": "marigold", "normal_convention": "opengl"}')
    summary = evaluate(
        benchmark, reader, split, Source(folder=PredictionFolder(pred)), tmp_path / "out", progress=False
    )
    assert summary["aggregation"] == "per-image" and summary["metrics"]["mean"] < 1e-4


def test_published_split_checksums_are_enforced(tmp_path):
    fixture = fixtures.write_scannet(tmp_path)
    benchmark = get_benchmark("scannet-depth")
    with pytest.raises(InputError, match="split checksum mismatch"):
        load_split(benchmark, DataRoot(fixture.root), fixture.split)
    assert not load_split(benchmark, DataRoot(fixture.root), fixture.split, custom=True).published


def test_generic_folder(tmp_path):
    root = tmp_path / "mine"
    (root / "a").mkdir(parents=True)
    fixtures._png(root / "a/one.png", fixtures.encoded_rgb(20, 30))
    np.save(root / "a/one_depth.npy", fixtures.encoded_depth(20, 30))
    np.save(root / "a/one_normal.npy", fixtures.random_normals((20, 30)))
    fixtures._png(root / "a/two.png", fixtures.encoded_rgb(20, 30))  # no ground truth: not a sample
    (root / "eval.json").write_text('{"domain": "object", "max_depth": 1.2}')
    for benchmark_id in ("folder-depth", "folder-normal"):
        benchmark = get_benchmark(benchmark_id)
        data = DataRoot(root)
        reader = benchmark.make_reader(data)
        split = load_split(benchmark, data)
        assert split.lines == ("a/one.png",)
        sample = reader.load(split.lines[0])
        assert sample.domain == "object" and not sample.depth_valid[sample.depth_gt == 0].any()
        assert sample.depth_valid.sum() == (fixtures.encoded_depth(20, 30) < 1.2).sum()
        summary = planted_score(tmp_path / benchmark_id, benchmark, reader, split, [sample])
        key = "abs_rel" if benchmark.task == "depth" else "mean"
        assert summary["metrics"][key] < 1e-6


def test_png_normal_lookup_equals_decoding_then_converting():
    from recon.core.conventions import convert_normals
    from recon.evaluation.datasets.dsine import png_normals

    raw = np.random.default_rng(4).integers(0, 256, (7, 9, 3), dtype=np.uint8)
    expected = convert_normals(raw.astype(np.float64) / 255.0 * 2.0 - 1.0, "dsine", "opencv")
    np.testing.assert_array_equal(png_normals(raw), expected)


def test_a_tar_root_read_from_many_threads_gives_each_member_its_own_bytes(tmp_path):
    import io
    import tarfile
    from concurrent.futures import ThreadPoolExecutor

    rng = np.random.default_rng(0)
    members = {f"m{i:03d}.bin": rng.bytes(int(rng.integers(20_000, 200_000))) for i in range(48)}
    with tarfile.open(tmp_path / "data.tar", "w") as tar:
        for name, data in members.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
    root = DataRoot(tmp_path / "data.tar")
    names = list(members) * 8
    with ThreadPoolExecutor(8) as pool:  # one archive, one file position: reads must not interleave
        read = list(pool.map(root.read, names))
    assert all(data == members[name] for name, data in zip(names, read))


@pytest.mark.parametrize("encoding", ["png", "exr"])
def test_omniobject3d_layout_camera_and_planted_garbage(tmp_path, encoding):
    fixture = fixtures.write_omniobject3d(tmp_path, normals=encoding)
    depth, normals_cv, hit = fixtures.sphere_view((36, 48), focal=60.0)
    benchmark, reader, split, samples = fixtures.open_fixture("omniobject3d-depth", fixture)
    assert split.lines == fixtures.open_fixture("omniobject3d-normal", fixture)[2].lines  # the root's listing
    assert [s.id for s in samples] == ["toy/toy_001/render/images/r_0", "toy/toy_001/render/images/r_1"]
    for sample in samples:  # view 1: Blender's frame-numbered files and a full file_path
        assert sample.domain == "object"
        assert_rgb_origin(sample)
        np.testing.assert_array_equal(sample.depth_valid, hit)  # alpha and the 65504 background
        np.testing.assert_allclose(sample.depth_gt[hit], depth[hit], rtol=2**-11)  # half-float z-depth
        assert (sample.intrinsics.fx, sample.intrinsics.cx, sample.intrinsics.cy) == pytest.approx((60.0, 23.5, 17.5))
    assert_perfect_depth(planted_score(tmp_path / "depth", benchmark, reader, split, samples))

    benchmark, reader, split, samples = fixtures.open_fixture("omniobject3d-normal", fixture)
    tolerance = 1e-6 if encoding == "exr" else 1 / 255 * 1.8  # 8-bit codes, then a rotation
    for sample in samples:  # each view's world normals, rotated by its own camera
        np.testing.assert_array_equal(sample.normal_valid, hit)
        np.testing.assert_allclose(sample.normal_gt[hit], normals_cv[hit], atol=tolerance)
    summary = planted_score(tmp_path / "normal", benchmark, reader, split, samples)
    assert summary["metrics"]["mean"] < 1e-5 and summary["metrics"]["a5"] == 100.0


def test_omniobject3d_focal_spans_the_longer_side(tmp_path):
    fixture = fixtures.write_omniobject3d(tmp_path, shape=(48, 36))  # portrait: Blender's 'auto' sensor fit
    sample = fixtures.open_fixture("omniobject3d-normal", fixture)[3][0]
    assert (sample.intrinsics.fx, sample.intrinsics.cx, sample.intrinsics.cy) == pytest.approx((60.0, 17.5, 23.5))
    _, normals_cv, hit = fixtures.sphere_view((48, 36), focal=60.0)
    np.testing.assert_allclose(sample.normal_gt[hit], normals_cv[hit], atol=1 / 255 * 1.8)


@pytest.mark.parametrize(
    ("encoding", "message"),
    [
        ("clipped", r"median \d+\.\d° .* a component at code 0.* cannot be scored"),
        ("camera", r"it agrees \(\d\.\d°\) if stored in camera \(OpenGL\) axes"),
    ],
)
def test_omniobject3d_normals_that_disagree_with_the_depth_are_refused(tmp_path, encoding, message):
    fixture = fixtures.write_omniobject3d(tmp_path, normals=encoding)
    split = fixtures.open_fixture("omniobject3d-depth", fixture)[2]  # the depth reads fine
    reader = get_benchmark("omniobject3d-normal").make_reader(DataRoot(fixture.root))
    with pytest.raises(InputError, match=message) as error:
        reader.load(split.lines[0])
    assert str(error.value).endswith("normals/r_0_normal.png")


@pytest.mark.parametrize(
    ("damage", "message", "names"),
    [
        (lambda r: (r / "transforms.json").write_text("{"), "not a Blender transforms.json", "transforms.json"),
        (
            lambda r: (r / "transforms.json").write_text('{"camera_angle_x": 0.7, "frames": []}'),
            "no frame 'r_0'",
            "transforms.json",
        ),
        (lambda r: (r / "depths/r_0_depth.exr").unlink(), "missing from the dataset", "r_0_depth.exr"),
        (
            lambda r: (r / "depths/r_0_depth.exr").write_bytes(b"\x76\x2f\x31\x01" + b"\0" * 40),
            "not a readable EXR",
            "r_0_depth.exr",
        ),
        (
            lambda r: (r / "depths/r_0_depth0001.exr").write_bytes((r / "depths/r_0_depth.exr").read_bytes()),
            "two files for one view (r_0_depth.exr and r_0_depth0001.exr)",
            "r_0_depth.exr",
        ),
        (
            lambda r: fixtures._png(r / "images/r_0.png", np.zeros((5, 5, 4), np.uint8)),
            "depth is (36, 48), the render (5, 5)",
            "r_0_depth.exr",
        ),
    ],
)
def test_omniobject3d_bad_files_name_themselves(tmp_path, damage, message, names):
    fixture = fixtures.write_omniobject3d(tmp_path)
    damage(fixture.root / "toy/toy_001/render")
    reader = get_benchmark("omniobject3d-depth").make_reader(DataRoot(fixture.root))
    with pytest.raises(InputError, match=re.escape(message)) as error:
        reader.load("toy/toy_001/render/images/r_0.png")
    assert str(error.value).endswith(names)


@pytest.mark.parametrize("mode", ["w:gz", "w"])
def test_a_member_declaring_more_than_the_pixel_limit_holds_is_refused_before_it_is_read(tmp_path, mode):
    """A few kilobytes of .tar.gz that expand to megabytes: refused by the member's declared size."""
    import io
    import tarfile

    from recon.evaluation.datasets.archive import HEADER_ALLOWANCE, MAX_BYTES_PER_PIXEL

    max_pixels = 10_000
    limit = MAX_BYTES_PER_PIXEL * max_pixels + HEADER_ALLOWANCE
    archive = tmp_path / f"data.tar{'.gz' if 'gz' in mode else ''}"
    with tarfile.open(archive, mode) as tar:
        for name, size in (("depth/big.png", limit + 1), ("depth/fits.npy", limit)):
            info = tarfile.TarInfo(name)
            info.size = size
            tar.addfile(info, io.BytesIO(bytes(size)))
    root = DataRoot(archive, max_pixels=max_pixels)
    with pytest.raises(InputError, match=r"declares 1,208,577 bytes, more than any map of at most 10,000 pixels"):
        root.read("depth/big.png")
    assert len(root.read("depth/fits.npy")) == limit
    folder = tmp_path / "folder"
    (folder / "depth").mkdir(parents=True)
    (folder / "depth" / "big.png").write_bytes(bytes(limit + 1))
    with pytest.raises(InputError, match="declares"):
        DataRoot(folder, max_pixels=max_pixels).read("depth/big.png")


@pytest.mark.parametrize("content", [b"MATLAB 5.0 garbage" + bytes(200), b"\x00" * 10, b"not a mat file at all"])
def test_a_garbage_splits_mat_is_one_input_error(tmp_path, content):
    path = tmp_path / "splits.mat"
    path.write_bytes(content)
    with pytest.raises(InputError, match=r"not a NYUv2 splits\.mat with testNdxs") as raised:
        read_mat_split(path)
    assert raised.value.path == path


def test_an_image_or_npy_member_longer_than_its_header_accounts_for_is_refused_before_it_is_read(tmp_path):
    """A valid 4x3 PNG followed by 3 MB, zeros named as an .npy: refused from the first bytes, in a tar and a folder."""
    import io
    import tarfile

    from PIL import Image

    folder = tmp_path / "folder"
    (folder / "depth").mkdir(parents=True)
    png = io.BytesIO()
    Image.fromarray(np.zeros((3, 4), np.uint16)).save(png, format="PNG")
    (folder / "depth" / "padded.png").write_bytes(png.getvalue() + bytes(3_000_000))
    (folder / "depth" / "zeros.npy").write_bytes(bytes(3_000_000))
    np.save(folder / "depth" / "fine.npy", np.ones((3, 4)))
    archive = tmp_path / "data.tar.gz"
    with tarfile.open(archive, "w:gz") as tar:
        tar.add(folder, arcname=".")
    for root in (DataRoot(folder), DataRoot(archive)):
        with pytest.raises(InputError, match=r"declares 3,000,\d+ bytes, more than a 4x3 image holds") as error:
            root.read_uint16("depth/padded.png")
        assert str(error.value).endswith("padded.png")
        with pytest.raises(InputError, match=r"not a readable \.npy file"):
            root.read_npy("depth/zeros.npy", ndim=(2,))
        np.testing.assert_array_equal(root.read_npy("depth/fine.npy", ndim=(2,)), np.ones((3, 4)))


def test_exr_and_json_members_that_do_not_begin_like_one_are_refused_from_their_first_bytes(tmp_path):
    folder = tmp_path / "folder"
    folder.mkdir()
    (folder / "normal.exr").write_bytes(bytes(3_000_000))
    (folder / "meta.json").write_bytes(bytes(3_000_000))
    (folder / "big.json").write_bytes(b"[" + b" " * (17 * 2**20) + b"]")
    (folder / "fine.json").write_bytes(b'\n {"a": 1}')
    root = DataRoot(folder)
    with pytest.raises(InputError, match=r"not an EXR file \(no EXR header\), .*normal\.exr$"):
        root.read("normal.exr", expect="exr")
    with pytest.raises(InputError, match=r"not a JSON file"):
        root.read("meta.json", expect="json")
    with pytest.raises(InputError, match=r"declares 17,825,794 bytes, more than a benchmark's JSON file holds"):
        root.read("big.json", expect="json")
    assert root.read("fine.json", expect="json") == b'\n {"a": 1}'
