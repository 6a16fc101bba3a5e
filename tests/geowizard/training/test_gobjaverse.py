"""The G-Objaverse adapter on views written in the release's layout from an exact synthetic object (spec §3.3)."""

import json

import numpy as np
import OpenEXR
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation

from geowizard.training.data.gobjaverse import BACKGROUND_DEPTH, GObjaverseDataset
from recon.errors import InputError
from recon.testing.example import example_scene

#: The camera's axes (x right, y down, z forward) in world coordinates, as the view JSON's rows.
AXES = Rotation.from_euler("xyz", [20, -35, 10], degrees=True).as_matrix().T


def write_view(folder, name="00000", *, negate=False):
    """One view of the synthetic object: RGBA png, camera json and the normal-depth EXR."""
    rendered = example_scene(64, 64, scene="object")
    hit = np.isfinite(rendered.depth_true)
    view = folder / name
    view.mkdir(parents=True)
    rgba = np.dstack([rendered.image, np.where(hit, 255, 0).astype(np.uint8)])
    Image.fromarray(rgba, "RGBA").save(view / f"{name}.png")
    K = rendered.intrinsics
    camera = {"x": AXES[0].tolist(), "y": AXES[1].tolist(), "z": AXES[2].tolist(), "origin": [0.3, -0.2, 0.25]}
    camera |= {"x_fov": 2 * np.arctan(K.width / 2 / K.fx), "y_fov": 2 * np.arctan(K.height / 2 / K.fy)}
    camera["bbox"] = [[-0.5, -0.5, -0.5], [0.5, 0.5, 0.5]]
    (view / f"{name}.json").write_text(json.dumps(camera))
    blender = np.einsum("ji,hwj->hwi", AXES, rendered.normals_cv) * (-1 if negate else 1)  # world, Blender axes
    channels = {"B": -blender[..., 1], "G": blender[..., 2], "R": -blender[..., 0]}  # Unity axes, OpenCV order
    channels["A"] = np.where(hit, rendered.depth_true, 0.0)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    OpenEXR.File(header, {k: v.astype(np.float32) for k, v in channels.items()}).write(str(view / f"{name}_nd.exr"))
    return rendered


def test_views_decode_to_the_objects_depth_and_opencv_normals_on_white(tmp_path):
    rendered = write_view(tmp_path / "obj1" / "campos_512_v4")
    sample = GObjaverseDataset(tmp_path, fit=None)[0]
    hit = np.isfinite(rendered.depth_true)
    assert sample.domain == "object" and sample.name == "campos_512_v4/00000" and sample.far_plane == BACKGROUND_DEPTH
    np.testing.assert_allclose(
        [sample.intrinsics.fx, sample.intrinsics.cx], [rendered.intrinsics.fx, rendered.intrinsics.cx], rtol=1e-9
    )
    valid = sample.valid
    assert valid.sum() > 0.95 * hit.sum() and not (valid & ~hit).any()  # grazing pixels may drop out, nothing else
    np.testing.assert_allclose(sample.depth[valid], rendered.depth_true[valid], rtol=1e-6)
    dot = np.sum(sample.normal[valid] * rendered.normals_cv[valid], axis=1)
    assert np.degrees(np.arccos(np.clip(dot, -1, 1))).max() < 0.05  # float32 rounding
    assert (sample.rgb[~hit] == 255).all()


def test_the_references_framing_scales_and_pads_with_the_camera(tmp_path):
    write_view(tmp_path / "obj1")
    plain = GObjaverseDataset(tmp_path, fit=None)[0]
    fitted = GObjaverseDataset(tmp_path, fit=(72, 96))[0]  # 64 -> 72 rows (x 1.125), 72 columns padded 12 + 12
    assert fitted.size == (72, 96) and not fitted.valid[:, :12].any() and not fitted.valid[:, -12:].any()
    assert (fitted.rgb[:, :12] == 255).all()
    K, F = plain.intrinsics, fitted.intrinsics
    assert F.fx == pytest.approx(K.fx * 1.125) and F.cx == pytest.approx((K.cx + 0.5) * 1.125 - 0.5 + 12)
    assert fitted.valid.sum() == pytest.approx(plain.valid.sum() * 1.125**2, rel=0.05)


def test_a_view_whose_normals_face_away_after_decoding_is_refused(tmp_path):
    write_view(tmp_path / "obj1", negate=True)  # e.g. a renderer that stores inward normals
    with pytest.raises(InputError, match="face away from the camera") as raised:
        GObjaverseDataset(tmp_path)[0]
    assert str(raised.value).endswith("00000_nd.exr")


@pytest.mark.parametrize(
    ("damage", "message", "culprit"),
    [
        ("no_exr", "the view has no 00000_nd.exr", "00000"),
        ("bad_json", "not a G-Objaverse camera", "00000.json"),
        ("no_fov", "not a G-Objaverse camera ('x_fov')", "00000.json"),
        ("bad_exr", "not a readable EXR G-Objaverse normal-depth file", "00000_nd.exr"),
    ],
)
def test_bad_views_are_one_line_errors_naming_the_file(tmp_path, damage, message, culprit):
    write_view(tmp_path / "obj1")
    view = tmp_path / "obj1" / "00000"
    if damage == "no_exr":
        (view / "00000_nd.exr").unlink()
    elif damage == "bad_json":
        (view / "00000.json").write_text("{not json")
    elif damage == "no_fov":
        values = json.loads((view / "00000.json").read_text())
        del values["x_fov"]
        (view / "00000.json").write_text(json.dumps(values))
    else:
        (view / "00000_nd.exr").write_bytes(b"v/1\x01 truncated")
    with pytest.raises(InputError, match=message.replace("(", r"\(").replace(")", r"\)")) as raised:
        GObjaverseDataset(tmp_path)[0]
    assert str(raised.value).count("\n") == 0 and str(raised.value).endswith(culprit)
