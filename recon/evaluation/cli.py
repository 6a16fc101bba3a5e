"""``recon-eval``: score depth and normal predictions by the published benchmark protocols.

Commands::

    recon-eval list
    recon-eval run --benchmark nyuv2-depth --data ROOT --predictions DIR --out OUT
    recon-eval run --benchmark nyuv2-depth --data ROOT --geowizard --preset geowizard-paper --seeds 0,1,2 --out OUT
    recon-eval run --benchmark diligent-bini --data DILIGENT_ROOT [--out OUT]
    recon-eval mesh --pred-mesh MESH --gt-mesh GT.obj --scene MONOSDF_SCAN_DIR [...per scene]
    recon-eval run ... --shard K/N | --gpus 0,1,2,3      one shard per process or per GPU
    recon-eval merge OUT/shard-* --out OUT
    recon-eval summarize OUT [OUT ...]

``run`` writes the per-image CSV, ``summary.json``, ``summary.md`` and
``run.json`` into OUT (one sub-folder ``seed-N`` per seed of a live run) and
resumes when OUT holds an interrupted run with the same settings.

A prediction's non-finite depth pixels are left out (counted per sample);
a sample left with no valid pixel, or whose normals fit a flipped frame
better than their declared convention (the frame self-check, per sample),
is failed with its reason in the CSV.

Exit status: 0 every sample scored, 1 a run finished with samples missing
or failed (the summary counts them) or the work failed, 2 bad input or
options, 130 interrupted.
"""

from __future__ import annotations

import argparse
import collections
import importlib
import json
import shutil
import sys
import warnings
from dataclasses import dataclass, replace
from pathlib import Path

from recon.cli.common import ArgumentParser, add_common_arguments, configure_logging, run_cli
from recon.errors import InputError

PROG = "recon-eval"
PROTOCOL_BENCHMARKS = ("diligent-bini", "diligent-scale-shift")
#: The published protocols by name: what each sets (options given explicitly still win).
PROTOCOLS = {
    "marigold-depth": {"alignment": "least_square"},
    "marigold-normal": {"aggregation": "per-image", "decimals": 4},
    "dsine-normal": {"aggregation": "pooled", "decimals": False},
    "geowizard-paper": {"preset": "geowizard-paper"},
    "diligent-bini": {"benchmark": "diligent-bini"},
    "diligent-scale-shift": {"benchmark": "diligent-scale-shift"},
}


def build_parser() -> ArgumentParser:
    from geowizard.config import PredictorConfig
    from recon import __version__
    from recon.batch.options import add_batch_arguments
    from recon.core.conventions import CONVENTIONS
    from recon.evaluation.alignment import ALIGNMENTS
    from recon.evaluation.predictions import DEPTH_KINDS, LAYOUTS
    from recon.evaluation.protocols import BENCHMARKS

    parser = ArgumentParser(prog=PROG, description=__doc__.splitlines()[0].split(": ", 1)[1])
    parser.add_argument("--version", action="version", version=f"%(prog)s (geowizard-recon) {__version__}")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    listing = commands.add_parser("list", help="the benchmarks, their splits and published numbers")
    add_common_arguments(listing)

    run = commands.add_parser("run", help="score one benchmark into an output folder")
    run.add_argument(
        "--benchmark",
        choices=[*BENCHMARKS, *PROTOCOL_BENCHMARKS],
        metavar="ID",
        help="benchmark id (recon-eval list)",
    )
    run.add_argument("--data", required=True, type=Path, help="the benchmark root: folder, tar, or NYUv2 .mat")
    run.add_argument("--out", type=Path, help="output folder (required except for the diligent protocols)")
    where = run.add_mutually_exclusive_group()
    where.add_argument("--predictions", type=Path, help="a folder of predictions (with predictions.json)")
    where.add_argument("--predictor", metavar="MODULE:FUNCTION", help="a Python function rgb -> {depth, normal}")
    where.add_argument("--geowizard", action="store_true", help="predict with GeoWizard now (options below)")
    run.add_argument(
        "--split-file",
        "--sample-list",
        type=Path,
        help="the benchmark's split file (default: fetched once, verified); for benchmarks without a published "
        "split (omniobject3d-*, folder-*), the samples to score, one RGB path per line",
    )
    run.add_argument("--custom-split", action="store_true", help="accept a split that is not the published one")
    run.add_argument("--alignment", choices=ALIGNMENTS, help="override the alignment of the depth kind")
    run.add_argument(
        "--resize-predictions",
        choices=("bilinear", "nearest"),
        help="resize predictions of another shape to the ground truth (default: refuse them)",
    )
    run.add_argument("--aggregation", choices=("per-image", "pooled"), help="normal aggregation reported first")
    run.add_argument("--skip-frame-check", action="store_true", help="skip the normal frame self-check")
    run.add_argument("--gc", action="store_true", help="also score geometric consistency (depth + normal + camera)")
    run.add_argument("--depth-kind", choices=DEPTH_KINDS, help="override predictions.json (or declare --predictor's)")
    run.add_argument("--normal-convention", choices=sorted(CONVENTIONS), help="as --depth-kind, for normals")
    run.add_argument("--layout", choices=LAYOUTS, help="override predictions.json's file layout")
    run.add_argument(
        "--preset", choices=("geowizard-paper",), help="the paper's live settings: 50 steps, ensemble 10, 768 px"
    )
    run.add_argument(
        "--protocol",
        choices=PROTOCOLS,
        help="a published protocol: marigold-depth, marigold-normal (per image, 4 decimals), dsine-normal (pooled), "
        "geowizard-paper (the live preset), diligent-bini, diligent-scale-shift",
    )
    run.add_argument("--seeds", help="comma-separated seeds of a live run, one sub-folder each (default: --seed)")
    run.add_argument("--shard", metavar="K/N", help="score only the samples whose split index is K mod N")
    run.add_argument(
        "--gpus",
        metavar="LIST",
        help="comma-separated devices: one child process each (CUDA_VISIBLE_DEVICES), shards merged",
    )
    run.add_argument("--bini-mode", choices=("fast", "reference"), default="fast", help="diligent-bini: BiNI mode")
    PredictorConfig.add_arguments(run)
    add_batch_arguments(run)
    add_common_arguments(run)

    mesh = commands.add_parser(
        "mesh", help="the MonoSDF ScanNet mesh protocol, per scene and their mean (GeoWizard's Table 4)"
    )
    mesh.add_argument(
        "--pred-mesh",
        required=True,
        action="append",
        type=Path,
        help="a reconstructed mesh, MonoSDF's normalised frame",
    )
    mesh.add_argument(
        "--gt-mesh", required=True, action="append", type=Path, help="its GTmesh_lowres/<id>.obj (world, metres)"
    )
    mesh.add_argument(
        "--scene",
        required=True,
        action="append",
        type=Path,
        help="its MonoSDF scan<k>/ folder (cameras.npz, pose/, intrinsic/); repeat the three options per scene",
    )
    mesh.add_argument("--no-refuse", action="store_true", help="skip the TSDF re-fusion (not the protocol)")
    mesh.add_argument("--out", type=Path, help="write summary.json and summary.md here")
    add_common_arguments(mesh)

    merge = commands.add_parser("merge", help="combine the shards of one run (recon-eval run --shard K/N)")
    merge.add_argument("shards", nargs="+", type=Path, help="the shard folders, every K of N once")
    merge.add_argument("--out", required=True, type=Path, help="where the merged run goes")
    add_common_arguments(merge)

    summarize = commands.add_parser("summarize", help="print the summaries of runs; seeds: mean ± std and best")
    summarize.add_argument("runs", nargs="+", type=Path, help="output folders of recon-eval run")
    add_common_arguments(summarize)
    parser.commands = {"list": listing, "run": run, "mesh": mesh, "merge": merge, "summarize": summarize}
    return parser


# --------------------------------------------------------------------------- commands


def list_benchmarks(args) -> int:
    from recon.evaluation.protocols import BENCHMARKS

    for benchmark in BENCHMARKS.values():
        paper = "; ".join(
            f"{m} {', '.join(f'{k} {v}' for k, v in vals.items())}" for m, vals in benchmark.paper.items()
        )
        print(f"{benchmark.id:24s} {benchmark.task:7s} {benchmark.aggregation:9s} {paper}")
    print(f"{'diligent-bini':24s} BiNI on DiLiGenT's normals: MADE (mm) beside the BiNI reference code")
    print(f"{'diligent-scale-shift':24s} shift/scale and focal recovery on DiLiGenT's real normals")
    return 0


def _source(args, info_overrides: dict):
    from recon.evaluation.predictions import CallablePredictions, PredictionFolder, PredictionInfo, read_prediction_info
    from recon.evaluation.runs import Source

    if args.predictions is not None:
        base = read_prediction_info(args.predictions) if args.predictions.is_dir() else PredictionInfo()
        info = replace(base, **info_overrides)
        return Source(folder=PredictionFolder(args.predictions, info, max_pixels=args.max_pixels))
    if args.predictor is not None:
        module_name, _, function_name = args.predictor.partition(":")
        try:
            fn = getattr(importlib.import_module(module_name), function_name)
        except (ImportError, AttributeError, ValueError) as error:
            raise InputError(f"cannot import the predictor {args.predictor!r} ({error})") from None
        info = PredictionInfo(predictor=args.predictor, **info_overrides)
        return Source(predict=CallablePredictions(fn, info), info=info)
    raise InputError("give --predictions DIR, --predictor MODULE:FUNCTION or --geowizard")


def _open_benchmark(args, benchmark):
    from recon.evaluation.protocols import open_benchmark

    options = {"split_file": args.split_file, "custom_split": args.custom_split, "max_pixels": args.max_pixels}
    return open_benchmark(benchmark, args.data, **options)


def run_benchmark(args) -> int:
    from recon.evaluation.protocols import get_benchmark
    from recon.evaluation.runs import evaluate
    from recon.evaluation.scoring import EvalSettings
    from recon.evaluation.summary import markdown_table

    protocol = PROTOCOLS.get(args.protocol, {})
    for name in ("benchmark", "preset", "alignment", "aggregation"):
        if name in protocol and getattr(args, name) is None:
            setattr(args, name, protocol[name])
    if args.protocol == "geowizard-paper" and args.predictions is None and args.predictor is None:
        args.geowizard = True
    if args.benchmark is None:
        raise InputError("--benchmark is required (or a --protocol that names one)")
    if args.benchmark in PROTOCOL_BENCHMARKS:
        return run_diligent(args)
    if args.out is None:
        raise InputError("--out is required")
    benchmark = get_benchmark(args.benchmark)
    settings = EvalSettings(
        alignment=args.alignment,
        resize_predictions=args.resize_predictions,
        aggregation=args.aggregation,
        decimals=protocol.get("decimals"),
        frame_check=not args.skip_frame_check,
        gc=args.gc,
    )
    overrides = {
        k: v
        for k, v in (
            ("depth_kind", args.depth_kind),
            ("normal_convention", args.normal_convention),
            ("layout", args.layout),
        )
        if v is not None
    }
    if args.predictions is not None and _same(args.predictions, args.out):
        raise InputError("--out must not be the predictions folder", args.out)
    if _same(args.data, args.out):
        raise InputError("--out must not be the dataset root", args.out)
    reader, split, depth_range = _open_benchmark(args, benchmark)
    _check_run_outputs(args)
    if args.gpus:
        if args.ray or args.address:
            raise InputError("--gpus and --ray both spread the run over devices: give one of them")
        return run_on_devices(args)
    shard = _shard(args.shard) if args.shard else None
    runs = []
    status = 0
    if args.geowizard:
        from geowizard.config import PredictorConfig
        from recon.evaluation.live import paper_config

        config = PredictorConfig.from_args(args)
        if args.preset == "geowizard-paper":
            config = paper_config(config)
        seeds = _run_seeds(args, config)
        for seed in seeds:
            out = _seed_folder(args, seeds, seed)
            source, predicted = predict_live(
                args, reader, split, shard, replace(config, seed=seed), _shard_folder(out, shard)
            )
            status = max(status, predicted.exit_status)
            runs.append((out, source, {"seed": seed, "preset": args.preset}))
    else:
        runs.append((args.out, _source(args, overrides), None))
    for out, source, run_info in runs:
        out = _shard_folder(out, shard)
        summary = evaluate(
            benchmark,
            reader,
            split,
            source,
            out,
            settings,
            depth_range=depth_range,
            run_info=run_info,
            shard=shard,
            progress=not args.quiet,
        )
        if not args.quiet:
            print(markdown_table(summary), end="")
        status = max(status, _unscored_status(summary, out))
    if len(runs) > 1 and not args.quiet:
        from recon.evaluation.summary import seed_table

        print(seed_table([out for out, _, _ in runs]), end="")
    return status


def _unscored_status(summary: dict, out: Path) -> int:
    """1 (with one line saying why) when not every sample of the run was scored, else 0."""
    unscored = summary["n"] - summary["n_scored"]
    if not unscored:
        return 0
    print(
        f"{PROG}: error: {unscored} of {summary['n']} samples not scored ({summary['n_missing']} missing, "
        f"{summary['n_failed']} failed; the reasons are in the per-sample CSV), {out}",
        file=sys.stderr,
    )
    return 1


def _shard_folder(out: Path, shard: tuple[int, int] | None) -> Path:
    return out if shard is None else out / f"shard-{shard[0]}-of-{shard[1]}"


@dataclass(frozen=True)
class LivePredictTask:
    """GeoWizard on one sample of a benchmark, saved where the scoring reads it: a :mod:`recon.batch` task.

    ``recon-eval run --geowizard`` predicts every sample through the batch
    runner first (``--ray``: on Ray, one model per worker), then scores the
    saved maps, so the driver itself never needs a GPU.
    """

    args: argparse.Namespace  # how a worker opens the benchmark again
    config: object  # PredictorConfig, seeded, as the user gave it: what the saved maps record
    loaded: object  # the same, with the local checkpoint folders the workers load
    checkpoint_identity: str
    folder: Path  # the run's predictions/
    shard: tuple[int, int] | None

    tool = "recon-eval predict"
    guarded = True

    def saved(self):
        from recon.evaluation.live import prediction_info
        from recon.evaluation.predictions import PredictionFolder

        info = replace(prediction_info(self.config), layout="toolkit")
        return PredictionFolder(self.folder, info, max_pixels=self.args.max_pixels)

    def options(self) -> dict:
        settings = {k: v for k, v in self.config.settings().items() if k != "device"}
        data = str(Path(self.args.data).resolve())
        return {
            **settings,
            "checkpoint_identity": self.checkpoint_identity,
            "benchmark": self.args.benchmark,
            "data": data,
        }

    def outputs(self, key: str) -> list[Path]:
        return list(self.saved().paths(key))

    def check(self, item) -> None:
        """Nothing to read on the driver: the worker decodes the sample itself."""

    def open(self):
        from recon.evaluation.live import geowizard_predictor
        from recon.evaluation.protocols import get_benchmark
        from recon.evaluation.runs import run_samples, save_maps

        reader, split, _ = _open_benchmark(self.args, get_benchmark(self.args.benchmark))
        line_of = dict(zip(*run_samples(reader, split, shard=self.shard)))
        predict, saved = geowizard_predictor(self.loaded), self.saved()

        def run(item) -> None:
            save_maps(saved, item.key, predict(reader.load(line_of[item.key])))

        return run


def predict_live(args, reader, split, shard, config, out: Path):
    """Predict the run's samples into ``out/predictions`` (resumable; ``--ray`` on Ray), then a folder source of them.

    Returns the source the scoring reads (a failed sample becomes a ``missing`` row) and the batch summary.
    """
    from recon.batch import BatchItem, BatchOptions, run_batch
    from recon.evaluation.predictions import MANIFEST
    from recon.evaluation.runs import Source, run_samples
    from recon.io.atomic import write_json_atomic
    from recon.io.outputs import make_folder

    loaded, identity = config.resolved()  # a missing checkpoint: run_cli's one line, exit 2
    task = LivePredictTask(args, config, loaded, identity, out / "predictions", shard)
    ids, _ = run_samples(reader, split, shard=shard)
    items = [BatchItem(sample_id, args.data) for sample_id in ids]
    fresh = not out.exists()
    summary = run_batch(task, items, task.folder, options=BatchOptions.from_args(args), quiet=args.quiet)
    if summary.failed and not summary.done and not summary.skipped_complete:
        # Nothing predicted (a damaged checkpoint, a device that cannot run it): one line, not one per sample,
        # and no run folder of an all-missing run.
        if fresh:
            shutil.rmtree(out, ignore_errors=True)
        _, error, _ = summary.failed[0]
        raise InputError(f"no sample could be predicted ({len(summary.failed)} failed; the first: {error})")
    for error, count in collections.Counter(error for _, error, _ in summary.failed).items():
        print(f"{PROG}: error: {error}" + (f" ({count} samples)" if count > 1 else ""), file=sys.stderr)
    saved = task.saved()
    write_json_atomic(make_folder(task.folder) / MANIFEST, saved.info.to_json())
    return Source(folder=saved), summary


def _check_run_outputs(args) -> None:
    """No file a run writes may be one it reads: the split file, an archive or .mat root, the prediction manifest."""
    from recon.evaluation.predictions import MANIFEST
    from recon.evaluation.runs import RUN_FILES
    from recon.io.outputs import check_outputs

    inputs = [p for p in (args.split_file, args.data) if p is not None and not p.is_dir()]
    if args.predictions is not None:
        inputs.append(args.predictions / MANIFEST)
    outputs = [
        p
        for folder in (args.out, *args.out.glob("seed-*"), *args.out.glob("shard-*"))
        for p in (folder / name for name in RUN_FILES)
    ]
    check_outputs(outputs, inputs)


def _run_seeds(args, config) -> tuple[int, ...]:
    from recon.evaluation.live import PAPER_SEEDS

    return _seeds(args.seeds) if args.seeds else (PAPER_SEEDS if args.preset else (config.seed,))


def _seed_folder(args, seeds: tuple[int, ...], seed: int) -> Path:
    """Where one seed's run goes: ``OUT/seed-N`` when seeds were asked for, else OUT."""
    return args.out / f"seed-{seed}" if len(seeds) > 1 or args.seeds else args.out


def _shard(text: str) -> tuple[int, int]:
    """``K/N`` as (K, N); the runner checks 0 <= K < N."""
    try:
        index, count = (int(part) for part in text.split("/"))
    except ValueError:
        raise InputError(f"--shard takes K/N (e.g. 0/4), got {text!r}") from None
    return index, count


def run_on_devices(args) -> int:
    """``--gpus g0,g1,...``: one child per device (``CUDA_VISIBLE_DEVICES``) on shard K of N, then the merge."""
    import os
    import subprocess

    from recon.evaluation.runs import merge_runs
    from recon.evaluation.summary import markdown_table

    devices = [d for d in args.gpus.split(",") if d]
    if args.shard:
        raise InputError("--gpus shards the run itself; leave out --shard")
    child_argv = _without_option(args.argv, "--gpus")
    children = []
    for index, device in enumerate(devices):
        command = [sys.executable, "-m", "recon.evaluation.cli", *child_argv, "--shard", f"{index}/{len(devices)}"]
        command += [] if "--quiet" in child_argv else ["--quiet"]
        children.append(subprocess.Popen(command, env={**os.environ, "CUDA_VISIBLE_DEVICES": device}))
    failed = [(i, child.wait()) for i, child in enumerate(children)]
    failed = [(i, code) for i, code in failed if code != 0]
    if failed:
        index, code = failed[0]
        print(
            f"{PROG}: error: shard {index} (device {devices[index]}) failed with exit status {code}; "
            "rerun the same command to resume",
            file=sys.stderr,
        )
        return max(code for _, code in failed)
    folders = [args.out]
    if args.geowizard:
        from geowizard.config import PredictorConfig

        seeds = _run_seeds(args, PredictorConfig.from_args(args))
        folders = [_seed_folder(args, seeds, seed) for seed in seeds]
    for folder in folders:
        summary = merge_runs(sorted(folder.glob(f"shard-*-of-{len(devices)}")), folder)
        if not args.quiet:
            print(markdown_table(summary), end="")
    if len(folders) > 1 and not args.quiet:
        from recon.evaluation.summary import seed_table

        print(seed_table(folders), end="")
    return 0


def _without_option(argv: list[str], option: str) -> list[str]:
    """``argv`` without ``option`` and its value (either ``--opt v`` or ``--opt=v``)."""
    out, skip = [], False
    for item in argv:
        if skip:
            skip = False
        elif item == option:
            skip = True
        elif not item.startswith(option + "="):
            out.append(item)
    return out


def _same(a: Path, b: Path) -> bool:
    return a.exists() and b.exists() and a.resolve() == b.resolve()


def _seeds(text: str) -> tuple[int, ...]:
    try:
        seeds = tuple(int(part) for part in text.split(","))
    except ValueError:
        raise InputError(f"--seeds takes comma-separated integers, got {text!r}") from None
    if len(set(seeds)) != len(seeds):
        raise InputError(f"--seeds lists a seed twice: {text!r}")
    return seeds


def run_diligent(args) -> int:
    from recon.evaluation.diligent import diligent_table, scale_shift_table, score_diligent, score_scale_shift

    if args.benchmark == "diligent-bini":
        rows = score_diligent(args.data, mode=args.bini_mode)
        table = diligent_table(rows)
    else:
        rows = score_scale_shift(args.data)
        table = scale_shift_table(rows)
    if args.out is not None:
        from recon.io.atomic import write_bytes_atomic

        args.out.mkdir(parents=True, exist_ok=True)
        write_bytes_atomic(
            args.out / "summary.json",
            (json.dumps({"benchmark": args.benchmark, "rows": rows}, indent=2) + "\n").encode(),
        )
        write_bytes_atomic(args.out / "summary.md", table.encode())
    if not args.quiet:
        print(table, end="")
    return 0


def score_mesh(args) -> int:
    """The MonoSDF protocol on each (--pred-mesh, --gt-mesh, --scene) triple, and their mean (the paper's number)."""
    from recon.evaluation.mesh_protocol import PAPER, read_mesh, read_scene, score_scene, scores_table
    from recon.extras import require

    require("open3d", "recon-eval mesh (TSDF fusion and sampling)")
    if not len(args.pred_mesh) == len(args.gt_mesh) == len(args.scene):
        raise InputError("give --pred-mesh, --gt-mesh and --scene once per scene, in the same order")
    if args.out is not None:
        from recon.io.outputs import check_outputs

        check_outputs([args.out / "summary.json", args.out / "summary.md"], [*args.pred_mesh, *args.gt_mesh])
    rows = {}
    for pred, gt, scene in zip(args.pred_mesh, args.gt_mesh, args.scene):
        scores = score_scene(read_mesh(pred), read_mesh(gt), read_scene(scene), refuse_mesh=not args.no_refuse)
        rows[scene.name] = scores.as_dict()
    mean, table = scores_table(rows, refused=not args.no_refuse)
    if args.out is not None:
        from recon.io.atomic import write_bytes_atomic

        args.out.mkdir(parents=True, exist_ok=True)
        record = {"refused": not args.no_refuse, "scenes": rows, "mean": mean, "paper": PAPER}
        write_bytes_atomic(args.out / "summary.json", (json.dumps(record, indent=2) + "\n").encode())
        write_bytes_atomic(args.out / "summary.md", table.encode())
    if not args.quiet:
        print(table, end="")
    return 0


def merge_shards(args) -> int:
    from recon.evaluation.runs import merge_runs
    from recon.evaluation.summary import markdown_table

    summary = merge_runs(args.shards, args.out)
    if not args.quiet:
        print(markdown_table(summary), end="")
    return 0


def summarize(args) -> int:
    from recon.evaluation.summary import markdown_table, read_summary, seed_table

    if len(args.runs) > 1:
        print(seed_table(args.runs), end="")
    else:
        print(markdown_table(read_summary(args.runs[0])), end="")
    return 0


def main(argv: "list[str] | None" = None) -> int:
    parser = build_parser()
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    configure_logging(PROG, args.quiet)
    commands = {"list": list_benchmarks, "run": run_benchmark, "mesh": score_mesh, "merge": merge_shards}
    work = {**commands, "summarize": summarize}[args.command]

    def guarded() -> int:
        with warnings.catch_warnings():
            return work(args)

    return run_cli(PROG, guarded, debug=args.debug)


if __name__ == "__main__":
    sys.exit(main())
