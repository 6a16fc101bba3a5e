"""The evaluation loop: score every sample of a split, one CSV row each, resumable, with a summary.

An output folder holds one run (one benchmark, one prediction source, one
protocol)::

    OUT/run.json          every setting, its hash, versions, the split's sha256, times
    OUT/per_image.csv     one row per sample, appended and flushed as each is scored
    OUT/normal_hist.npz   the pooled normal statistics so far (normal benchmarks)
    OUT/predictions/      predictions made during the run (a callable or GeoWizard), toolkit layout
    OUT/summary.json      the dataset values, counts, aggregation and the published numbers
    OUT/summary.md        the same as a Markdown table

Rerunning into the same folder resumes: samples with an ``ok`` row are not
scored again, saved predictions are re-scored rather than re-predicted, and a
folder scored with other settings is refused (use a new ``--out``).
"""

from __future__ import annotations

import csv
import functools
import hashlib
import itertools
import json
import logging
import math
import os
import platform
import sys
import time
import warnings
from collections import deque
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from recon.errors import InputError
from recon.evaluation.alignment import ALIGNMENTS, align_depth
from recon.evaluation.benchmarks import Benchmark, Split
from recon.evaluation.datasets import Reader
from recon.evaluation.metrics import (
    DEPTH_METRICS,
    NORMAL_METRICS,
    PooledNormalErrors,
    depth_errors,
    geometric_consistency,
    normal_error_map,
    normal_stats,
)
from recon.evaluation.predictions import ALIGNMENT_OF_KIND, MANIFEST, Maps, PredictionFolder, PredictionInfo
from recon.evaluation.resize import resize_depth, resize_normals
from recon.evaluation.samples import Sample
from recon.io import save_npy_atomic, write_bytes_atomic

log = logging.getLogger("recon.evaluation")

NORMAL_COLUMNS = tuple(f"normal_{name}" for name in NORMAL_METRICS)
CSV_COLUMNS = (
    "sample_id",
    "status",
    "domain",
    "n_valid",
    "scale",
    "shift",
    *DEPTH_METRICS,
    "normal_n_valid",
    "normal_n_undefined",
    *NORMAL_COLUMNS,
    "gc",
    "seconds",
    "message",
)
#: Samples the normal frame self-check looks at, pixels it takes from each, and the margin (degrees) a sign
#: pattern must win by.
FRAME_CHECK_SAMPLES, FRAME_CHECK_PIXELS, FRAME_CHECK_MARGIN = 20, 20_000, 10.0
#: How often (images) the pooled normal statistics are saved; a resumed run re-scores the images not in them.
POOLED_SAVE_EVERY = 20
#: Threads that decode and score prediction files at once.
SCORING_THREADS = 4
#: Share of images with a negative fitted scale above which a depth file is probably disparity.
NEGATIVE_SCALE_SHARE = 0.05


@dataclass(frozen=True)
class EvalSettings:
    """How predictions are scored (everything that changes a number goes into the run's hash).

    Attributes
    ----------
    alignment : str or None
        One of :data:`~recon.evaluation.alignment.ALIGNMENTS`; None: from the prediction's depth kind.
    resize_predictions : {'bilinear', 'nearest'} or None
        Resize predictions whose shape differs from the ground truth (None: refuse them).
        Depth uses this mode; normals always nearest, then renormalised.
    aggregation : {'per-image', 'pooled'} or None
        Normal aggregation reported first; None: the benchmark's.
    frame_check : bool
        Run the normal frame self-check before scoring.
    decimals : int, False or None
        Per-image rounding of normal statistics: None the benchmark's, False none (Marigold rounds to 4).
    gc : bool
        Also score geometric consistency (needs depth and normal predictions and intrinsics).
    gc_window : int
    """

    alignment: str | None = None
    resize_predictions: str | None = None
    aggregation: str | None = None
    decimals: int | bool | None = None
    frame_check: bool = True
    gc: bool = False
    gc_window: int = 5

    def __post_init__(self) -> None:
        if self.alignment is not None and self.alignment not in ALIGNMENTS:
            raise ValueError(f"alignment must be one of {', '.join(ALIGNMENTS)}, got {self.alignment!r}")
        if self.resize_predictions not in (None, "bilinear", "nearest"):
            raise ValueError(f"resize_predictions must be bilinear or nearest, got {self.resize_predictions!r}")
        if self.aggregation not in (None, "per-image", "pooled"):
            raise ValueError(f"aggregation must be per-image or pooled, got {self.aggregation!r}")


class Source:
    """A prediction source for the runner: a folder, or a function whose maps are saved under OUT/predictions.

    Parameters
    ----------
    folder : PredictionFolder, optional
    predict : callable, optional
        :class:`~recon.evaluation.samples.Sample` → :class:`~recon.evaluation.predictions.Maps`
        (a :class:`~recon.evaluation.predictions.CallablePredictions` or a live predictor); its
        maps are saved under ``OUT/predictions`` so that re-scoring predicts nothing.
    info : PredictionInfo
    """

    def __init__(
        self,
        *,
        folder: PredictionFolder | None = None,
        predict: Callable | None = None,
        info: PredictionInfo | None = None,
    ) -> None:
        if (folder is None) == (predict is None):
            raise ValueError("give a prediction folder or a predict function, not both")
        self.folder, self.predict = folder, predict
        self.info = folder.info if folder is not None else (info or PredictionInfo())

    def __repr__(self) -> str:
        return f"Source({self.folder!r})" if self.folder is not None else f"Source(predict={self.predict!r})"


# --------------------------------------------------------------------------- scoring one sample


def _fit_shape(array: np.ndarray, shape: tuple[int, int], mode: str | None, what: str, where: str, normals: bool):
    if array.shape[:2] == shape:
        return array
    if mode is None:
        raise InputError(
            f"the {what} is {array.shape[0]}x{array.shape[1]} but the ground truth is {shape[0]}x{shape[1]}; "
            "pass --resize-predictions bilinear to resize predictions",
            where,
        )
    return resize_normals(array, shape) if normals else resize_depth(array, shape, mode)


def score_sample(
    sample: Sample,
    maps: Maps,
    benchmark: Benchmark,
    settings: EvalSettings,
    info: PredictionInfo,
    *,
    where: str,
    depth_range: tuple[float, float] | None = None,
) -> tuple[dict, np.ndarray | None]:
    """One sample's CSV row and its normal errors (None for depth benchmarks).

    Raises
    ------
    InputError
        A prediction of the wrong shape (without resizing) or without the map the benchmark scores.
    """
    row: dict = {"sample_id": sample.id, "domain": sample.domain, "status": "ok"}
    errors = None
    aligned = None
    low, high = depth_range or (benchmark.min_depth, benchmark.max_depth)
    if benchmark.task == "depth" or (settings.gc and maps.depth is not None and sample.depth_gt is not None):
        if maps.depth is None:
            raise InputError("the prediction has no depth map", where)
        depth = _fit_shape(maps.depth, sample.shape, settings.resize_predictions, "depth prediction", where, False)
        valid = sample.depth_valid
        if not np.all(np.isfinite(depth[valid])):
            row.update(status="nonfinite", n_valid=int(valid.sum()), message="non-finite depth on valid pixels")
            return row, None
        method = settings.alignment or ALIGNMENT_OF_KIND[info.depth_kind]
        try:
            aligned = align_depth(
                depth,
                sample.depth_gt,
                valid,
                method=method,
                min_depth=low,
                max_depth=high,
                max_resolution=benchmark.max_resolution,
            )
        except ValueError as error:
            row.update(status="failed", n_valid=int(valid.sum()), message=str(error))
            return row, None
        row.update(n_valid=int(valid.sum()), scale=aligned.scale, shift=aligned.shift)
        if benchmark.task == "depth":
            row.update(depth_errors(aligned.depth, sample.depth_gt, valid))
    if benchmark.task == "normal" or settings.gc:
        if maps.normal is None:
            if benchmark.task == "normal":
                raise InputError("the prediction has no normal map", where)
        else:
            normal = _fit_shape(
                maps.normal, sample.shape, settings.resize_predictions, "normal prediction", where, True
            )
            if benchmark.task == "normal":
                valid = sample.normal_valid
                pred = pixels(normal, valid)
                errors = normal_error_map(pred, pixels(sample.normal_gt, valid))
                squared = np.einsum("ij,ij->i", pred, pred)
                undefined = int(np.count_nonzero(~(np.isfinite(squared) & (squared > 0))))
                row.update(normal_n_valid=int(valid.sum()), normal_n_undefined=undefined)
                if errors.size:
                    decimals = benchmark.decimals if settings.decimals is None else (settings.decimals or None)
                    stats = normal_stats(errors, decimals=decimals)
                    row.update({f"normal_{k}": v for k, v in stats.items()})
                else:
                    row.update(status="failed", message="no valid ground-truth normal")
            if settings.gc and aligned is not None and sample.intrinsics is not None:
                row["gc"] = geometric_consistency(
                    aligned.depth, normal, sample.intrinsics, sample.depth_valid, window=settings.gc_window
                )
    return row, errors


def pixels(array: np.ndarray, mask: np.ndarray, step: int = 1) -> np.ndarray:
    """(N, C) values of an (H, W, C) array where ``mask`` is True, every ``step``-th (5x faster than ``a[mask]``)."""
    return np.take(array.reshape(-1, array.shape[-1]), np.flatnonzero(mask)[::step], axis=0)


# --------------------------------------------------------------------------- the normal frame self-check

_SIGN_PATTERNS = [np.array([sx, sy, sz]) for sx in (1, -1) for sy in (1, -1) for sz in (1, -1)]


def frame_check(pairs: list[tuple[np.ndarray, np.ndarray]], declared: str) -> None:
    """Stop when a sign flip of the predictions fits the ground truth much better than the declared convention.

    Parameters
    ----------
    pairs : list of ((N, 3), (N, 3))
        Predicted and ground-truth normals (canonical frame) of the first samples, valid pixels.
    declared : str
        The convention the predictions were read in.

    Raises
    ------
    InputError
        The best of the 8 sign patterns is not the identity and beats it by more than 10°.
    """
    from recon.conventions import _SIGNS_TO_OPENCV

    pred = np.concatenate([p for p, _ in pairs])
    gt = np.concatenate([g for _, g in pairs])
    means = [float(np.mean(normal_error_map(pred * signs, gt))) for signs in _SIGN_PATTERNS]
    best = int(np.argmin(means))
    if best == 0 or means[0] - means[best] <= FRAME_CHECK_MARGIN:
        return
    true_signs = tuple(np.array(_SIGNS_TO_OPENCV[declared]) * _SIGN_PATTERNS[best])
    likely = [name for name, signs in _SIGNS_TO_OPENCV.items() if tuple(signs) == true_signs and name != "omnidata"]
    hint = f"the predictions look like the {' / '.join(likely)} convention" if likely else "the axes look flipped"
    raise InputError(
        f"normal frame self-check failed: read as {declared}, the mean error is {means[0]:.1f}°, but flipping "
        f"the signs {tuple(int(s) for s in _SIGN_PATTERNS[best])} gives {means[best]:.1f}°: {hint} "
        "(set normal_convention in predictions.json, or --skip-frame-check)"
    )


# --------------------------------------------------------------------------- the run


def config_hash(record: dict) -> str:
    """sha256 of the settings that change numbers (sorted JSON)."""
    return hashlib.sha256(json.dumps(record, sort_keys=True).encode()).hexdigest()[:16]


def _read_rows(path: Path) -> dict[str, dict]:
    """The last row of each sample in an existing CSV (a resumed run may have appended a retry)."""
    if not path.is_file():
        return {}
    try:
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            if tuple(reader.fieldnames or ()) != CSV_COLUMNS:
                raise ValueError("other columns")
            rows = list(reader)
    except (ValueError, UnicodeDecodeError, csv.Error):
        raise InputError("not a per-image CSV of this version of recon-eval; score into a new --out", path) from None
    # a run killed while writing a row leaves it incomplete: such a row is scored again
    return {row["sample_id"]: row for row in rows if row.get("message") is not None and row["sample_id"]}


def _write_json(path: Path, data: dict) -> None:
    write_bytes_atomic(path, (json.dumps(data, indent=2, default=_json_default) + "\n").encode())


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def versions() -> dict:
    """Versions of Python, numpy, torch (when loaded) and the toolkit, and its git commit when run from a checkout."""
    import subprocess

    import recon

    found = {"python": platform.python_version(), "numpy": np.__version__, "geowizard-recon": recon.__version__}
    if "torch" in sys.modules:
        torch = sys.modules["torch"]
        found["torch"] = torch.__version__
        if torch.cuda.is_available():
            found["gpu"] = torch.cuda.get_device_name(0)
    source = Path(recon.__file__).resolve().parents[1]
    if (source / ".git").exists():
        try:
            commit = subprocess.run(
                ["git", "-C", str(source), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10, check=True
            )
            found["git_commit"] = commit.stdout.strip()
        except (OSError, subprocess.SubprocessError):
            pass  # not a usable checkout: the version above still says what ran
    return found


def evaluate(
    benchmark: Benchmark,
    reader: Reader,
    split: Split,
    source: Source,
    out: "str | os.PathLike[str]",
    settings: EvalSettings = EvalSettings(),
    *,
    depth_range: tuple[float, float] | None = None,
    run_info: dict | None = None,
    shard: tuple[int, int] | None = None,
    progress: bool = True,
) -> dict:
    """Score every sample of ``split`` into ``out`` (module docstring); return the summary.

    Parameters
    ----------
    benchmark, reader, split
        From :mod:`recon.evaluation.benchmarks` and :mod:`recon.evaluation.datasets`.
    source : Source
    out : path-like
        The run's folder (created; resumed when it holds a run with the same settings).
    settings : EvalSettings
    depth_range : (float, float), optional
        Overrides the benchmark's clipping range (the generic folder's ``eval.json``).
    run_info : dict, optional
        Extra provenance for ``run.json`` (the live predictor's settings).
    shard : (int, int), optional
        (K, N): score only the samples whose index in the split is K mod N
        (a pure function of the split, so shards can run anywhere and
        :func:`merge_runs` combines them).
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ids = [reader.sample_id(line) for line in split.lines]
    duplicates = sorted({i for i in ids if ids.count(i) > 1}) if len(set(ids)) != len(ids) else []
    if duplicates:
        raise InputError(f"the split lists sample {duplicates[0]!r} more than once", split.source)
    if source.folder is not None:
        source.folder.check_ids(ids)
    lines = list(split.lines)
    if shard is not None:
        index, count = shard
        if not 0 <= index < count:
            raise ValueError(f"shard {index}/{count}: the index must lie in 0..{count - 1}")
        ids, lines = ids[index::count], lines[index::count]
    record = {
        "benchmark": benchmark.id,
        "split_sha256": split.sha256,
        "settings": asdict(settings),
        "depth_range": list(depth_range or (benchmark.min_depth, benchmark.max_depth)),
        "predictions": source.info.to_json(),
        "per_image_seeding": True,
    }
    digest = config_hash(record)
    run_path = out / "run.json"
    started = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    if run_path.is_file():
        try:
            previous = json.loads(run_path.read_text())
            if not isinstance(previous, dict):
                raise ValueError("not an object")
        except (ValueError, UnicodeDecodeError):
            raise InputError("the run record is damaged; score into a new --out", run_path) from None
        if previous.get("config_hash") != digest or previous.get("shard") != (list(shard) if shard else None):
            raise InputError(
                "this folder holds a run with other settings (config hash "
                f"{previous.get('config_hash')} vs {digest}); score into a new --out",
                run_path,
            )
        started = previous.get("started", started)
    run = {
        **record,
        "config_hash": digest,
        "shard": list(shard) if shard else None,
        "published_split": split.published,
        "split_source": split.source,
        "n_samples": len(ids),
        "versions": versions(),
        "started": started,
        "run_info": run_info or {},
    }
    _write_json(run_path, run)

    csv_path = out / "per_image.csv"
    rows = _read_rows(csv_path)
    hist_path = out / "normal_hist.npz"
    pooled, pooled_ids = _read_pooled(hist_path)
    saved = PredictionFolder(out / "predictions", source.info) if (out / "predictions").is_dir() else None
    if source.predict is not None:
        (out / "predictions").mkdir(exist_ok=True)
        _write_json(out / "predictions" / MANIFEST, {**source.info.to_json(), "layout": "toolkit"})
        saved = PredictionFolder(out / "predictions", PredictionInfo(**{**source.info.to_json(), "layout": "toolkit"}))

    def maps_of(sample_id: str, load: Callable[[], Sample]) -> tuple[Maps | None, str, Sample | None]:
        """The prediction of a sample (from a folder, the saved predictions, or predicted now and saved)."""
        if source.folder is not None:
            return source.folder.predict(sample_id, (1 << 14, 1 << 14)), str(source.folder.paths(sample_id)[0]), None
        found = saved.predict(sample_id, (1 << 14, 1 << 14)) if saved is not None else None
        if found is not None:
            return found, str(saved.paths(sample_id)[0]), None
        sample = load()
        maps = source.predict(sample)
        _save_maps(saved, sample_id, maps)
        return maps, f"prediction of {sample_id}", sample

    todo = [(i, line) for i, line in zip(ids, lines) if rows.get(i, {}).get("status") != "ok"]
    if benchmark.task == "normal":
        todo += [
            (i, line) for i, line in zip(ids, lines) if rows.get(i, {}).get("status") == "ok" and i not in pooled_ids
        ]
    # The frame self-check looks at the first samples scored; their rows wait until it has passed.
    checking = benchmark.task == "normal" and settings.frame_check and bool(todo)
    check_count = min(FRAME_CHECK_SAMPLES, len(todo))

    def process(item: tuple[str, str]) -> tuple[str, dict, np.ndarray | None, tuple | None]:
        sample_id, line = item
        begin = time.perf_counter()
        load = functools.cache(lambda: reader.load(line))  # decoded once, only when needed
        maps, where, _ = maps_of(sample_id, load)
        pair = None
        if maps is None:
            row, errors = {"sample_id": sample_id, "status": "missing", "message": "no prediction"}, None
        else:
            sample = load()
            row, errors = score_sample(
                sample, maps, benchmark, settings, source.info, where=where, depth_range=depth_range
            )
            if checking and maps.normal is not None:
                normal = _fit_shape(maps.normal, sample.shape, settings.resize_predictions, "normal", where, True)
                step = max(1, int(sample.normal_valid.sum()) // FRAME_CHECK_PIXELS)
                valid = sample.normal_valid
                pair = (pixels(normal, valid, step), pixels(sample.normal_gt, valid, step))
        row["seconds"] = round(time.perf_counter() - begin, 4)
        return sample_id, row, errors, pair

    # Files are decoded and scored by a few threads (numpy and Pillow release the GIL); a live predictor
    # runs one sample at a time. Results are taken in split order, so the CSV is the same either way.
    workers = 1 if source.predict is not None else min(SCORING_THREADS, os.cpu_count() or 1)
    new_file = not csv_path.is_file()
    bar = _progress_bar(len(todo), progress)
    with open(csv_path, "a", newline="") as f, ThreadPoolExecutor(max_workers=workers) as pool:
        writer = csv.DictWriter(f, fieldnames=CSV_COLUMNS, extrasaction="ignore")
        if new_file:
            writer.writeheader()
        held, pairs = [], []
        for done, (sample_id, row, errors, pair) in enumerate(_ordered(pool, process, todo, window=2 * workers), 1):
            held.append((sample_id, row, errors))
            pairs += [] if pair is None else [pair]
            if checking:
                if done < check_count:
                    continue
                if pairs:
                    frame_check(pairs, source.info.normal_convention)
                checking = False
            for held_id, held_row, held_errors in held:
                if held_errors is not None and held_row["status"] == "ok" and held_id not in pooled_ids:
                    pooled.add(held_errors)
                    pooled_ids.add(held_id)
                if rows.get(held_id, {}).get("status") != "ok":
                    writer.writerow(held_row)
                    f.flush()
                    rows[held_id] = {k: "" if v is None else str(v) for k, v in held_row.items()}
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix_str(_running(rows, benchmark))
            held = []
            if benchmark.task == "normal" and done % POOLED_SAVE_EVERY == 0:
                _write_pooled(hist_path, pooled, pooled_ids)
        if benchmark.task == "normal":
            _write_pooled(hist_path, pooled, pooled_ids)
    if bar is not None:
        bar.close()
    _rewrite_csv(csv_path, [rows[i] for i in ids if i in rows])
    summary = summarise(
        benchmark,
        [rows.get(i, {"sample_id": i, "status": "missing"}) for i in ids],
        pooled if benchmark.task == "normal" else None,
        settings,
        split,
    )
    _write_json(out / "summary.json", summary)
    write_bytes_atomic(out / "summary.md", markdown_table(summary).encode())
    _write_json(run_path, {**run, "versions": versions(), "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z")})
    return summary


def _ordered(pool: ThreadPoolExecutor, fn: Callable, items: list, *, window: int):
    """``fn`` over ``items`` on ``pool``, results in order, at most ``window`` in flight (bounded memory)."""
    pending: deque = deque()
    for item in items:
        pending.append(pool.submit(fn, item))
        if len(pending) >= window:
            yield pending.popleft().result()
    while pending:
        yield pending.popleft().result()


def _save_maps(saved: PredictionFolder, sample_id: str, maps: Maps) -> None:
    depth_path, normal_path = saved.paths(sample_id)
    depth_path.parent.mkdir(parents=True, exist_ok=True)
    if maps.depth is not None:
        save_npy_atomic(depth_path, np.asarray(maps.depth, dtype=np.float32))
    if maps.normal is not None:
        from recon.conventions import convert_normals

        stored = convert_normals(np.asarray(maps.normal, dtype=np.float32), "opencv", saved.info.normal_convention)
        save_npy_atomic(normal_path, stored)


def _read_pooled(path: Path) -> tuple[PooledNormalErrors, set[str]]:
    if not path.is_file():
        return PooledNormalErrors(), set()
    try:
        with np.load(path, allow_pickle=False) as arrays:
            return PooledNormalErrors.from_arrays(arrays), set(arrays["ids"].tolist())
    except (OSError, ValueError, KeyError, EOFError):
        raise InputError("the pooled normal statistics are damaged; score into a new --out", path) from None


def _write_pooled(path: Path, pooled: PooledNormalErrors, ids: set[str]) -> None:
    from recon.outputs import atomic_output

    with atomic_output(path) as tmp, open(tmp, "wb") as f:
        np.savez(f, ids=np.array(sorted(ids)), **pooled.to_arrays())


def _rewrite_csv(path: Path, rows: list[dict]) -> None:
    """The CSV in split order, one row per sample (a resumed run appends retries; this keeps the last)."""
    import io

    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=CSV_COLUMNS, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    write_bytes_atomic(path, text.getvalue().encode())


def _progress_bar(total: int, enabled: bool):
    if not enabled or total == 0:
        return None
    from tqdm import tqdm

    return tqdm(total=total, file=sys.stderr, desc="recon-eval", leave=False, disable=not sys.stderr.isatty())


def _running(rows: dict, benchmark: Benchmark) -> str:
    column = "abs_rel" if benchmark.task == "depth" else "normal_mean"
    values = [float(r[column]) for r in rows.values() if r.get("status") == "ok" and r.get(column) not in (None, "")]
    return f"{column} {np.mean(values):.4f}" if values else ""


# --------------------------------------------------------------------------- summaries


def _mean_of(rows: Iterable[dict], column: str) -> float | None:
    values = [float(r[column]) for r in rows if r.get(column) not in (None, "")]
    values = [v for v in values if math.isfinite(v)]
    return float(np.mean(values)) if values else None


def summarise(
    benchmark: Benchmark, rows: list[dict], pooled: PooledNormalErrors | None, settings: EvalSettings, split: Split
) -> dict:
    """The dataset values from the per-image rows (and the pooled normal state)."""
    scored = [r for r in rows if r.get("status") == "ok"]
    counts = {
        status: sum(r.get("status") == status for r in rows) for status in ("ok", "missing", "failed", "nonfinite")
    }
    summary: dict = {
        "benchmark": benchmark.id,
        "task": benchmark.task,
        "n": len(rows),
        "n_scored": counts["ok"],
        "n_missing": counts["missing"],
        "n_failed": counts["failed"] + counts["nonfinite"],
        "comparable": counts["ok"] == len(rows) and split.published,
        "published_split": split.published,
    }
    if benchmark.task == "depth":
        summary["aggregation"] = "per-image"
        summary["metrics"] = {name: _mean_of(scored, name) for name in DEPTH_METRICS}
        negative = sum(float(r["scale"]) < 0 for r in scored if r.get("scale") not in (None, ""))
        summary["n_negative_scale"] = negative
        if scored and negative / len(scored) > NEGATIVE_SCALE_SHARE:
            warnings.warn(
                f"{negative} of {len(scored)} images were fitted with a negative scale: the predictions are "
                "probably disparity (set depth_kind to disparity in predictions.json)",
                stacklevel=2,
            )
    else:
        per_image = {name: _mean_of(scored, f"normal_{name}") for name in NORMAL_METRICS}
        pooled_stats = pooled.stats() if pooled is not None and pooled.count else dict.fromkeys(NORMAL_METRICS)
        primary = settings.aggregation or benchmark.aggregation
        summary["aggregation"] = primary
        summary["metrics"] = pooled_stats if primary == "pooled" else per_image
        summary["per_image"] = per_image
        summary["pooled"] = pooled_stats
        summary["n_undefined_normals"] = int(sum(int(r.get("normal_n_undefined") or 0) for r in scored))
    gc = _mean_of(scored, "gc")
    if gc is not None:
        summary["metrics"]["gc"] = gc
    summary["paper"] = {method: dict(values) for method, values in benchmark.paper.items()}
    summary["delta_to_paper"] = _deltas(summary["metrics"], benchmark)
    return summary


def merge_runs(folders: list["str | os.PathLike[str]"], out: "str | os.PathLike[str]") -> dict:
    """Combine the finished shards of one run (``--shard K/N`` for every K) into ``out``'s summary.

    The shards must share their settings (config hash) and cover 0..N−1 once
    each; rows are interleaved back into split order and pooled normal
    statistics are summed. Writes ``per_image.csv``, ``summary.json``,
    ``summary.md`` and ``run.json`` into ``out``.
    """
    from recon.evaluation.benchmarks import get_benchmark

    folders = [Path(f) for f in folders]
    runs = []
    for folder in folders:
        try:
            runs.append(json.loads((folder / "run.json").read_text()))
        except (OSError, ValueError):
            raise InputError("not a recon-eval run (no readable run.json)", folder) from None
    if len({run["config_hash"] for run in runs}) != 1:
        raise InputError("the shards were scored with different settings", folders[0])
    shards = sorted((tuple(run["shard"] or (0, 1)), folder) for run, folder in zip(runs, folders))
    count = shards[0][0][1]
    if [k for (k, _), _ in shards] != list(range(count)) or any(n != count for (_, n), _ in shards):
        raise InputError(
            f"expected shards 0..{count - 1} of {count} once each, got {[s for s, _ in shards]}", folders[0]
        )
    per_shard = [list(_read_rows(folder / "per_image.csv").values()) for _, folder in shards]
    rows = [row for group in itertools.zip_longest(*per_shard) for row in group if row is not None]
    pooled = PooledNormalErrors()
    for _, folder in shards:
        pooled = pooled + _read_pooled(folder / "normal_hist.npz")[0]
    run = runs[0]
    benchmark = get_benchmark(run["benchmark"])
    split = Split((), run["split_sha256"], run["split_source"], run["published_split"])
    summary = summarise(
        benchmark, rows, pooled if benchmark.task == "normal" else None, EvalSettings(**run["settings"]), split
    )
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    _rewrite_csv(out / "per_image.csv", rows)
    _write_json(out / "summary.json", summary)
    write_bytes_atomic(out / "summary.md", markdown_table(summary).encode())
    merged_run = {**run, "shard": None, "merged_from": [str(f) for _, f in shards], "n_samples": len(rows)}
    _write_json(out / "run.json", merged_run)
    return summary


def _table_value(metric: str, value: float) -> float:
    """Depth AbsRel and δ are fractions in the metrics and ×100 in the paper's tables."""
    return 100.0 * value if metric in ("abs_rel", "sq_rel", "delta1", "delta2", "delta3") else value


def _deltas(metrics: dict, benchmark: Benchmark) -> dict:
    out = {}
    for method, values in benchmark.paper.items():
        out[method] = {
            name: round(_table_value(name, metrics[name]) - ref, 4)
            for name, ref in values.items()
            if metrics.get(name) is not None
        }
    return out


def markdown_table(summary: dict) -> str:
    """The summary as Markdown: our value of each metric beside the published ones (×100 as in the paper)."""
    methods = list(summary["paper"])
    header = ["metric", "this run", *(f"{m} (paper)" for m in methods)]
    lines = [
        f"# {summary['benchmark']}: {summary['n_scored']} of {summary['n']} scored"
        f" ({summary['aggregation']}{'' if summary['comparable'] else '; not comparable to the paper'})",
        "",
        "| " + " | ".join(header) + " |",
        "|" + "---|" * len(header),
    ]
    for name, value in summary["metrics"].items():
        ours = "–" if value is None else f"{_table_value(name, value):.3f}"
        refs = [f"{summary['paper'][m][name]:.1f}" if name in summary["paper"][m] else "" for m in methods]
        lines.append("| " + " | ".join([name, ours, *refs]) + " |")
    notes = []
    if summary["n_missing"]:
        notes.append(f"{summary['n_missing']} predictions missing")
    if summary["n_failed"]:
        notes.append(f"{summary['n_failed']} samples failed")
    if not summary["published_split"]:
        notes.append("custom split")
    if notes:
        lines += ["", "Not comparable: " + ", ".join(notes) + "."]
    return "\n".join(lines) + "\n"
