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
import os
import platform
import sys
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict
from pathlib import Path

import numpy as np

from recon.core.metrics import DEPTH_METRICS, NORMAL_METRICS, PooledNormalErrors
from recon.errors import InputError, one_line, shown
from recon.evaluation.datasets import Reader
from recon.evaluation.predictions import MANIFEST, Maps, PredictionFolder, PredictionInfo
from recon.evaluation.protocols import Benchmark, Split
from recon.evaluation.samples import Sample
from recon.evaluation.scoring import (
    FRAME_CHECK_PIXELS,
    FRAME_CHECK_SAMPLES,
    EvalSettings,
    fit_maps,
    frame_check,
    pixels,
    score_sample,
)
from recon.evaluation.summary import markdown_table, summarise
from recon.io.atomic import save_npy_atomic, write_bytes_atomic, write_json_atomic
from recon.io.outputs import check_outputs
from recon.io.structured import field, read_json

NORMAL_COLUMNS = tuple(f"normal_{name}" for name in NORMAL_METRICS)
CSV_COLUMNS = (
    "sample_id",
    "status",
    "domain",
    "n_valid",
    "n_nonfinite",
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
#: The files a run writes into its folder (besides saved predictions); merging writes all but the histogram.
RUN_FILES = ("run.json", "per_image.csv", "normal_hist.npz", "summary.json", "summary.md")
#: How often (images) the pooled normal statistics are saved; a resumed run re-scores the images not in them.
POOLED_SAVE_EVERY = 20
#: Threads that decode and score prediction files at once.
SCORING_THREADS = 4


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
    write_json_atomic(path, data, default=_json_default)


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
        From :mod:`recon.evaluation.protocols` and :mod:`recon.evaluation.datasets`.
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
    ids, lines = run_samples(reader, split, source, shard)  # checked before anything is written
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    record = {
        "benchmark": benchmark.id,
        "split_sha256": split.sha256,
        "settings": asdict(settings),
        "depth_range": list(depth_range or (benchmark.min_depth, benchmark.max_depth)),
        "predictions": source.info.to_json(),
        "per_image_seeding": True,
    }
    run_path = out / "run.json"
    run = _open_run(run_path, record, shard, split, len(ids), run_info)
    csv_path = out / "per_image.csv"
    rows = _read_rows(csv_path)
    hist_path = out / "normal_hist.npz"
    pooled, pooled_ids = _read_pooled(hist_path)
    maps_of = _prediction_lookup(source, out / "predictions")
    todo = [(i, line) for i, line in zip(ids, lines) if rows.get(i, {}).get("status") != "ok"]
    if benchmark.task == "normal":  # scored, but not yet in the saved pooled statistics
        todo += [
            (i, line) for i, line in zip(ids, lines) if rows.get(i, {}).get("status") == "ok" and i not in pooled_ids
        ]
    # The frame self-check looks at each sample, and at the first samples together: a convention wrong for
    # the whole run stops it there (their rows wait until the check has passed).
    checking = benchmark.task == "normal" and settings.frame_check and bool(todo)
    check_count = min(FRAME_CHECK_SAMPLES, len(todo))

    def process(item: tuple[str, str]) -> tuple[str, dict, np.ndarray | None, tuple | None]:
        sample_id, line = item
        begin = time.perf_counter()
        load = functools.cache(lambda: reader.load(line))  # decoded once, only when needed
        maps, where = maps_of(sample_id, load)
        pair = None
        if maps is None:
            row, errors = {"sample_id": sample_id, "status": "missing", "message": "no prediction"}, None
        else:
            sample = load()
            maps = fit_maps(maps, sample, settings, where=where)  # once: score_sample then finds them fitted
            row, errors = score_sample(
                sample, maps, benchmark, settings, source.info, where=where, depth_range=depth_range
            )
            if benchmark.task == "normal" and settings.frame_check and maps.normal is not None:
                valid = sample.normal_valid
                step = max(1, int(valid.sum()) // FRAME_CHECK_PIXELS)
                pair = (pixels(maps.normal, valid, step), pixels(sample.normal_gt, valid, step))
                try:  # each file on its own: one file in another convention must not be scored at 176°
                    if row["status"] == "ok":
                        frame_check([pair], source.info.normal_convention)
                except InputError as error:
                    row, errors = {"sample_id": sample_id, "status": "failed", "message": error.what}, None
                pair = pair if checking else None
        row["seconds"] = round(time.perf_counter() - begin, 4)
        return sample_id, row, errors, pair

    # Files are decoded and scored by a few threads (numpy and Pillow release the GIL); a live predictor
    # runs one sample at a time. Results are taken in split order, so the CSV is the same either way.
    workers = 1 if source.predict is not None else min(SCORING_THREADS, os.cpu_count() or 1)
    new_file = not csv_path.is_file()
    bar = _progress_bar(len(todo), progress)
    running = _RunningMean("abs_rel" if benchmark.task == "depth" else "normal_mean", rows.values())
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
                    running.add(rows[held_id])
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix_str(str(running))
            held = []
            if benchmark.task == "normal" and done % POOLED_SAVE_EVERY == 0:
                _write_pooled(hist_path, pooled, pooled_ids)
        if benchmark.task == "normal":
            _write_pooled(hist_path, pooled, pooled_ids)
    if bar is not None:
        bar.close()
    summary = summarise(
        benchmark,
        [rows.get(i, {"sample_id": i, "status": "missing"}) for i in ids],
        pooled if benchmark.task == "normal" else None,
        settings,
        split,
    )
    _write_results(out, [rows[i] for i in ids if i in rows], summary)
    _write_json(run_path, {**run, "versions": versions(), "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z")})
    return summary


def run_samples(
    reader: Reader, split: Split, source: Source | None = None, shard: tuple[int, int] | None = None
) -> tuple[list[str], list[str]]:
    """(sample ids, split lines) of a run: duplicates refused, the ids checked against a prediction
    folder ``source``, the shard's share when sharded."""
    ids = [reader.sample_id(line) for line in split.lines]
    if len(set(ids)) != len(ids):
        duplicate = next(i for i in ids if ids.count(i) > 1)
        raise InputError(f"the split lists sample {duplicate!r} more than once", split.source)
    if source is not None and source.folder is not None:
        source.folder.check_ids(ids)
    lines = list(split.lines)
    if shard is None:
        return ids, lines
    index, count = shard
    if not 0 <= index < count:
        raise ValueError(f"a shard K/N needs 0 <= K < N, got {index}/{count}")
    return ids[index::count], lines[index::count]


def _open_run(run_path: Path, record: dict, shard, split: Split, n_samples: int, run_info: dict | None) -> dict:
    """Write ``run.json`` for this run; a folder holding a run with other settings (or a damaged one) is refused."""
    digest = config_hash(record)
    started = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    shard_record = list(shard) if shard else None
    if run_path.is_file():
        try:
            previous = read_json(run_path)
            if not isinstance(previous, dict):
                raise ValueError("not an object")
        except (ValueError, UnicodeDecodeError):
            raise InputError("the run record is damaged; score into a new --out", run_path) from None
        if previous.get("config_hash") != digest or previous.get("shard") != shard_record:
            raise InputError(
                "this folder holds a run with other settings (config hash "
                f"{previous.get('config_hash')} vs {digest}); score into a new --out",
                run_path,
            )
        started = previous.get("started", started)
    run = {
        **record,
        "config_hash": digest,
        "shard": shard_record,
        "published_split": split.published,
        "split_source": split.source,
        "n_samples": n_samples,
        "versions": versions(),
        "started": started,
        "run_info": run_info or {},
    }
    _write_json(run_path, run)
    return run


def _prediction_lookup(source: Source, saved_folder: Path) -> Callable:
    """``maps_of(sample_id, load) -> (Maps or None, where)``: from the source's folder, the run's saved
    predictions, or predicted now (``load()`` decodes the sample) and saved for the next run."""
    saved = None
    if source.predict is not None:
        info = PredictionInfo(**{**source.info.to_json(), "layout": "toolkit"})
        saved_folder.mkdir(exist_ok=True)
        _write_json(saved_folder / MANIFEST, info.to_json())
        saved = PredictionFolder(saved_folder, info)

    def maps_of(sample_id: str, load: Callable[[], Sample]) -> tuple[Maps | None, str]:
        if source.folder is not None:
            return source.folder.predict(sample_id), str(source.folder.paths(sample_id)[0])
        found = saved.predict(sample_id)
        if found is not None:
            return found, str(saved.paths(sample_id)[0])
        maps = source.predict(load())
        save_maps(saved, sample_id, maps)
        return maps, f"prediction of {sample_id}"

    return maps_of


def _ordered(pool: ThreadPoolExecutor, fn: Callable, items: list, *, window: int):
    """``fn`` over ``items`` on ``pool``, results in order, at most ``window`` in flight (bounded memory)."""
    pending: deque = deque()
    for item in items:
        pending.append(pool.submit(fn, item))
        if len(pending) >= window:
            yield pending.popleft().result()
    while pending:
        yield pending.popleft().result()


def save_maps(saved: PredictionFolder, sample_id: str, maps: Maps) -> None:
    """Write a sample's maps into the toolkit-layout folder ``saved`` (atomically), as a re-scoring reads them."""
    depth_path, normal_path = saved.paths(sample_id)
    depth_path.parent.mkdir(parents=True, exist_ok=True)
    if maps.depth is not None:
        save_npy_atomic(depth_path, np.asarray(maps.depth, dtype=np.float32))
    if maps.normal is not None:
        from recon.core.conventions import convert_normals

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
    from recon.io.outputs import atomic_output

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


class _RunningMean:
    """The mean of one CSV column over the ``ok`` rows so far, for the progress bar (one update per row)."""

    def __init__(self, column: str, rows) -> None:
        self.column, self.total, self.count = column, 0.0, 0
        for row in rows:
            self.add(row)

    def add(self, row: dict) -> None:
        if row.get("status") == "ok" and row.get(self.column) not in (None, ""):
            self.total += float(row[self.column])
            self.count += 1

    def __str__(self) -> str:
        return f"{self.column} {self.total / self.count:.4f}" if self.count else ""


# --------------------------------------------------------------------------- results and merging


def _write_results(out: Path, rows: list[dict], summary: dict) -> None:
    """The per-image CSV (split order, one row per sample), ``summary.json`` and ``summary.md`` of a run."""
    _rewrite_csv(out / "per_image.csv", rows)
    _write_json(out / "summary.json", summary)
    write_bytes_atomic(out / "summary.md", markdown_table(summary).encode())


#: The most shards a run may be split into (one per process or GPU).
MAX_SHARDS = 100_000


def _read_run(path: Path) -> dict:
    """A shard's ``run.json``, the fields a merge reads checked for their types and ranges."""
    try:
        run = read_json(path)
    except InputError as error:
        raise InputError(f"not a recon-eval run ({error.what})", path.parent) from None
    for name, kind in (("config_hash", str), ("benchmark", str), ("split_sha256", str), ("split_source", str)):
        field(run, name, kind, path)
    field(run, "published_split", bool, path)
    field(run, "settings", dict, path)
    shard = field(run, "shard", (list, type(None)), path)
    if shard is not None:
        valid = len(shard) == 2 and all(isinstance(v, int) and not isinstance(v, bool) for v in shard)
        if not (valid and 0 <= shard[0] < shard[1] <= MAX_SHARDS):
            raise InputError(
                f"the field shard must be [k, n] with 0 <= k < n <= {MAX_SHARDS}, got {shown(shard)}", path
            )
    return run


def merge_runs(folders: list["str | os.PathLike[str]"], out: "str | os.PathLike[str]") -> dict:
    """Combine the finished shards of one run (``--shard K/N`` for every K) into ``out``'s summary.

    The shards must share their settings (config hash) and cover 0..N−1 once
    each; rows are interleaved back into split order and pooled normal
    statistics are summed. Writes ``per_image.csv``, ``summary.json``,
    ``summary.md`` and ``run.json`` into ``out``.
    """
    from recon.evaluation.protocols import get_benchmark

    folders = [Path(f) for f in folders]
    out = Path(out)
    check_outputs(
        [out / name for name in RUN_FILES if name != "normal_hist.npz"],
        [folder / name for folder in folders for name in RUN_FILES],
    )
    runs = [_read_run(folder / "run.json") for folder in folders]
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
    run_path = shards[0][1] / "run.json"
    try:
        benchmark = get_benchmark(run["benchmark"])
        settings = EvalSettings(**run["settings"])
    except (TypeError, ValueError) as error:
        raise InputError(f"not a run record of this version of recon-eval ({one_line(error)})", run_path) from None
    split = Split((), run["split_sha256"], run["split_source"], run["published_split"])
    summary = summarise(benchmark, rows, pooled if benchmark.task == "normal" else None, settings, split)
    out.mkdir(parents=True, exist_ok=True)
    _write_results(out, rows, summary)
    merged_run = {**run, "shard": None, "merged_from": [str(f) for _, f in shards], "n_samples": len(rows)}
    _write_json(out / "run.json", merged_run)
    return summary
