"""The reference's own data layout (spec §3.2, §3.3), on a fixture written in it from exact synthetic scenes."""

import json
import pickle

import h5py
import numpy as np
import OpenEXR
import pytest
from PIL import Image

from geowizard.training.data.mixture import open_dataset
from geowizard.training.data.reference_layout import ReferenceDataset, read_metadata, reference_datasets
from recon.core.camera import pixel_rays
from recon.core.conventions import convert_normals
from recon.errors import InputError
from recon.testing.example import example_scene
from tests.geowizard.training.test_gobjaverse import write_view


def cam_in(K):
    """The reference's [fx, fy, cx, cy], half-pixel centres."""
    return np.array([K.fx, K.fy, K.cx + 0.5, K.cy + 0.5])  # a numpy array, as pickles often hold


def write_exr(path, channels):
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    OpenEXR.File(header, {k: v.astype(np.float32) for k, v in channels.items()}).write(str(path))


def write_reference_layout(root):
    """Hypersim (one frame complete, one with a complete window, one skipped), Replica, Ken Burns, the city set."""
    scene = example_scene(64, 48, scene="room")
    K, depth, normals = scene.intrinsics, scene.depth_true, scene.normals_cv
    (root / "files").mkdir(parents=True)
    Image.fromarray(scene.image).save(root / "files" / "rgb.png")

    entries = []
    with h5py.File(root / "files" / "depth.hdf5", "w") as f:
        f["dataset"] = depth.astype(np.float32)
    with h5py.File(root / "files" / "normal.hdf5", "w") as f:
        f["dataset"] = convert_normals(normals, "opencv", "opengl").astype(np.float32)
    window = {"state": False, "is_crop": True, "crop_size": [4, 44, 8, 56]}
    for name, complete in (("full", {"state": True}), ("window", window), ("skip", {"state": False, "is_crop": False})):
        meta = {"rgbs": {"rgb_tonemap": "files/rgb.png"}, "depth": "files/depth.hdf5", "normal": "files/normal.hdf5"}
        meta |= {"cam_in": cam_in(K), "is_complete": complete}
        (root / "files" / f"{name}.pkl").write_bytes(pickle.dumps(meta))
        entries.append({"meta_data": f"files/{name}.pkl"})
    (root / "Hypersim" / "annotations").mkdir(parents=True)
    (root / "Hypersim" / "annotations" / "annos_all.json").write_text(json.dumps({"files": entries}))

    stored = np.rint(depth * 512).astype(np.uint16)
    Image.fromarray(stored).save(root / "files" / "replica_depth.png")
    coded = np.rint((normals + 1) / 2 * 255).astype(np.uint8)
    coded[:4, :4] = 128  # the reference's "no normal" code
    Image.fromarray(coded).save(root / "files" / "replica_normal.png")
    meta = {"rgb": "files/rgb.png", "depth": "files/replica_depth.png", "normal": "files/replica_normal.png"}
    meta |= {"cam_in": cam_in(K).tolist(), "is_complete": True, "invalid_num": 0}
    (root / "files" / "replica.pkl").write_bytes(pickle.dumps(meta))
    (root / "replica" / "annotations").mkdir(parents=True)
    (root / "replica" / "annotations" / "annos_all.json").write_text(
        json.dumps({"files": [{"meta_data": "files/replica.pkl"}]})
    )

    write_exr(root / "files" / "kb_depth.exr", {"Z": depth * 100})  # centimetres
    flipped_y = normals * np.array([1.0, -1.0, 1.0])
    write_exr(root / "files" / "kb_normal.exr", dict(zip("RGB", np.moveaxis(flipped_y, 2, 0))))
    meta = {side + "": "files/rgb.png" for side in ("rgb", "rgb_right")}
    meta |= {"depth": "files/kb_depth.exr", "depth_right": "files/kb_depth.exr", "normal": "files/kb_normal.exr"}
    meta |= {"normal_right": "files/kb_normal.exr", "cam_in": cam_in(K).tolist()}
    (root / "files" / "kb.pkl").write_bytes(pickle.dumps(meta))
    (root / "3d_ken_burns" / "annotations").mkdir(parents=True)
    (root / "3d_ken_burns" / "annotations" / "annos_all.json").write_text(
        json.dumps({"files": [{"meta_data": "files/kb.pkl"}]})
    )

    Image.fromarray(np.rint(depth * 128).astype(np.uint16)).save(root / "files" / "city_depth.png")
    Image.fromarray(np.rint((normals + 1) / 2 * 255).astype(np.uint8)).save(root / "files" / "city_normal.png")
    inline = {
        "rgb": "files/rgb.png",
        "depth": "files/city_depth.png",
        "normal": "files/city_normal.png",
        "cam_in": cam_in(K).tolist(),
    }
    (root / "simulation_disparity").mkdir()
    (root / "simulation_disparity" / "annos_all.json").write_text(json.dumps({"files": [{"meta_data": inline}]}))

    write_view(root / "objaverse_data" / "obj1", "00010")
    (root / "objaverse").mkdir()
    (root / "objaverse" / "annos_all.json").write_text(json.dumps(["objaverse_data/obj1"]))
    return scene


def angles(a, b):
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=-1), -1, 1)))


def test_each_dataset_decodes_to_planar_depth_and_opencv_normals_facing_the_camera(tmp_path):
    scene = write_reference_layout(tmp_path)
    hypersim = ReferenceDataset(tmp_path, "hypersim")
    assert (len(hypersim), hypersim.skipped) == (2, 1)  # the incomplete frame without a window is left out
    full = hypersim[0]
    assert full.intrinsics == scene.intrinsics and full.valid.all() and full.far_plane is None
    np.testing.assert_allclose(full.depth, scene.depth_true, rtol=1e-6)
    assert angles(full.normal, scene.normals_cv).max() < 0.05
    window = hypersim[1]  # rows 4-44, columns 8-56, then x1.2
    assert window.size == (48, 58) and window.intrinsics.fx == pytest.approx(scene.intrinsics.fx * 58 / 48)
    for kind, far, scale, count in (
        ("replica", 10.0, 1.5, 1),
        ("3d_ken_burns", 80.0, 1.5, 2),
        ("simulation_disparity", 510.0, 0.4, 1),
    ):
        dataset = ReferenceDataset(tmp_path, kind)
        sample = dataset[0]
        assert (
            len(dataset) == count and sample.far_plane == far and sample.size == (round(48 * scale), round(64 * scale))
        )
        assert sample.domain == ("indoor" if kind == "replica" else "outdoor")
        facing = np.einsum("hwc,hwc->hw", sample.normal, pixel_rays(sample.intrinsics))[sample.valid]
        assert (facing < 0).all()
        tolerance = 0.6 if kind != "3d_ken_burns" else 0.05  # 8-bit normal PNGs
        source = np.arange(sample.size[0]) * 48 // sample.size[0], np.arange(sample.size[1]) * 64 // sample.size[1]
        truth = scene.normals_cv[source[0]][:, source[1]]
        assert np.median(angles(sample.normal, truth)[sample.valid]) < tolerance
    assert not ReferenceDataset(tmp_path, "replica")[0].valid[:6, :6].all()  # the (128, 128, 128) pixels


def test_the_whole_layout_opens_as_one_concatenated_dataset_with_the_objaverse_listing(tmp_path):
    write_reference_layout(tmp_path)
    datasets = reference_datasets(tmp_path)
    assert [len(d) for d in datasets] == [2, 1, 2, 1, 1]
    mixed = open_dataset({"type": "reference", "path": tmp_path})
    assert len(mixed) == 7 and mixed[6].domain == "object" and mixed[6].size == (576, 768)
    only = open_dataset({"type": "reference", "path": tmp_path, "datasets": ["replica"]})
    assert len(only) == 1


def test_metadata_pickles_cannot_run_code(tmp_path):
    class Exploit:
        def __reduce__(self):
            return (eval, ("print('pwned')",))

    (tmp_path / "evil.pkl").write_bytes(pickle.dumps({"rgb": Exploit()}))
    with pytest.raises(InputError, match=r"refusing to load builtins\.eval") as raised:
        read_metadata(tmp_path / "evil.pkl")
    assert str(raised.value).endswith("evil.pkl")
    (tmp_path / "array.pkl").write_bytes(pickle.dumps({"cam_in": np.arange(4.0)}))
    assert read_metadata(tmp_path / "array.pkl")["cam_in"].tolist() == [0, 1, 2, 3]


def test_bad_layouts_are_one_line_errors_naming_the_file(tmp_path):
    with pytest.raises(InputError, match="no reference annotation files here"):
        reference_datasets(tmp_path)
    write_reference_layout(tmp_path)
    annotations = tmp_path / "replica" / "annotations" / "annos_all.json"
    annotations.write_text('{"files": 3}')
    with pytest.raises(InputError, match="must be a list") as raised:
        ReferenceDataset(tmp_path, "replica")
    assert str(raised.value).endswith("annos_all.json")
    (tmp_path / "files" / "kb.pkl").write_bytes(pickle.dumps({"rgb": "files/rgb.png"}))
    with pytest.raises(InputError, match="the metadata lacks a key"):
        ReferenceDataset(tmp_path, "3d_ken_burns")[0]
