"""recon-cues at its edges: camera files, the prediction cache, names and inputs that must stay untouched."""

import json
import struct

import numpy as np
import pytest
from PIL import Image

from recon.cues.cli import main as recon_cues
from tests.conftest import tiny_predictor_options
from tests.recon.test_cues import HEIGHT, WIDTH, exported_stem, save_images_and_cues, scene, write_colmap_text  # noqa: F401


def one_error_line(capsys, *fragments):
    err = [line for line in capsys.readouterr().err.strip().splitlines() if "warning" not in line]
    assert len(err) == 1 and err[0].startswith("recon-cues: error: "), err
    for fragment in fragments:
        assert fragment in err[0], err[0]
    return err[0]


def snapshot(folder):
    return {p.relative_to(folder): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


@pytest.fixture
def workspace(scene, tmp_path):  # noqa: F811  (the scene fixture of test_cues)
    cue_scene, truth = scene
    save_images_and_cues(cue_scene, truth, tmp_path)
    write_colmap_text(tmp_path / "sparse", cue_scene, truth)
    return tmp_path


def cue_args(folder, fmt="nerfstudio", *extra):
    return [
        str(folder / "images"),
        str(folder / "out"),
        "--format",
        fmt,
        "--colmap",
        str(folder / "sparse"),
        "--depth-dir",
        str(folder / "depth"),
        "--normal-dir",
        str(folder / "normal"),
        "--depth-kind",
        "metric",
        "--quiet",
        *extra,
    ]


# --------------------------------------------------------------------------- camera sources


def test_damaged_colmap_models_are_one_line_errors(workspace, capsys):
    binary = workspace / "bin"
    binary.mkdir()
    (binary / "cameras.bin").write_bytes(
        struct.pack("<Q", 1) + struct.pack("<iiQQ", 1, 1, WIDTH, HEIGHT) + struct.pack("<4d", 70, 72, 32, 24)
    )
    (binary / "images.bin").write_bytes(
        struct.pack("<Q", 1)
        + struct.pack("<i7di", 1, 1, 0, 0, 0, 0, 0, 0, 1)
        + b"view_a.png\0"
        + struct.pack("<Q", 1 << 40)
    )
    argv = cue_args(workspace)
    argv[argv.index("--colmap") + 1] = str(binary)
    assert recon_cues(argv) == 2
    one_error_line(capsys, "claims 1099511627776 observations", "images.bin")
    assert not (workspace / "out").exists()


def test_duplicate_and_mismatched_image_names(workspace, capsys):
    images = (workspace / "sparse" / "images.txt").read_text().splitlines()
    (workspace / "sparse" / "images.txt").write_text("\n".join(images + images[1:3]) + "\n")  # view_a twice
    assert recon_cues(cue_args(workspace)) == 2
    one_error_line(capsys, "image 'view_a.png' appears twice")
    (workspace / "sparse" / "images.txt").write_text(
        "\n".join(line.replace(" view_a.png", " rigA/view_a.png") for line in images) + "\n"
    )
    assert recon_cues(cue_args(workspace)) == 2
    one_error_line(capsys, "no camera for view_a.png", "'rigA/view_a.png': names are matched by path")


def test_images_in_sub_folders_match_colmap_names_by_path(workspace, capsys):
    images = (workspace / "sparse" / "images.txt").read_text()
    (workspace / "sparse" / "images.txt").write_text(images.replace(" view_a.png", " rigA/view_a.png"))
    (workspace / "images" / "rigA").mkdir()
    (workspace / "images" / "view_a.png").rename(workspace / "images" / "rigA" / "view_a.png")
    (workspace / "depth" / "rigA").mkdir()
    (workspace / "depth" / "view_a.npy").rename(workspace / "depth" / "rigA" / "view_a.npy")
    (workspace / "normal" / "rigA").mkdir()
    (workspace / "normal" / "view_a.npy").rename(workspace / "normal" / "rigA" / "view_a.npy")
    assert recon_cues(cue_args(workspace)) == 0
    mapping = json.loads((workspace / "out" / "frames.json").read_text())["frames"]
    assert sorted(f["source"] for f in mapping) == ["rigA/view_a.png", "view_b.png", "view_c.png"]


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda meta: meta.pop("fl_x"), "no usable 'fl_x'"),
        (lambda meta: meta["frames"][0].update(transform_matrix=[[1, 0], [0, 1]]), "rigid 4x4"),
        (lambda meta: meta["frames"][0].update(file_path="../../etc/passwd"), "outside the image folder"),
        (lambda meta: meta.update(fl_y="wide"), "no usable 'fl_y'"),
        (lambda meta: meta.update(frames=[]), "the 'frames' list is empty"),
        (lambda meta: meta.update(frames={"view_a": {}}), "no 'frames' list"),
        (
            lambda meta: meta["frames"][2].update(file_path="./images/view_a.png"),
            "two frames are the image 'view_a.png'",
        ),
        (lambda meta: meta.update(fl_x=1e-300, fl_y=1e-300), "has focal lengths fx=1e-300"),
        (lambda meta: meta.update(fl_x=1e300), "has focal lengths fx=1e+300"),
        (lambda meta: meta.update(cx=1e12), "has the principal point (1e+12"),
        (lambda meta: meta["frames"][1]["transform_matrix"][0].__setitem__(3, 1e200), "has the camera centre"),
        (lambda meta: meta.update(w=10**12), "has an image of 1000000000000x"),
    ],
)
def test_bad_transforms_json(workspace, capsys, edit, message):
    meta = {
        "camera_model": "OPENCV",
        "fl_x": 70.0,
        "fl_y": 72.0,
        "cx": 30.8,
        "cy": 25.6,
        "w": WIDTH,
        "h": HEIGHT,
        "frames": [
            {"file_path": f"images/{name}.png", "transform_matrix": np.eye(4).tolist()}
            for name in ("view_a", "view_b", "view_c")
        ],
    }
    edit(meta)
    (workspace / "transforms.json").write_text(json.dumps(meta))
    argv = cue_args(workspace)
    argv[argv.index("--colmap") : argv.index("--colmap") + 2] = ["--transforms", str(workspace / "transforms.json")]
    assert recon_cues(argv) == 2
    one_error_line(capsys, message, "transforms.json")
    (workspace / "transforms.json").write_text("{not json")
    assert recon_cues(argv) == 2
    one_error_line(capsys, "not valid JSON")
    (workspace / "transforms.json").write_text(json.dumps({**meta, "camera_model": "x" * 5_000_000}))
    assert recon_cues(argv) == 2  # a value quoted from a hostile file is cut, the file named whole
    line = one_error_line(capsys, "camera model xxx", "transforms.json")
    assert "characters ...]" in line and len(line) < 1000
    text = json.dumps(meta)  # json.loads would keep the second list silently
    (workspace / "transforms.json").write_text(text[:-1] + ', "frames": []}')
    assert recon_cues(argv) == 2
    one_error_line(capsys, "the key 'frames' appears twice")


# --------------------------------------------------------------------------- inputs are sacred


def test_an_export_that_would_overwrite_an_input_is_refused_before_any_work(workspace, capsys):
    # The user's own images folder happens to hold the name the nerfstudio export gives frame 0.
    (workspace / "images" / "images").mkdir()
    (workspace / "images" / "view_a.png").rename(workspace / "images" / "images" / "frame_000000.png")
    for cue in ("depth", "normal"):
        (workspace / cue / "images").mkdir()
        (workspace / cue / "view_a.npy").rename(workspace / cue / "images" / "frame_000000.npy")
    model = workspace / "sparse" / "images.txt"
    model.write_text(model.read_text().replace(" view_a.png", " images/frame_000000.png"))
    before = snapshot(workspace)
    argv = cue_args(workspace)
    argv[1] = str(workspace / "images")  # export into the image folder itself
    assert recon_cues(argv) == 2
    one_error_line(capsys, "refusing to overwrite the input", "frame_000000.png")
    assert snapshot(workspace) == before


def test_two_images_reading_one_cue_file_are_refused(workspace, capsys):
    Image.open(workspace / "images" / "view_a.png").save(workspace / "images" / "view_a.jpg")
    argv = cue_args(workspace)
    argv[argv.index("--colmap") : argv.index("--colmap") + 2] = []
    assert recon_cues(argv) == 2
    one_error_line(capsys, "view_a.jpg and view_a.png would both read the depth cue view_a.npy")


@pytest.mark.parametrize(
    "kind, depth, message",
    [
        ("metric", np.full((HEIGHT, WIDTH), np.nan), "only 0% of its pixels hold usable depth (finite, positive"),
        ("metric", np.zeros((HEIGHT, WIDTH)), "only 0% of its pixels hold usable depth (finite, positive"),
        ("metric", -np.linspace(1, 2, HEIGHT * WIDTH).reshape(HEIGHT, WIDTH), "only 0% of its pixels"),
        ("metric", np.full((HEIGHT, WIDTH), 1e300), "only 0% of its pixels hold usable depth"),
        ("affine", np.zeros((HEIGHT, WIDTH)), "it holds one value (0) on every usable pixel"),
        ("affine", np.full((HEIGHT, WIDTH), np.inf), "only 0% of its pixels hold usable depth (finite, below"),
    ],
)
def test_an_unusable_depth_cue_is_refused_naming_the_frame_and_the_file(workspace, capsys, kind, depth, message):
    np.save(workspace / "depth" / "view_b.npy", depth)
    assert recon_cues(cue_args(workspace, "nerfstudio", "--depth-kind", kind)) == 2
    one_error_line(capsys, f"frame view_b.png: the depth cue is not usable: {message}", "depth/view_b.npy")
    assert not (workspace / "out").exists()


# --------------------------------------------------------------------------- the prediction cache


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    from geowizard.testing import save_tiny_checkpoint

    return save_tiny_checkpoint(tmp_path_factory.mktemp("tiny"))


def predicted_args(folder, checkpoint, *extra):
    return [
        str(folder / "images"),
        str(folder / "out"),
        "--format",
        "nerfstudio",
        "--colmap",
        str(folder / "sparse"),
        *tiny_predictor_options(checkpoint),
        "--quiet",
        *extra,
    ]


@pytest.mark.slow
def test_the_cache_is_keyed_on_every_setting_and_never_trusts_a_bad_entry(
    workspace, tiny_checkpoint, capsys, monkeypatch
):
    from geowizard.config import PredictorConfig

    calls = []
    real = PredictorConfig.load_pipeline

    def counting(self, **kwargs):
        pipe = real(self, **kwargs)

        def predict(*args, **options):
            calls.append(options["seed"])
            return pipe(*args, **options)

        return predict

    monkeypatch.setattr(PredictorConfig, "load_pipeline", counting)
    assert recon_cues(predicted_args(workspace, tiny_checkpoint)) == 0
    assert len(calls) == 3
    assert recon_cues(predicted_args(workspace, tiny_checkpoint)) == 0
    assert len(calls) == 3  # all cached
    for extra in (["--seed", "4"], ["--domain", "object"], ["--steps", "2"], ["--processing-res", "48"]):
        before = len(calls)
        assert recon_cues(predicted_args(workspace, tiny_checkpoint, *extra)) == 0
        assert len(calls) == before + 3, extra  # other settings: predicted again
    entries = sorted((workspace / "out" / ".cue_cache").iterdir())
    entries[0].write_bytes(b"garbage")
    np.save(entries[1].with_suffix(".npy"), np.array([None]), allow_pickle=True)
    entries[1].with_suffix(".npy").rename(entries[1])  # a pickled file under an entry's name
    before = len(calls)
    argv = predicted_args(workspace, tiny_checkpoint)
    argv.remove("--quiet")
    assert recon_cues(argv) == 0
    err = capsys.readouterr().err
    assert len(calls) - before <= 2 and "Traceback" not in err
    capsys.readouterr()
    argv = predicted_args(workspace, tiny_checkpoint)
    argv[argv.index("--checkpoint") + 1] = str(workspace / "nonexistent")
    assert recon_cues(argv) == 2
    one_error_line(capsys, "no such GeoWizard checkpoint folder")


# --------------------------------------------------------------------------- names consumers sort


def test_dnsplatter_normals_belong_to_their_view_whatever_the_user_names(workspace, capsys):
    from natsort import natsorted

    names = {"view_a": "hall_3", "view_b": "hall_10", "view_c": "hall_12"}
    for old, new in names.items():
        (workspace / "images" / f"{old}.png").rename(workspace / "images" / f"{new}.png")
        for cue in ("depth", "normal"):
            (workspace / cue / f"{old}.npy").rename(workspace / cue / f"{new}.npy")
    model = workspace / "sparse" / "images.txt"
    text = model.read_text()
    for old, new in names.items():
        text = text.replace(f" {old}.png", f" {new}.png")
    model.write_text(text)
    assert recon_cues(cue_args(workspace, "dn-splatter")) == 0
    out = workspace / "out"
    images = sorted(p.name for p in (out / "images").iterdir())  # nerfstudio: sorted file names
    normals = natsorted(p.name for p in (out / "normals_from_pretrain").iterdir())  # dn-splatter: natural sort
    assert images == normals and images == sorted(images, key=str.lower)
    for image_name, normal_name in zip(images, normals):
        source = next(
            f["source"]
            for f in json.loads((out / "frames.json").read_text())["frames"]
            if f"{f['frame']}.png" == image_name
        )
        rgb = np.asarray(Image.open(out / "images" / image_name))
        np.testing.assert_array_equal(rgb, np.asarray(Image.open(workspace / "images" / source)))
        stored = np.load(workspace / "normal" / source.replace(".png", ".npy"))
        png = np.asarray(Image.open(out / "normals_from_pretrain" / normal_name)) / 255.0 * 2 - 1
        valid = np.linalg.norm(stored, axis=-1) > 0.5
        assert np.abs(png[valid] - stored[valid]).max() < 0.008


def test_an_export_into_its_own_image_folder_ignores_its_earlier_outputs(workspace):
    argv = cue_args(workspace)
    argv[1] = str(workspace / "images")  # OUT is the image folder: the export writes images/images/...
    assert recon_cues(argv) == 0
    first = json.loads((workspace / "images" / "frames.json").read_text())["frames"]
    assert recon_cues(argv) == 0  # the exported frames are not new inputs
    again = json.loads((workspace / "images" / "frames.json").read_text())["frames"]
    assert first == again and len(again) == 3
