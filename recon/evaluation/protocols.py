"""The benchmarks: reader, split file and its checksum, depth range, alignment, aggregation, published numbers.

Split files are never shipped with the toolkit: give ``--split-file``, or the
file is fetched once from the pinned commit of the repository that publishes
it (Marigold or DSINE) into the user cache. Either way its sha256 must start
with the prefix below, so a changed or truncated split cannot pass for the
published one (a custom split is allowed, and labelled as not comparable).

The published numbers (``paper``) are GeoWizard's Tables 1 and 2 and the
baseline rows the paper prints beside them: AbsRel and δ1 ×100 for depth,
mean angle (°) and % under 11.25° for normals.
"""

from __future__ import annotations

import hashlib
import os
import urllib.request
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

from recon.errors import InputError
from recon.evaluation.datasets import Reader
from recon.evaluation.datasets.archive import DataRoot

MARIGOLD_SPLITS = (
    "https://raw.githubusercontent.com/prs-eth/Marigold/b1dffaaa3f7a2fe406b3bb9dd3c358b30da66060/data_split/"
)
DSINE_SPLITS = "https://raw.githubusercontent.com/baegwangbin/DSINE/ef0c2af/data/datasets/"


@dataclass(frozen=True)
class Benchmark:
    """One benchmark's protocol.

    Attributes
    ----------
    id : str
        ``nyuv2-depth``, ``ibims-normal``, ...
    task : {'depth', 'normal'}
    make_reader : callable
        DataRoot → :class:`~recon.evaluation.datasets.Reader`.
    split_url : str or None
        Where the published split file lives (None: ``list_root`` lists the samples).
    split_sha256 : str or None
        Prefix of the published split's sha256.
    min_depth, max_depth : float
        Clipping range of the aligned prediction, metres.
    max_resolution : int or None
        Alignment subsampling (ETH3D: 1024).
    aggregation : {'per-image', 'pooled'}
        How normal statistics combine over images (depth is always per image).
    decimals : int or None
        Per-image rounding of normal statistics (Marigold's protocol: 4).
    keep_line : callable or None
        Split lines to keep (KITTI drops the lines without ground truth).
    paper : mapping
        Method → metric → published value (×100 where the tables are).
    list_root : callable or None
        DataRoot → split lines of every sample, for benchmarks without a published split.
    """

    id: str
    task: str
    make_reader: Callable[[DataRoot], Reader] = field(repr=False)
    split_url: str | None = None
    split_sha256: str | None = None
    min_depth: float = 0.0
    max_depth: float = float("inf")
    max_resolution: int | None = None
    aggregation: str = "per-image"
    decimals: int | None = None
    keep_line: Callable[[str], bool] | None = field(default=None, repr=False)
    paper: Mapping[str, Mapping[str, float]] = field(default_factory=dict, repr=False)
    list_root: Callable[[DataRoot], list[str]] | None = field(default=None, repr=False)


def _depth_paper(geowizard: tuple[float, float], marigold: tuple[float, float]) -> dict:
    return {
        "GeoWizard": {"abs_rel": geowizard[0], "delta1": geowizard[1]},
        "Marigold": {"abs_rel": marigold[0], "delta1": marigold[1]},
    }


def _normal_paper(geowizard: tuple[float, float], dsine: tuple[float, float]) -> dict:
    return {
        "GeoWizard": {"mean": geowizard[0], "a11_25": geowizard[1]},
        "DSINE": {"mean": dsine[0], "a11_25": dsine[1]},
    }


def _registry() -> dict[str, Benchmark]:
    from recon.evaluation.datasets.diode import Diode, path_domain
    from recon.evaluation.datasets.dsine import DsineNormals, MarigoldNormals
    from recon.evaluation.datasets.eth3d import Eth3d
    from recon.evaluation.datasets.folder import Folder, list_samples
    from recon.evaluation.datasets.kitti import Kitti, has_ground_truth
    from recon.evaluation.datasets.nyuv2 import NyuFolder
    from recon.evaluation.datasets.omniobject3d import OmniObject3D, list_views
    from recon.evaluation.datasets.scannet import ScanNet

    outdoor_only = lambda line: path_domain(line.split()[0]) == "outdoor"
    benchmarks = [
        Benchmark(
            "nyuv2-depth",
            "depth",
            NyuFolder,
            MARIGOLD_SPLITS + "nyu_depth/labeled/filename_list_test.txt",
            "d9a47a1568b7d70a",
            1e-3,
            10.0,
            paper=_depth_paper((5.2, 96.6), (5.5, 96.4)),
        ),
        Benchmark(
            "kitti-eigen",
            "depth",
            Kitti,
            MARIGOLD_SPLITS + "kitti_depth/eigen_test_files_with_gt.txt",
            "8d0499af9ab4c0d1",
            1e-5,
            80.0,
            keep_line=has_ground_truth,
            paper=_depth_paper((9.7, 92.1), (9.9, 91.6)),
        ),
        Benchmark(
            "eth3d",
            "depth",
            Eth3d,
            MARIGOLD_SPLITS + "eth3d_depth/eth3d_filename_list.txt",
            "39cf9f48bd524e51",
            1e-5,
            float("inf"),
            max_resolution=1024,
            paper=_depth_paper((6.4, 96.1), (6.5, 96.0)),
        ),
        Benchmark(
            "scannet-depth",
            "depth",
            ScanNet,
            MARIGOLD_SPLITS + "scannet_depth/scannet_val_sampled_list_800_1.txt",
            "066c76d6d8f93d6d",
            1e-3,
            10.0,
            paper=_depth_paper((6.1, 95.3), (6.4, 95.1)),
        ),
        Benchmark(
            "diode-depth",
            "depth",
            Diode,
            MARIGOLD_SPLITS + "diode_depth/diode_val_all_filename_list.txt",
            "657e430e9e75530c",
            0.6,
            350.0,
            paper=_depth_paper((29.7, 79.2), (30.8, 77.3)),
        ),
        Benchmark(
            "diode-depth-indoor",
            "depth",
            Diode,
            MARIGOLD_SPLITS + "diode_depth/diode_val_indoor_filename_list.txt",
            "32333dac76c1be10",
            0.6,
            350.0,
        ),
        Benchmark(
            "diode-depth-outdoor",
            "depth",
            Diode,
            MARIGOLD_SPLITS + "diode_depth/diode_val_outdoor_filename_list.txt",
            "fb97c9c6937c0b32",
            0.6,
            350.0,
        ),
        Benchmark(
            "nyuv2-normal",
            "normal",
            DsineNormals,
            DSINE_SPLITS + "nyuv2/split/test.txt",
            "e85bb58eaeaed3a7",
            aggregation="pooled",
            paper=_normal_paper((17.0, 56.5), (16.4, 59.6)),
        ),
        Benchmark(
            "scannet-normal",
            "normal",
            DsineNormals,
            DSINE_SPLITS + "scannet/split/test.txt",
            "e022232d2169f906",
            aggregation="pooled",
            paper=_normal_paper((15.4, 61.6), (16.2, 61.0)),
        ),
        Benchmark(
            "ibims-normal",
            "normal",
            DsineNormals,
            DSINE_SPLITS + "ibims/split/ibims.txt",
            "60fc1391c6afc956",
            aggregation="pooled",
            paper=_normal_paper((13.0, 65.3), (17.1, 67.4)),
        ),
        Benchmark(
            "sintel-normal",
            "normal",
            lambda root: DsineNormals(root, "outdoor"),
            DSINE_SPLITS + "sintel/split/sintel.txt",
            "9cab5ef7d6909ed5",
            aggregation="pooled",
        ),
        Benchmark(
            "nyuv2-normal-marigold",
            "normal",
            MarigoldNormals,
            MARIGOLD_SPLITS + "nyu_normals/nyuv2_test.txt",
            "bad3ce14d655e8f3",
            decimals=4,
        ),
        Benchmark(
            "scannet-normal-marigold",
            "normal",
            MarigoldNormals,
            MARIGOLD_SPLITS + "scannet_normals/scannet_test.txt",
            "88b4b1df66f0e241",
            decimals=4,
        ),
        Benchmark(
            "ibims-normal-marigold",
            "normal",
            MarigoldNormals,
            MARIGOLD_SPLITS + "ibims_normals/ibims_test.txt",
            "a506b3314dd6f91c",
            decimals=4,
        ),
        Benchmark(
            "diode-normal-outdoor",
            "normal",
            lambda root: MarigoldNormals(root, domain=None),
            MARIGOLD_SPLITS + "diode_normals/diode_test.txt",
            "0fa41d1b4e9aea0b",
            decimals=4,
            keep_line=outdoor_only,
            paper=_normal_paper((20.6, 38.9), (19.3, 44.1)),
        ),
        Benchmark(
            "omniobject3d-depth",
            "depth",
            OmniObject3D,
            paper=_depth_paper((1.7, 99.9), (3.0, 99.8)),
            list_root=list_views,
        ),
        Benchmark(
            "omniobject3d-normal",
            "normal",
            lambda root: OmniObject3D(root, normals=True),
            paper=_normal_paper((20.8, 47.8), (21.7, 45.1)),
            list_root=list_views,
        ),
        Benchmark("folder-depth", "depth", Folder, list_root=list_samples),
        Benchmark("folder-normal", "normal", Folder, list_root=list_samples),
    ]
    return {b.id: b for b in benchmarks}


BENCHMARKS: dict[str, Benchmark] = _registry()


def get_benchmark(name: str) -> Benchmark:
    """The benchmark called ``name``; an :class:`InputError` lists the known ones."""
    if name not in BENCHMARKS:
        raise InputError(f"unknown benchmark {name!r}; choose one of {', '.join(BENCHMARKS)}")
    return BENCHMARKS[name]


@dataclass(frozen=True)
class Split:
    """The split lines to score, and where they came from."""

    lines: tuple[str, ...]
    sha256: str
    source: str
    published: bool  # the sha256 matches the benchmark's published split


def split_cache() -> Path:
    """Where fetched split files are kept (``$GEOWIZARD_RECON_CACHE`` or ``~/.cache/geowizard-recon``)."""
    base = os.environ.get("GEOWIZARD_RECON_CACHE") or Path.home() / ".cache" / "geowizard-recon"
    return Path(base) / "splits"


def load_split(
    benchmark: Benchmark, root: DataRoot, split_file: "str | os.PathLike[str] | None" = None, *, custom: bool = False
) -> Split:
    """The benchmark's split lines, their checksum verified.

    Parameters
    ----------
    split_file : path-like, optional
        A local copy; without one the published file is fetched once into :func:`split_cache`.
        Benchmarks without a published split (``folder-*``, ``omniobject3d-*``) list the root instead.
    custom : bool
        Accept a split whose checksum differs from the published one (results are labelled not comparable).
    """
    if split_file is None and benchmark.split_url is None:
        lines = benchmark.list_root(root)
        if not lines:
            raise InputError(f"no sample of the {benchmark.id} layout in the dataset root", root.path)
        digest = hashlib.sha256("\n".join(lines).encode()).hexdigest()
        return Split(tuple(lines), digest, f"listing of {root.path}", published=False)
    path = Path(split_file) if split_file is not None else _fetch_split(benchmark)
    try:
        data = path.read_bytes()
    except OSError as error:
        raise InputError(f"cannot read the split file ({error.strerror})", path) from None
    digest = hashlib.sha256(data).hexdigest()
    published = benchmark.split_sha256 is not None and digest.startswith(benchmark.split_sha256)
    if benchmark.split_sha256 is not None and not published and not custom:
        raise InputError(
            f"split checksum mismatch: sha256 {digest[:16]} is not the published {benchmark.id} split "
            f"({benchmark.split_sha256}); pass --custom-split to score it anyway (not comparable to the paper)",
            path,
        )
    try:
        text = data.decode()
    except UnicodeDecodeError:
        raise InputError("the split file is not text", path) from None
    lines = [line.strip() for line in text.splitlines() if line.strip() and not line.lstrip().startswith("#")]
    if benchmark.keep_line is not None:
        lines = [line for line in lines if benchmark.keep_line(line)]
    if not lines:
        raise InputError("the split file lists no sample", path)
    return Split(tuple(lines), digest, str(path), published)


def _fetch_split(benchmark: Benchmark) -> Path:
    target = split_cache() / benchmark.id / Path(benchmark.split_url).name
    if target.is_file():
        return target
    try:
        with urllib.request.urlopen(benchmark.split_url, timeout=30) as response:
            data = response.read()
    except OSError as error:
        raise InputError(
            f"cannot fetch the {benchmark.id} split file ({error}); download {benchmark.split_url} "
            "and pass it with --split-file"
        ) from None
    from recon.io.atomic import write_bytes_atomic

    target.parent.mkdir(parents=True, exist_ok=True)
    write_bytes_atomic(target, data)
    return target


def open_benchmark(
    benchmark: "Benchmark",
    data: Path,
    *,
    split_file: "Path | None" = None,
    custom_split: bool = False,
    max_pixels: int,
):
    """(reader, split, depth range) of ``benchmark``'s data at ``data`` (a folder, an archive, or NYUv2's ``.mat``).

    The split is the benchmark's published one unless ``split_file`` is given (``custom_split`` allows
    one that is not); the depth range is the reader's (None for normal benchmarks).
    """
    if data.suffix == ".mat":
        import hashlib

        from recon.evaluation.datasets.nyuv2 import NyuMat, read_mat_split

        if benchmark.id != "nyuv2-depth" or split_file is None:
            raise InputError("a .mat dataset is NYUv2's: use --benchmark nyuv2-depth --split-file splits.mat", data)
        lines = read_mat_split(split_file)
        digest = hashlib.sha256(split_file.read_bytes()).hexdigest()
        return NyuMat(data), Split(tuple(lines), digest, str(split_file), published=len(lines) == 654), None
    root = DataRoot(data, max_pixels=max_pixels)
    reader = benchmark.make_reader(root)
    split = load_split(benchmark, root, split_file, custom=custom_split)
    depth_range = getattr(reader, "depth_range", None)
    return reader, split, depth_range
