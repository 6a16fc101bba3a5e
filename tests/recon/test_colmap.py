"""COLMAP readers against hostile models: every failure is an InputError naming the file, none hangs or allocates."""

import re
import struct

import numpy as np
import pytest

from recon.errors import InputError
from recon.io.colmap import read_colmap_model

CAMERA_TXT = "1 PINHOLE 64 48 70 72 32 24\n"
POSE = "1 1 0 0 0 5 6 7"  # image id, quaternion (w, x, y, z), translation


def binary_model(folder, *, images=None, cameras=None, points=b""):
    """A binary model; ``images``/``cameras`` are raw bytes (default: one camera, one image)."""
    folder.mkdir(exist_ok=True)
    if cameras is None:
        cameras = struct.pack("<Q", 1) + struct.pack("<iiQQ", 1, 1, 64, 48) + struct.pack("<4d", 70, 72, 32, 24)
    if images is None:
        images = struct.pack("<Q", 1) + image_record(1, b"a.png", n_points=0)
    (folder / "cameras.bin").write_bytes(cameras)
    (folder / "images.bin").write_bytes(images)
    if points:
        (folder / "points3D.bin").write_bytes(points)
    return folder


def image_record(image_id, name, *, qvec=(1.0, 0, 0, 0), n_points=0, camera_id=1):
    record = struct.pack("<i7di", image_id, *qvec, 0.0, 0.0, 0.0, camera_id) + name + b"\0"
    return record + struct.pack("<Q", n_points) + struct.pack("<ddq", 0, 0, -1) * n_points


def text_model(folder, images, cameras=CAMERA_TXT, points=None):
    folder.mkdir(exist_ok=True)
    (folder / "cameras.txt").write_text(cameras)
    (folder / "images.txt").write_text(images)
    if points is not None:
        (folder / "points3D.txt").write_text(points)
    return folder


def refused(folder, match):
    with pytest.raises(InputError, match=match) as raised:
        read_colmap_model(folder)
    assert "\n" not in str(raised.value)
    return str(raised.value)


def test_a_good_binary_model_reads(tmp_path):
    point = (
        struct.pack("<QdddBBBd", 7, 1.0, 2.0, 3.0, 10, 20, 30, 0.5) + struct.pack("<Q", 1) + struct.pack("<ii", 1, 0)
    )
    model = read_colmap_model(binary_model(tmp_path, points=struct.pack("<Q", 1) + point))
    assert model.images[0].name == "a.png" and model.cameras[1].fx == 70
    np.testing.assert_array_equal(model.points[7], [1, 2, 3])
    np.testing.assert_array_equal(model.point_colors[7], [10, 20, 30])


def test_truncated_name_ends_instead_of_looping(tmp_path):
    images = struct.pack("<Q", 1) + struct.pack("<i7di", 1, 1, 0, 0, 0, 0, 0, 0, 1) + b"a_long_image_name.png"  # no NUL
    assert refused(binary_model(tmp_path, images=images), "without its terminating NUL").endswith("images.bin")


@pytest.mark.parametrize(
    "count, what", [(1 << 27, "observations"), (1 << 40, "observations"), (1 << 62, "observations")]
)
def test_huge_observation_counts_are_checked_against_the_file_size(tmp_path, count, what):
    images = (
        struct.pack("<Q", 1) + struct.pack("<i7di", 1, 1, 0, 0, 0, 0, 0, 0, 1) + b"a.png\0" + struct.pack("<Q", count)
    )
    refused(binary_model(tmp_path, images=images), f"claims {count} {what}")


@pytest.mark.parametrize(
    "file, data, match",
    [
        ("cameras", struct.pack("<Q", 1 << 40), "claims 1099511627776 cameras"),
        ("images", struct.pack("<Q", 1 << 40), "claims 1099511627776 images"),
        ("images", b"", "truncated at byte 0"),
        ("cameras", b"\x01\x00", "truncated at byte 0"),
        ("images", struct.pack("<Q", 1) + image_record(1, b"a.png") + b"junk", "4 unexpected bytes"),
    ],
)
def test_damaged_binary_files(tmp_path, file, data, match):
    refused(binary_model(tmp_path, **{file: data}), match)


def test_point_tracks_and_non_finite_points(tmp_path):
    head = struct.pack("<Q", 1) + struct.pack("<QdddBBBd", 7, 1.0, 2.0, 3.0, 1, 2, 3, 0.5)
    refused(binary_model(tmp_path, points=head + struct.pack("<Q", 1 << 62)), "track entries")
    nan_point = (
        struct.pack("<Q", 1) + struct.pack("<QdddBBBd", 7, np.nan, 2.0, 3.0, 1, 2, 3, 0.5) + struct.pack("<Q", 0)
    )
    refused(binary_model(tmp_path, points=nan_point), "3-D point 7 has non-finite coordinates")


@pytest.mark.parametrize("qvec", [(0.0, 0, 0, 0), (np.nan, 0, 0, 1), (np.inf, 0, 0, 0)])
def test_unusable_quaternions_name_the_image(tmp_path, qvec):
    images = struct.pack("<Q", 1) + image_record(1, b"rig/v.png", qvec=qvec)
    refused(binary_model(tmp_path, images=images), "image 'rig/v.png' has an unusable rotation quaternion")


def test_duplicates_and_unknown_cameras(tmp_path):
    two = struct.pack("<Q", 2) + image_record(1, b"a.png") + image_record(2, b"a.png")
    refused(binary_model(tmp_path / "dup", images=two), "image 'a.png' appears twice")
    other_camera = struct.pack("<Q", 1) + image_record(1, b"a.png", camera_id=99)
    refused(binary_model(tmp_path / "cam", images=other_camera), "uses camera id 99, which the model does not define")
    refused(text_model(tmp_path / "txt", f"{POSE} 1 a.png\n\n", cameras=CAMERA_TXT * 2), "camera id 1 appears twice")


@pytest.mark.parametrize(
    "images, match",
    [
        ("1 1 0 0\n\n", "line 1: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME"),
        (f"{POSE} 1 a.png\n1 2\n", "observations come in triples"),
        (f"{POSE} x a.png\n\n", "line 1: expected numbers"),
        (f"{POSE} 1 ../../etc/passwd\n\n", "not a path inside the image folder"),
        (f"{POSE} 1 /abs/a.png\n\n", "not a path inside the image folder"),
        ("1 0 0 0 0 0 0 0 1 a.png\n\n", "unusable rotation quaternion"),
        ("1 1 0 0 0 nan 0 0 1 a.png\n\n", "non-finite translation"),
    ],
)
def test_bad_text_lines_name_the_line(tmp_path, images, match):
    refused(text_model(tmp_path, images), match)


@pytest.mark.parametrize(
    "cameras, match",
    [
        ("1 PINHOLE 64 48 70\n", "line 1: expected CAMERA_ID MODEL"),
        ("1 PINHOLE 64 48 70 nan 32 24\n", "non-finite parameters"),
        ("1 PINHOLE 64 48 0 72 32 24\n", "non-positive focal"),
        ("1 PINHOLE 0 48 70 72 32 24\n", "implausible size"),
    ],
)
def test_bad_cameras(tmp_path, cameras, match):
    refused(text_model(tmp_path, f"{POSE} 1 a.png\n\n", cameras=cameras), match)


def test_names_are_paths_relative_to_the_image_folder(tmp_path):
    model = read_colmap_model(text_model(tmp_path, f"{POSE} 1 rigA/view_a.png\n\n{POSE} 1 view_a.png\n\n"))
    assert [image.name for image in model.images] == ["rigA/view_a.png", "view_a.png"]
    assert model.image("rigA/view_a.png") is model.images[0] and model.image("view_a.png") is model.images[1]
    with pytest.raises(KeyError):
        model.image("view_a")  # no match by stem any more


def test_a_blank_line_where_a_record_should_be_is_refused_not_a_record_dropped(tmp_path):
    shifted = f"{POSE} 1 a.png\n\n\n2 1 0 0 0 5 6 7 1 b.png\n\n"
    refused(text_model(tmp_path, shifted), "line 3: a blank line where an image record")


@pytest.mark.parametrize(
    "cameras, pose, match",
    [
        ("1 PINHOLE 64 48 1e-300 1e-300 32 24\n", POSE, "focal lengths fx=1e-300"),
        ("1 PINHOLE 64 48 1e300 1e300 32 24\n", POSE, "focal lengths fx=1e+300"),
        ("1 PINHOLE 64 48 70 72 1e12 24\n", POSE, "the principal point (1e+12"),
        (CAMERA_TXT, "1 1 0 0 0 1e200 0 0", "the camera centre"),
    ],
)
def test_implausible_cameras_are_refused_by_recon_cues_camera_source(tmp_path, cameras, pose, match):
    from recon.cues.cameras import cameras_from_colmap

    folder = text_model(tmp_path, f"{pose} 1 a.png\n\n", cameras=cameras)
    with pytest.raises(InputError, match=re.escape(match)) as raised:
        cameras_from_colmap(folder)
    assert "image 'a.png' has" in str(raised.value) and str(raised.value).endswith(str(folder))
