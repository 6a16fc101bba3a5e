"""Format-faithful miniature benchmarks, written on the fly (no data is shipped).

Each writer builds a tiny copy of a benchmark in its real layout and
encodings, and returns a :class:`Fixture`: the root, the split file and the
frames' encoded "truth", so that tests can check a reader end to end:

* **layout**: the RGB stores (row mod 256, col mod 256, 0) of the *original*
  frame, so a crop, transpose or offset error shows up as a wrong value;
* **planted garbage**: :func:`write_planted_predictions` writes a prediction
  equal to a·g + b on the valid pixels and garbage everywhere else, so a
  reader whose mask is right scores AbsRel = 0 and δ1 = 1.
"""

from __future__ import annotations

import io
import tarfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image


@dataclass(frozen=True)
class Fixture:
    """A miniature benchmark: ``root`` (folder or tar), its ``split`` file, and the frames' sizes before any crop."""

    root: Path
    split: Path
    sizes: dict


def encoded_rgb(height: int, width: int) -> np.ndarray:
    """(H, W, 3) uint8 holding (row mod 256, col mod 256, 0)."""
    rows, cols = np.mgrid[0:height, 0:width]
    return np.stack([rows % 256, cols % 256, np.zeros_like(rows)], axis=-1).astype(np.uint8)


def encoded_depth(height: int, width: int) -> np.ndarray:
    """Metres, distinct per (row, col): 1 + row / 100 + col / 10000 (below 10 m for frames up to 640 wide)."""
    rows, cols = np.mgrid[0:height, 0:width]
    return 1.0 + rows / 100.0 + cols / 10000.0


def _png(path: Path, array: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if array.dtype == np.uint16:
        Image.fromarray(array.astype(np.uint16)).save(path)  # Pillow writes mode I;16 PNGs
    else:
        Image.fromarray(array).save(path)


def _lines(path: Path, lines: list[str]) -> Path:
    path.write_text("\n".join(lines) + "\n")
    return path


def write_nyu_folder(base: Path, *, tar: bool = False, frames: int = 2, seed: int = 0) -> Fixture:
    """Marigold's NYU extract: ``test/<scene>/{rgb,depth,filled}_NNNN.png`` (uint16 mm), with holes and >10 m pixels."""
    rng = np.random.default_rng(seed)
    folder = base / "nyu_labeled_extracted"
    lines = []
    for k in range(1, frames + 1):
        scene = f"kitchen_{k:04d}"
        depth_mm = np.rint(encoded_depth(480, 640) * 1000).astype(np.uint16)
        depth_mm[rng.random((480, 640)) < 0.05] = 0
        depth_mm[100:110, 100:110] = 10500  # above the 10 m cap
        filled = np.full_like(depth_mm, 3000)
        names = [f"test/{scene}/{kind}_{2 * k - 1:04d}.png" for kind in ("rgb", "depth", "filled")]
        _png(folder / names[0], encoded_rgb(480, 640))
        _png(folder / names[1], depth_mm)
        _png(folder / names[2], filled)
        lines.append(" ".join(names))
    split = _lines(base / "nyu_test.txt", lines)
    root = folder
    if tar:
        root = tar_of(folder, base / "nyu_labeled_extracted.tar")
    return Fixture(root, split, {"frame": (480, 640)})


def write_nyu_mat(base: Path, *, user_block: bool = True) -> Fixture:
    """The official ``nyu_depth_v2_labeled.mat`` (HDF5, MATLAB axes reversed) and ``splits.mat``: 3 frames."""
    import h5py
    import scipy.io

    path = base / ("nyu_depth_v2_labeled.mat" if user_block else "nyu_plain.mat")
    rgb = encoded_rgb(480, 640)  # (H, W, 3)
    depth = encoded_depth(480, 640).astype(np.float32)
    raw = np.repeat(depth[None], 3, axis=0)
    raw[:, 200:210, 300:310] = 0.0  # holes in rawDepths only
    with h5py.File(path, "w", userblock_size=512 if user_block else 0) as f:
        f.create_dataset("images", data=np.repeat(rgb.transpose(2, 1, 0)[None], 3, axis=0))
        f.create_dataset("rawDepths", data=raw.transpose(0, 2, 1))
        f.create_dataset("depths", data=np.repeat(depth.T[None], 3, axis=0) + 1.0)
        refs = []
        for k, name in enumerate(["kitchen_0001", "office_0002", "kitchen_0001"]):
            refs.append(f.create_dataset(f"#refs#/s{k}", data=np.array([[ord(c)] for c in name], dtype=np.uint16)).ref)
        f.create_dataset("scenes", data=np.array([refs], dtype=h5py.ref_dtype))
    if user_block:
        with open(path, "r+b") as f:
            f.write(b"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: Mon Jan 1 00:00:00 2024 HDF5 schema 1.00 .")
    splits = base / "splits.mat"
    scipy.io.savemat(splits, {"testNdxs": np.array([[1.0], [3.0]]), "trainNdxs": np.array([[2.0]])})
    return Fixture(path, splits, {"frame": (480, 640)})


def write_kitti(base: Path) -> Fixture:
    """Two KITTI frames of different sizes (uint16 PNG depth / 256), a ``None`` line, >80 m pixels."""
    root = base / "kitti"
    lines = []
    for date, (height, width) in (("2011_09_26", (375, 1242)), ("2011_10_03", (370, 1224))):
        drive = f"{date}_drive_0001_sync"
        rgb = f"{date}/{drive}/image_02/data/0000000005.png"
        gt = f"{drive}/proj_depth/groundtruth/image_02/0000000005.png"
        depth = encoded_depth(height, width) * 2.0  # up to ~34 m
        depth[height - 100 : height - 90, 600:610] = 85.0  # above the 80 m cap, inside the Eigen crop
        stored = np.rint(depth * 256).astype(np.uint16)
        stored[::7, ::5] = 0  # no LiDAR return
        _png(root / rgb, encoded_rgb(height, width))
        _png(root / gt, stored)
        lines.append(f"{rgb} {gt} 721.5377")
    lines.insert(1, "2011_09_26/2011_09_26_drive_0001_sync/image_02/data/0000000006.png None 721.5377")
    return Fixture(root, _lines(base / "kitti_test.txt", lines), {"2011_09_26": (375, 1242), "2011_10_03": (370, 1224)})


def write_eth3d(base: Path) -> Fixture:
    """One ETH3D frame: a 40×60 JPG and its headerless float32 depth named ``.JPG``, with +inf holes."""
    root = base / "eth3d"
    rgb = "rgb/kicker/images/dslr_images/DSC_0001.JPG"
    gt = "depth/kicker_dslr_depth/kicker/ground_truth_depth/dslr_images/DSC_0001.JPG"
    (root / rgb).parent.mkdir(parents=True)
    Image.fromarray(encoded_rgb(40, 60)).save(root / rgb, quality=95)
    depth = encoded_depth(40, 60).astype("<f4")
    depth[::3, ::4] = np.inf
    (root / gt).parent.mkdir(parents=True)
    depth.tofile(root / gt)
    return Fixture(root, _lines(base / "eth3d.txt", [f"{rgb} {gt}"]), {"frame": (40, 60)})


def write_scannet(base: Path) -> Fixture:
    """One ScanNet frame: ``color/*.jpg`` and ``depth/*.png`` (uint16 mm), 48×64."""
    root = base / "scannet"
    rgb, gt = "scene0001_00/color/000000.jpg", "scene0001_00/depth/000000.png"
    (root / rgb).parent.mkdir(parents=True)
    Image.fromarray(encoded_rgb(48, 64)).save(root / rgb, quality=95)
    stored = np.rint(encoded_depth(48, 64) * 1000).astype(np.uint16)
    stored[5:8, 5:8] = 0
    _png(root / gt, stored)
    return Fixture(root, _lines(base / "scannet.txt", [f"{rgb} {gt}"]), {"frame": (48, 64)})


def write_diode(base: Path) -> Fixture:
    """Two DIODE samples (indoors and outdoor), 24×32: depth (H, W, 1), file mask, normals with zero rows."""
    root = base / "diode"
    lines = []
    for kind in ("indoors", "outdoor"):
        stem = f"{kind}/scene_00001/scan_00001/00001_00001_{kind}_000_000"
        _png(root / f"{stem}.png", encoded_rgb(24, 32))
        depth = encoded_depth(24, 32).astype(np.float32)
        depth[3, 4] = 0.4  # below the 0.6 m clip, mask 1: stays valid
        mask = np.ones((24, 32), dtype=np.float32)
        mask[:2] = 0
        normal = np.zeros((24, 32, 3), dtype=np.float32)
        normal[2:] = [0.0, 0.0, -1.0]
        np.save(root / f"{stem}_depth.npy", depth[..., None])
        np.save(root / f"{stem}_depth_mask.npy", mask)
        np.save(root / f"{stem}_normal.npy", normal)
        lines.append(f"{stem}.png {stem}_depth.npy {stem}_depth_mask.npy")
    return Fixture(root, _lines(base / "diode.txt", lines), {"frame": (24, 32)})


def random_normals(shape: tuple[int, int], seed: int = 0) -> np.ndarray:
    """Unit normals facing an OpenCV camera (z < 0), (H, W, 3) float64."""
    rng = np.random.default_rng(seed)
    n = rng.normal(size=(*shape, 3))
    n[..., 2] = -np.abs(n[..., 2]) - 0.5
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def write_dsine(base: Path, *, exr: bool = False, frames: int = 1, shape: tuple[int, int] = (30, 40)) -> Fixture:
    """A DSINE set: ``<name>_img.png``, ``_normal.png`` (8-bit, black = invalid) or iBims' EXR, ``_intrins.npy``.

    The first three rows of each frame are invalid; frame k's normals are ``random_normals(shape, seed=k)``.
    """
    from recon.core.conventions import convert_normals

    root = base / ("ibims" if exr else "nyuv2")
    height, width = shape
    lines = []
    for k in range(frames):
        name = f"ibims/corridor_{k + 1:02d}" if exr else f"test/{k:06d}"
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        _png(root / f"{name}_img.png", encoded_rgb(height, width))
        normal = convert_normals(random_normals(shape, seed=k), "opencv", "dsine")
        if exr:
            import OpenEXR

            stored = normal.astype(np.float32)
            stored[:3] *= 0.3  # ‖n‖ = 0.3: masked
            OpenEXR.File({"type": OpenEXR.scanlineimage}, {"RGB": stored}).write(str(root / f"{name}_normal.exr"))
        else:
            stored = np.rint((normal + 1) / 2 * 255).astype(np.uint8)
            stored[:3] = 0  # invalid
            _png(root / f"{name}_normal.png", stored)
        K = np.array([[width, 0, (width - 1) / 2], [0, width, (height - 1) / 2], [0, 0, 1]], dtype=np.float64)
        np.save(root / f"{name}_intrins.npy", K)
        lines.append(f"{name}_img.png")
    return Fixture(root, _lines(base / f"{root.name}.txt", lines), {"frame": shape})


def write_marigold_normals(base: Path) -> Fixture:
    """Marigold's normals copy: ``<name>_img.png`` and an HWC ``<name>_normal.npy`` (OpenGL frame)."""
    from recon.core.conventions import convert_normals

    root = base / "marigold_nyuv2"
    (root / "test").mkdir(parents=True)
    _png(root / "test/000000_img.png", encoded_rgb(30, 40))
    normal = convert_normals(random_normals((30, 40), seed=1), "opencv", "opengl")
    normal[:2] = 0
    np.save(root / "test/000000_normal.npy", normal.astype(np.float32))
    return Fixture(root, _lines(base / "marigold_nyuv2.txt", ["test/000000_img.png"]), {"frame": (30, 40)})


def sphere_view(shape: tuple[int, int], focal: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A sphere of radius 1.2 centred at (0.15, -0.1, 4) in an OpenCV camera (:func:`recon.testing.synthetic.render`).

    Returns (H, W) planar depth (NaN off the sphere), (H, W, 3) unit normals facing the camera, (H, W) bool.
    """
    from recon.core.camera import Intrinsics
    from recon.testing.synthetic import Sphere, render

    return render(Intrinsics.from_focal(shape[1], shape[0], focal), (Sphere((0.15, -0.1, 4.0), 1.2),))


def write_omniobject3d(
    base: Path, *, normals: str = "png", shape: tuple[int, int] = (36, 48), seed: int = 0
) -> Fixture:
    """One OmniObject3D object, ``toy/toy_001/render/``, two views of a sphere.

    Renders RGBA (alpha 0 off the sphere, the RGB the (row, col) code),
    half-float depth EXRs (background 65504), world-axis normals
    (``normals``: ``png`` 8-bit (n + 1) / 2, ``exr`` float, or the hostile
    ``clipped`` (raw n clipped to [0, 1]) and ``camera`` (camera axes)), and
    a ``transforms.json`` with random Blender camera-to-world matrices.
    View 0 has the release's names (``r_0_depth.exr``); view 1 Blender's
    frame-numbered ones (``r_1_depth0001.exr``) and a full ``file_path``.
    """
    import json

    import OpenEXR
    from scipy.spatial.transform import Rotation

    from recon.core.conventions import convert_normals

    rng = np.random.default_rng(seed)
    render = base / "blender_renders/toy/toy_001/render"
    height, width = shape
    focal = 60.0
    depth, normals_cv, hit = sphere_view(shape, focal)
    frames = []
    for view, frame in ((0, ""), (1, "0001")):
        name = f"r_{view}"
        rgba = np.concatenate([encoded_rgb(height, width), np.where(hit, 255, 0)[..., None].astype(np.uint8)], axis=-1)
        _png(render / f"images/{name}.png", rgba)
        stored_depth = np.where(hit, depth, 65504.0).astype(np.float16)
        (render / "depths").mkdir(parents=True, exist_ok=True)
        channels = dict.fromkeys("RGB", stored_depth) | {"A": np.ones(shape, dtype=np.float16)}
        OpenEXR.File({"type": OpenEXR.scanlineimage}, channels).write(str(render / f"depths/{name}_depth{frame}.exr"))
        c2w = np.eye(4)
        c2w[:3, :3], c2w[:3, 3] = Rotation.random(random_state=rng).as_matrix(), rng.normal(size=3)
        normal_gl = convert_normals(normals_cv, "opencv", "opengl")
        world = normal_gl if normals == "camera" else normal_gl @ c2w[:3, :3].T
        world = np.where(hit[..., None], world, 0.0)
        (render / "normals").mkdir(parents=True, exist_ok=True)
        if normals == "exr":
            target = str(render / f"normals/{name}_normal{frame}.exr")
            OpenEXR.File({"type": OpenEXR.scanlineimage}, {"RGB": world.astype(np.float32)}).write(target)
        else:
            codes = np.clip(world, 0, 1) if normals == "clipped" else (world + 1) / 2
            alpha = np.where(hit, 255, 0)[..., None]
            _png(
                render / f"normals/{name}_normal{frame}.png",
                np.concatenate([np.rint(codes * 255), alpha], -1).astype(np.uint8),
            )
        file_path = name if view == 0 else f"/renders/toy/toy_001/render/{name}"
        frames.append({"file_path": file_path, "rotation": 0.0628, "transform_matrix": c2w.tolist(), "scale": 0.5})
    angle_x = 2 * np.arctan(0.5 * max(shape) / focal)
    (render / "transforms.json").write_text(json.dumps({"camera_angle_x": angle_x, "frames": frames}, indent=4))
    lines = [f"toy/toy_001/render/images/r_{view}.png" for view in (0, 1)]
    return Fixture(base / "blender_renders", _lines(base / "omniobject3d.txt", lines), {"frame": shape})


def open_fixture(benchmark_id: str, fixture: Fixture):
    """(benchmark, reader, split, samples) of a fixture, its custom split accepted."""
    from recon.evaluation.datasets.archive import DataRoot
    from recon.evaluation.protocols import get_benchmark, load_split

    benchmark = get_benchmark(benchmark_id)
    root = DataRoot(fixture.root)
    reader = benchmark.make_reader(root)
    split = load_split(benchmark, root, fixture.split, custom=True)
    return benchmark, reader, split, [reader.load(line) for line in split.lines]


def write_planted_predictions(samples, folder: Path, *, scale: float = 0.37, shift: float = 0.8, seed: int = 0) -> Path:
    """Toolkit-layout predictions: (g − shift) / scale on valid depth, the GT on valid normals, garbage elsewhere.

    A reader whose mask is right scores AbsRel = 0, δ1 = 1 and mean angle 0 on them.
    """
    import json

    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    for sample in samples:
        target = folder / sample.id
        target.parent.mkdir(parents=True, exist_ok=True)
        if sample.depth_gt is not None:
            garbage = rng.uniform(-5, 50, sample.shape)
            depth = np.where(sample.depth_valid, (sample.depth_gt - shift) / scale, garbage)
            np.save(f"{target}_depth.npy", depth)
        if sample.normal_gt is not None:
            garbage = rng.normal(size=(*sample.shape, 3))
            np.save(f"{target}_normal.npy", np.where(sample.normal_valid[..., None], sample.normal_gt, garbage))
    (folder / "predictions.json").write_text(json.dumps({"depth_kind": "depth", "normal_convention": "opencv"}))
    return folder


def tar_of(folder: Path, target: Path) -> Path:
    """``folder`` as an uncompressed tar with ``./``-prefixed member names."""
    buffer = io.BytesIO()
    with tarfile.open(fileobj=buffer, mode="w") as archive:
        archive.add(folder, arcname=".")
    target.write_bytes(buffer.getvalue())
    return target
