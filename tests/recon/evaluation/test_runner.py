"""The runner and recon-eval: resume, missing rows, refusals, the frame self-check, one-line errors, live GeoWizard."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from recon.core.conventions import convert_normals
from recon.errors import InputError
from recon.evaluation.cli import main
from recon.evaluation.datasets.archive import DataRoot
from recon.evaluation.predictions import CallablePredictions, PredictionFolder, PredictionInfo
from recon.evaluation.protocols import get_benchmark
from recon.evaluation.runs import Source, evaluate
from recon.evaluation.scoring import EvalSettings
from recon.testing import miniatures as fixtures
from tests.conftest import tiny_predictor_options


@pytest.fixture
def nyu(tmp_path):
    fixture = fixtures.write_nyu_folder(tmp_path / "data", frames=3)
    return (fixture, *fixtures.open_fixture("nyuv2-depth", fixture))


def run_args(benchmark_id, fixture):
    """``recon-eval run`` on a fixture, its custom split accepted."""
    return [
        "run",
        "--benchmark",
        benchmark_id,
        "--data",
        str(fixture.root),
        "--split-file",
        str(fixture.split),
        "--custom-split",
    ]


def score_folder(benchmark, reader, split, pred, out, **settings):
    """``evaluate`` of a prediction folder, quietly."""
    source = Source(folder=PredictionFolder(pred))
    return evaluate(benchmark, reader, split, source, out, EvalSettings(**settings), progress=False)


def rows_of(out):
    with open(out / "per_image.csv", newline="") as f:
        return list(csv.DictReader(f))


def test_a_missing_prediction_is_a_row_and_a_rerun_scores_only_it(tmp_path, nyu):
    _, benchmark, reader, split, samples = nyu
    pred = fixtures.write_planted_predictions(samples, tmp_path / "pred")
    held_back = pred / f"{samples[1].id}_depth.npy"
    held_back.rename(tmp_path / "held.npy")
    out = tmp_path / "out"
    summary = score_folder(benchmark, reader, split, pred, out)
    assert summary["n_missing"] == 1 and summary["n_scored"] == 2 and not summary["comparable"]
    assert [r["status"] for r in rows_of(out)] == ["ok", "missing", "ok"]
    first = rows_of(out)[0]
    (tmp_path / "held.npy").rename(held_back)
    summary = score_folder(benchmark, reader, split, pred, out)
    assert summary["n_missing"] == 0 and summary["metrics"]["abs_rel"] < 1e-12
    rows = rows_of(out)
    assert [r["sample_id"] for r in rows] == [s.id for s in samples]  # one row each, split order
    assert rows[0] == first  # not scored again


def test_a_callable_is_called_once_per_sample_across_reruns(tmp_path, nyu):
    _, benchmark, reader, split, samples = nyu
    calls = []
    truth = {s.rgb.tobytes(): s for s in samples}

    def predict(rgb):
        calls.append(1)
        return {"depth": truth[rgb.tobytes()].depth_gt * 2 + 1}

    source = lambda: Source(predict=CallablePredictions(predict, PredictionInfo()), info=PredictionInfo())
    out = tmp_path / "out"
    evaluate(benchmark, reader, split, source(), out, progress=False)
    assert len(calls) == 3 and (out / "predictions" / f"{samples[0].id}_depth.npy").is_file()
    (out / "per_image.csv").unlink()  # lose the scores: the saved predictions are re-scored, not re-predicted
    summary = evaluate(benchmark, reader, split, source(), out, progress=False)
    assert len(calls) == 3 and summary["n_scored"] == 3


def test_other_settings_into_the_same_folder_are_refused(tmp_path, nyu):
    _, benchmark, reader, split, samples = nyu
    pred = fixtures.write_planted_predictions(samples, tmp_path / "pred")
    score_folder(benchmark, reader, split, pred, tmp_path / "out")
    with pytest.raises(InputError, match="other settings"):
        score_folder(benchmark, reader, split, pred, tmp_path / "out", alignment="median")


def test_a_wrong_shape_names_the_file_and_keeps_what_was_scored(tmp_path, nyu):
    _, benchmark, reader, split, samples = nyu
    pred = fixtures.write_planted_predictions(samples, tmp_path / "pred")
    bad = pred / f"{samples[1].id}_depth.npy"
    np.save(bad, np.ones((240, 320)))
    out = tmp_path / "out"
    with pytest.raises(InputError, match="240x320 but the ground truth is 480x640") as caught:
        score_folder(benchmark, reader, split, pred, out)
    assert str(bad) in str(caught.value)
    assert [r["status"] for r in rows_of(out)] == ["ok"]
    summary = score_folder(benchmark, reader, split, pred, tmp_path / "resized", resize_predictions="bilinear")
    assert summary["n_scored"] == 3


def test_disparity_declared_as_depth_warns_of_negative_scales(tmp_path, nyu):
    _, benchmark, reader, split, samples = nyu
    pred = tmp_path / "pred"
    for sample in samples:
        (pred / sample.id).parent.mkdir(parents=True, exist_ok=True)
        np.save(pred / f"{sample.id}_depth.npy", 1.0 / np.where(sample.depth_gt > 0, sample.depth_gt, 5.0))
    with pytest.warns(UserWarning, match="probably disparity"):
        summary = score_folder(benchmark, reader, split, pred, tmp_path / "a")
    assert summary["n_negative_scale"] == 3
    (pred / "predictions.json").write_text('{"depth_kind": "disparity"}')
    summary = score_folder(benchmark, reader, split, pred, tmp_path / "b")
    assert summary["metrics"]["abs_rel"] < 1e-9


def test_the_frame_self_check_names_the_convention(tmp_path):
    fixture = fixtures.write_dsine(tmp_path)
    benchmark, reader, split, (sample,) = fixtures.open_fixture("nyuv2-normal", fixture)
    pred = tmp_path / "pred"
    (pred / "test").mkdir(parents=True)
    np.save(pred / f"{sample.id}_normal.npy", convert_normals(sample.normal_gt, "opencv", "geowizard"))
    with pytest.raises(InputError, match="look like the geowizard / dsine convention"):
        score_folder(benchmark, reader, split, pred, tmp_path / "a")
    (pred / "predictions.json").write_text('{"normal_convention": "geowizard"}')
    summary = score_folder(benchmark, reader, split, pred, tmp_path / "b")
    assert summary["metrics"]["mean"] < 1e-5


def test_the_flat_reference_layout_is_refused_when_stems_collide(tmp_path):
    fixture = fixtures.write_kitti(tmp_path)  # both frames are named 0000000005
    pred = tmp_path / "pred"
    pred.mkdir()
    (pred / "predictions.json").write_text('{"layout": "geowizard-ref"}')
    code = main(
        [
            *run_args("kitti-eigen", fixture),
            "--predictions",
            str(pred),
            "--out",
            str(tmp_path / "out"),
            "--quiet",
        ]
    )
    assert code == 2


@pytest.mark.parametrize(
    "case, message",
    [
        ("no_root", "no such dataset root"),
        ("checksum", "split checksum mismatch"),
        ("bad_manifest", "not a usable prediction manifest"),
        ("settings_typed", "the field settings must be a mapping or null, got 5"),
        ("predictor_typed", "the field predictor must be a string, got [1]"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys, case, message):
    fixture = fixtures.write_scannet(tmp_path)
    pred = fixtures.write_planted_predictions([], tmp_path / "pred")
    manifests = {
        "bad_manifest": '{"depth_kind": "inverse"}',
        "settings_typed": '{"settings": 5}',
        "predictor_typed": '{"predictor": [1]}',
    }
    if case in manifests:
        (pred / "predictions.json").write_text(manifests[case])
    data = tmp_path / "nowhere" if case == "no_root" else fixture.root
    argv = [
        "run",
        "--benchmark",
        "scannet-depth",
        "--data",
        str(data),
        "--split-file",
        str(fixture.split),
        "--predictions",
        str(pred),
        "--out",
        str(tmp_path / "out"),
    ]
    if case != "checksum":
        argv.append("--custom-split")
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("recon-eval: error: ") and message in err and err.count("\n") == 1


def test_the_cli_scores_a_folder_and_summarize_reads_it(tmp_path, capsys):
    fixture = fixtures.write_scannet(tmp_path)
    samples = fixtures.open_fixture("scannet-depth", fixture)[3]
    pred = fixtures.write_planted_predictions(samples, tmp_path / "pred")
    out = tmp_path / "out"
    argv = [*run_args("scannet-depth", fixture), "--predictions", str(pred), "--out", str(out)]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "| abs_rel | 0.000 | 6.1 | 6.4 |" in printed and "custom split" in printed
    run = json.loads((out / "run.json").read_text())
    assert run["split_sha256"] == __import__("hashlib").sha256(fixture.split.read_bytes()).hexdigest()
    assert run["predictions"]["depth_kind"] == "depth" and "finished" in run
    assert main(["summarize", str(out)]) == 0
    assert "scannet-depth: 1 of 1 scored" in capsys.readouterr().out


@pytest.mark.slow
def test_live_geowizard_from_a_tiny_checkpoint_with_two_seeds(tmp_path, capsys):
    from geowizard.testing import save_tiny_checkpoint

    checkpoint = save_tiny_checkpoint(tmp_path / "tiny")
    fixture = fixtures.write_scannet(tmp_path)
    out = tmp_path / "out"
    argv = [
        *run_args("scannet-depth", fixture),
        "--geowizard",
        *tiny_predictor_options(checkpoint),
        "--seeds",
        "0,1",
        "--out",
        str(out),
    ]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "best-of-seeds by abs_rel" in printed and "mean ± std" in printed
    for seed in (0, 1):
        run = json.loads((out / f"seed-{seed}" / "run.json").read_text())
        assert run["predictions"]["settings"]["seed"] == seed and run["predictions"]["predictor"] == "GeoWizard v1"
        saved = np.load(out / f"seed-{seed}" / "predictions" / "scene0001_00/color/000000_depth.npy")
        assert saved.shape == (48, 64) and np.isfinite(saved).all()
    a, b = (np.load(out / f"seed-{s}" / "predictions" / "scene0001_00/color/000000_depth.npy") for s in (0, 1))
    assert not np.array_equal(a, b)  # the seeds differ
    assert main(argv) == 0  # a finished run: nothing predicted again, same numbers


def test_each_sample_is_decoded_once_when_a_callable_predicts(tmp_path, nyu):
    _, benchmark, reader, split, samples = nyu
    loads = []
    original = reader.load
    reader.load = lambda line: loads.append(line) or original(line)
    truth = {s.rgb.tobytes(): s for s in samples}
    info = PredictionInfo()
    source = Source(predict=CallablePredictions(lambda rgb: {"depth": truth[rgb.tobytes()].depth_gt}, info), info=info)
    evaluate(benchmark, reader, split, source, tmp_path / "out", progress=False)
    assert sorted(loads) == sorted(split.lines)


def _scores(out):
    """The CSV rows without the timing column, and the summary's metrics."""
    rows = [{k: v for k, v in row.items() if k != "seconds"} for row in rows_of(out)]
    return rows, json.loads((out / "summary.json").read_text())["metrics"]


def test_shards_merge_to_the_unsharded_run(tmp_path, nyu):
    fixture, _, _, _, samples = nyu
    pred = fixtures.write_planted_predictions(samples, tmp_path / "pred", seed=3)
    for sample in samples[1:]:  # imperfect predictions, so the numbers mean something
        depth = np.load(pred / f"{sample.id}_depth.npy")
        np.save(
            pred / f"{sample.id}_depth.npy", depth * (1 + 0.01 * np.sin(np.arange(depth.size)).reshape(depth.shape))
        )
    common = [
        *run_args("nyuv2-depth", fixture),
        "--predictions",
        str(pred),
        "--quiet",
    ]
    assert main([*common, "--out", str(tmp_path / "whole")]) == 0
    for k in (0, 1):
        assert main([*common, "--out", str(tmp_path / "sharded"), "--shard", f"{k}/2"]) == 0
    assert len(rows_of(tmp_path / "sharded" / "shard-0-of-2")) == 2  # samples 0 and 2
    shards = [str(tmp_path / "sharded" / f"shard-{k}-of-2") for k in (1, 0)]
    assert main(["merge", *shards, "--out", str(tmp_path / "merged"), "--quiet"]) == 0
    assert _scores(tmp_path / "merged") == _scores(tmp_path / "whole")
    assert main(["merge", shards[0], "--out", str(tmp_path / "partial"), "--quiet"]) == 2  # shard 0 missing


@pytest.mark.slow
def test_gpus_runs_one_child_per_device_and_merges(tmp_path, nyu):
    fixture, _, _, _, samples = nyu
    pred = fixtures.write_planted_predictions(samples, tmp_path / "pred")
    argv = [
        *run_args("nyuv2-depth", fixture),
        "--predictions",
        str(pred),
        "--quiet",
        "--out",
        str(tmp_path / "out"),
    ]
    assert main([*argv, "--gpus", "cpu0,cpu1"]) == 0
    rows, metrics = _scores(tmp_path / "out")
    assert [r["sample_id"] for r in rows] == [s.id for s in samples] and metrics["abs_rel"] < 1e-12
    run = json.loads((tmp_path / "out" / "run.json").read_text())
    assert len(run["merged_from"]) == 2


@pytest.mark.slow
def test_geowizard_evaluate_is_recon_eval_run_geowizard(tmp_path, capfd):
    from geowizard.cli import main as geowizard_main
    from geowizard.testing import save_tiny_checkpoint

    fixture = fixtures.write_scannet(tmp_path)
    common = ["--benchmark", "scannet-depth", "--data", str(fixture.root), "--split-file", str(fixture.split)]
    assert geowizard_main(["evaluate", *common, "--out", str(tmp_path / "x")]) == 2  # the published split is checked
    assert "split checksum mismatch" in capfd.readouterr().err
    checkpoint = save_tiny_checkpoint(tmp_path / "tiny")
    argv = ["evaluate", *common, "--custom-split", *tiny_predictor_options(checkpoint), "--out", str(tmp_path / "out")]
    assert geowizard_main(argv) == 0
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["n_scored"] == 1 and (tmp_path / "out" / "predictions" / "predictions.json").is_file()


def test_protocols_set_the_aggregation_and_rounding(tmp_path):
    fixture = fixtures.write_dsine(tmp_path)
    benchmark = get_benchmark("nyuv2-normal")
    root = DataRoot(fixture.root)
    sample = benchmark.make_reader(root).load(fixture.split.read_text().split()[0])
    pred = tmp_path / "pred"
    (pred / "test").mkdir(parents=True)
    rng = np.random.default_rng(0)
    noisy = sample.normal_gt + rng.normal(0, 0.05, sample.normal_gt.shape)
    np.save(pred / f"{sample.id}_normal.npy", noisy)
    common = [
        *run_args("nyuv2-normal", fixture),
        "--predictions",
        str(pred),
        "--quiet",
    ]
    summaries = {}
    for protocol in ("dsine-normal", "marigold-normal"):
        assert main([*common, "--protocol", protocol, "--out", str(tmp_path / protocol)]) == 0
        summaries[protocol] = json.loads((tmp_path / protocol / "summary.json").read_text())
    assert summaries["dsine-normal"]["aggregation"] == "pooled"
    assert summaries["marigold-normal"]["aggregation"] == "per-image"
    per_image = summaries["marigold-normal"]["metrics"]["mean"]
    assert per_image == round(per_image, 4)  # Marigold's 4-decimal rounding
    assert per_image == pytest.approx(summaries["dsine-normal"]["per_image"]["mean"], abs=5e-5)


@pytest.mark.parametrize("line", ["../outside/rgb_0001.png ../outside/depth_0001.png", "/etc/rgb.png /etc/d.png"])
def test_split_lines_cannot_leave_the_dataset_root(tmp_path, capsys, line):
    fixture = fixtures.write_nyu_folder(tmp_path / "data", frames=1)
    fixture.split.write_text(line + "\n")
    out = tmp_path / "out"
    argv = [
        *run_args("nyuv2-depth", fixture),
        "--predictor",
        "numpy:ones_like",
        "--out",
        str(out),
    ]
    assert main(argv) == 2
    assert "leaves the dataset root" in capsys.readouterr().err
    assert not any(p.suffix == ".npy" for p in tmp_path.rglob("*"))


@pytest.mark.parametrize("damage", ["csv", "run", "hist"])
def test_a_damaged_run_folder_is_refused_in_one_line(tmp_path, capsys, damage):
    fixture = fixtures.write_dsine(tmp_path)
    samples = fixtures.open_fixture("nyuv2-normal", fixture)[3]
    pred = fixtures.write_planted_predictions(samples, tmp_path / "pred")
    out = tmp_path / "out"
    argv = [*run_args("nyuv2-normal", fixture), "--predictions", str(pred), "--out", str(out), "--quiet"]
    assert main(argv) == 0
    target = {"csv": "per_image.csv", "run": "run.json", "hist": "normal_hist.npz"}[damage]
    (out / target).write_bytes(b"[1, 2]" if damage == "run" else b"\x00garbage\xff")
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("recon-eval: error: ") and "new --out" in err and err.count("\n") == 1


def test_a_row_cut_short_by_a_killed_run_is_scored_again(tmp_path, nyu):
    _, benchmark, reader, split, samples = nyu
    pred = fixtures.write_planted_predictions(samples, tmp_path / "pred")
    out = tmp_path / "out"
    score_folder(benchmark, reader, split, pred, out)
    text = (out / "per_image.csv").read_text().splitlines()
    (out / "per_image.csv").write_text("\n".join(text[:-1] + [text[-1][:30]]) + "\n")  # the last row half-written
    summary = score_folder(benchmark, reader, split, pred, out)
    assert summary["n_scored"] == 3 and len(rows_of(out)) == 3


def test_zero_and_non_finite_normal_predictions_are_counted_and_score_90_degrees(tmp_path):
    fixture = fixtures.write_dsine(tmp_path)
    benchmark, reader, split, (sample,) = fixtures.open_fixture("nyuv2-normal", fixture)
    pred = fixtures.write_planted_predictions([sample], tmp_path / "pred")
    normal = np.load(pred / f"{sample.id}_normal.npy")
    normal[10, :5] = 0.0
    normal[11, :3] = np.nan
    np.save(pred / f"{sample.id}_normal.npy", normal)
    summary = score_folder(benchmark, reader, split, pred, tmp_path / "out", frame_check=False)
    n_valid = int(sample.normal_valid.sum())
    assert summary["n_undefined_normals"] == 8
    assert summary["metrics"]["mean"] == pytest.approx(8 * 90.0 / n_valid, abs=1e-6)


def test_pooled_statistics_are_rebuilt_for_images_scored_but_not_yet_saved(tmp_path):
    fixture = fixtures.write_dsine(tmp_path, frames=3)
    benchmark, reader, split, samples = fixtures.open_fixture("nyuv2-normal", fixture)
    pred = fixtures.write_planted_predictions(samples, tmp_path / "pred")
    for k, sample in enumerate(samples):  # a different error per image, so a lost image would show
        normal = np.load(pred / f"{sample.id}_normal.npy")
        normal[..., 0] += 0.05 * (k + 1)
        np.save(pred / f"{sample.id}_normal.npy", normal)
    first = score_folder(benchmark, reader, split, pred, tmp_path / "out")
    (tmp_path / "out" / "normal_hist.npz").unlink()  # as if killed after the rows, before the pooled state
    rows_before = rows_of(tmp_path / "out")
    again = score_folder(benchmark, reader, split, pred, tmp_path / "out")
    assert again["pooled"] == first["pooled"] and rows_of(tmp_path / "out") == rows_before


def test_geometric_consistency_of_consistent_and_inconsistent_predictions(tmp_path):
    """A tilted plane: predicted normals that fit the predicted depth score GC ≈ 0°, tilted ones their tilt."""
    root = tmp_path / "plane"
    root.mkdir()
    height, width, f = 48, 64, 60.0
    cols = np.mgrid[0:height, 0:width][1].astype(float)
    depth = 2.0 / (1 - 0.2 * (cols - (width - 1) / 2) / f)  # the plane z = 2 + 0.2 x
    normal = np.broadcast_to(np.array([0.2, 0.0, -1.0]) / np.hypot(0.2, 1.0), (height, width, 3)).copy()
    fixtures._png(root / "a.png", fixtures.encoded_rgb(height, width))
    np.save(root / "a_depth.npy", depth)
    np.save(root / "a_normal.npy", normal)
    (root / "eval.json").write_text(json.dumps({"fx": f}))
    pred = tmp_path / "pred"
    pred.mkdir()
    np.save(pred / "a_depth.npy", (depth - 1.0) / 3.0)  # affine-invariant depth
    tilt = np.radians(10)
    tilted = normal @ np.array([[1, 0, 0], [0, np.cos(tilt), -np.sin(tilt)], [0, np.sin(tilt), np.cos(tilt)]]).T
    gcs = {}
    for name, normals in (("consistent", normal), ("tilted", tilted)):
        np.save(pred / "a_normal.npy", normals)
        out = tmp_path / name
        argv = [
            "run",
            "--benchmark",
            "folder-normal",
            "--data",
            str(root),
            "--predictions",
            str(pred),
            "--gc",
            "--out",
            str(out),
            "--quiet",
            "--skip-frame-check",
        ]
        assert main(argv) == 0
        gcs[name] = json.loads((out / "summary.json").read_text())["metrics"]["gc"]
    assert gcs["consistent"] < 0.01
    expected = np.degrees(np.arccos(np.dot(normal[0, 0], tilted[0, 0])))  # 10° about x, for a normal off the y-z plane
    assert gcs["tilted"] == pytest.approx(expected, abs=0.01)


def test_no_output_can_overwrite_an_input(tmp_path, capsys):
    fixture = fixtures.write_scannet(tmp_path)
    _, _, _, samples = fixtures.open_fixture("scannet-depth", fixture)
    pred = fixtures.write_planted_predictions(samples, tmp_path / "pred")
    out = tmp_path / "out"
    out.mkdir()
    split_copy = out / "summary.json"  # a split file where the run would write its summary
    split_copy.write_bytes(fixture.split.read_bytes())
    argv = [
        "run",
        "--benchmark",
        "scannet-depth",
        "--data",
        str(fixture.root),
        "--split-file",
        str(split_copy),
        "--custom-split",
        "--predictions",
        str(pred),
        "--out",
        str(out),
    ]
    assert main(argv) == 2
    assert "refusing to overwrite the input" in capsys.readouterr().err
    assert split_copy.read_bytes() == fixture.split.read_bytes() and sorted(p.name for p in out.iterdir()) == [
        "summary.json"
    ]
    # merging shards into one of them would overwrite that shard's rows
    common = [*run_args("scannet-depth", fixture), "--predictions", str(pred), "--quiet", "--out", str(tmp_path / "r")]
    for k in (0, 1):
        assert main([*common, "--shard", f"{k}/2"]) == 0
    shard0 = tmp_path / "r" / "shard-0-of-2"
    before = (shard0 / "per_image.csv").read_bytes()
    assert main(["merge", str(shard0), str(tmp_path / "r" / "shard-1-of-2"), "--out", str(shard0)]) == 2
    assert (shard0 / "per_image.csv").read_bytes() == before


def test_max_pixels_bounds_the_dataset_and_the_predictions(tmp_path, capsys):
    fixture = fixtures.write_scannet(tmp_path)  # 48x64 = 3072 pixels
    _, _, _, samples = fixtures.open_fixture("scannet-depth", fixture)
    pred = fixtures.write_planted_predictions(samples, tmp_path / "pred")
    np.save(pred / f"{samples[0].id}_depth.npy", np.ones((96, 128)))  # a prediction larger than its frame
    common = [*run_args("scannet-depth", fixture), "--max-pixels", "3072"]
    assert main([*common, "--predictions", str(pred), "--out", str(tmp_path / "a")]) == 2
    err = capsys.readouterr().err
    assert "over the limit" in err and "000000_depth.npy" in err
    # a live predictor decodes the frame first: a limit under the frame's size stops there
    argv = [*common[:-1], "1000", "--predictor", "numpy:ones_like", "--out", str(tmp_path / "b")]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "over the limit" in err and "color/000000.jpg" in err


def test_a_huge_png_header_is_refused_by_the_toolkits_limit_before_decoding(tmp_path, capsys):
    import struct
    import zlib

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    fixture = fixtures.write_scannet(tmp_path)
    samples = fixtures.open_fixture("scannet-depth", fixture)[3]
    pred = fixtures.write_planted_predictions(samples, tmp_path / "pred")
    header = struct.pack(">IIBBBBB", 100_000, 100_000, 16, 0, 0, 0, 0)  # claims 10 gigapixels
    png = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IEND", b"")
    (fixture.root / "scene0001_00/depth/000000.png").write_bytes(png)
    argv = [*run_args("scannet-depth", fixture), "--predictions", str(pred), "--out", str(tmp_path / "out")]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "100000x100000 is 10000.0 megapixels, over the limit" in err and err.count("\n") == 1


@pytest.mark.slow
def test_live_geowizard_on_ray_scores_the_same_as_the_local_loop(local_ray, tmp_path):
    from geowizard.testing import save_tiny_checkpoint

    checkpoint = save_tiny_checkpoint(tmp_path / "tiny")
    fixture = fixtures.write_scannet(tmp_path)
    argv = [*run_args("scannet-depth", fixture), "--geowizard", *tiny_predictor_options(checkpoint)]
    argv += ["--cpus-per-worker", "1", "--quiet"]
    assert main([*argv, "--out", str(tmp_path / "local")]) == 0
    assert main([*argv, "--out", str(tmp_path / "ray"), "--ray", "--workers", "2"]) == 0
    assert _scores(tmp_path / "ray") == _scores(tmp_path / "local")
    name = "scene0001_00/color/000000_depth.npy"
    local, on_ray = (np.load(tmp_path / where / "predictions" / name) for where in ("local", "ray"))
    np.testing.assert_array_equal(on_ray, local)
    manifest = json.loads((tmp_path / "ray" / "predictions" / ".batch" / "manifest.json").read_text())
    assert manifest["engine"]["name"] == "ray" and manifest["counts"]["done"] == manifest["counts"]["inputs"]


def test_omniobject3d_scores_a_sample_list_and_refuses_a_wrong_line(tmp_path, capsys):
    fixture = fixtures.write_omniobject3d(tmp_path)
    samples = fixtures.open_fixture("omniobject3d-normal", fixture)[3]
    pred = fixtures.write_planted_predictions(samples, tmp_path / "pred")
    views = tmp_path / "views.txt"
    views.write_text("toy/toy_001/render/images/r_1.png\n")
    common = ["run", "--benchmark", "omniobject3d-normal", "--data", str(fixture.root), "--predictions", str(pred)]
    assert main([*common, "--sample-list", str(views), "--out", str(tmp_path / "one"), "--quiet"]) == 0
    summary = json.loads((tmp_path / "one/summary.json").read_text())
    assert summary["n"] == 1 and summary["metrics"]["mean"] < 1e-5 and not summary["comparable"]
    capsys.readouterr()
    views.write_text("toy/toy_001/render/r_1.png\n")
    assert main([*common, "--sample-list", str(views), "--out", str(tmp_path / "bad"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("recon-eval: error: expected <category>/<object>/render/images/r_<i>.png")
    assert err.count("\n") == 1 and str(fixture.root) in err


def test_non_finite_pixels_are_invalid_a_sample_without_a_valid_one_fails_and_the_exit_status_says_so(
    tmp_path, capsys, nyu
):
    fixture, *_, samples = nyu
    pred = fixtures.write_planted_predictions(samples, tmp_path / "pred")
    first, second = (tmp_path / "pred" / f"{s.id}_depth.npy" for s in samples[:2])
    depth = np.load(first)
    row, col = np.argwhere(samples[0].depth_valid)[0]
    depth[row, col] = np.nan  # one pixel: left out, the rest scored
    np.save(first, depth)
    np.save(second, np.full_like(np.load(second), np.nan))  # every pixel: nothing to score
    out = tmp_path / "out"
    assert main([*run_args("nyuv2-depth", fixture), "--predictions", str(pred), "--out", str(out), "--quiet"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        f"recon-eval: error: 1 of 3 samples not scored (0 missing, 1 failed; the reasons are in the "
        f"per-sample CSV), {out}"
    ]
    rows = {r["sample_id"]: r for r in rows_of(out)}
    assert rows[samples[0].id]["status"] == "ok" and rows[samples[0].id]["n_nonfinite"] == "1"
    assert float(rows[samples[0].id]["abs_rel"]) < 1e-9
    assert rows[samples[1].id]["status"] == "failed" and "no valid pixel" in rows[samples[1].id]["message"]
    assert rows[samples[2].id]["status"] == "ok"


def test_the_frame_self_check_is_per_sample_so_one_file_in_another_convention_fails_alone(tmp_path):
    fixture = fixtures.write_dsine(tmp_path, frames=3)
    benchmark, reader, split, samples = fixtures.open_fixture("nyuv2-normal", fixture)
    pred = fixtures.write_planted_predictions(samples, tmp_path / "pred")
    flipped = pred / f"{samples[1].id}_normal.npy"
    np.save(flipped, convert_normals(np.load(flipped), "opencv", "geowizard"))
    summary = score_folder(benchmark, reader, split, pred, tmp_path / "out")
    rows = {r["sample_id"]: r for r in rows_of(tmp_path / "out")}
    assert rows[samples[1].id]["status"] == "failed" and "geowizard" in rows[samples[1].id]["message"]
    assert [rows[s.id]["status"] for s in (samples[0], samples[2])] == ["ok", "ok"]
    assert summary["n_scored"] == 2 and summary["metrics"]["mean"] < 1e-5  # not 176°: the flipped file is out


@pytest.mark.parametrize(
    "command, file, damage, message",
    [
        ("summarize", "summary.json", [1, 2], "expected a mapping with the field benchmark, got [1, 2]"),
        ("summarize", "summary.json", {"metrics": None}, "the field benchmark is missing"),
        ("summarize", "summary.json", {"metrics": {"abs_rel": "x"}}, "the field abs_rel must be a number or null"),
        ("summarize", "summary.json", {"n": -1}, "the field n must be at least 0"),
        ("merge", "run.json", {"shard": 5}, "the field shard must be a list or null, got 5"),
        ("merge", "run.json", {"shard": [3, 2]}, "the field shard must be [k, n] with 0 <= k < n"),
        ("merge", "run.json", {"settings": {"bogus": 1}}, "not a run record of this version of recon-eval"),
        ("merge", "run.json", {"benchmark": 7}, "the field benchmark must be a string, got 7"),
        ("merge", "run.json", "[" * 10_000 + "]" * 10_000, "nested deeper than 64 levels"),
    ],
)
def test_damaged_summaries_and_run_records_are_one_line_naming_the_field(
    tmp_path, capsys, command, file, damage, message
):
    fixture = fixtures.write_scannet(tmp_path)
    samples = fixtures.open_fixture("scannet-depth", fixture)[3]
    pred = fixtures.write_planted_predictions(samples, tmp_path / "pred")
    out = tmp_path / "out"
    assert main([*run_args("scannet-depth", fixture), "--predictions", str(pred), "--out", str(out), "--quiet"]) == 0
    path = out / file
    if isinstance(damage, dict):
        damage = {**json.loads(path.read_text()), **damage}
        damage = {
            k: v
            for k, v in damage.items()
            if not (k == "benchmark" and "metrics" in damage and damage["metrics"] is None)
        }
    path.write_text(damage if isinstance(damage, str) else json.dumps(damage))
    argv = ["summarize", str(out)] if command == "summarize" else ["merge", str(out), "--out", str(tmp_path / "m")]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("recon-eval: error: ") and message in err and err.count("\n") == 1, err


def test_live_geowizard_with_a_damaged_checkpoint_stops_in_one_line_and_writes_no_run(tmp_path, capsys, nyu):
    from geowizard.testing import save_tiny_checkpoint

    checkpoint = save_tiny_checkpoint(tmp_path / "tiny")
    weights = checkpoint / "unet" / "diffusion_pytorch_model.safetensors"
    weights.write_bytes(weights.read_bytes()[: weights.stat().st_size // 2])
    out = tmp_path / "out"
    argv = [*run_args("nyuv2-depth", nyu[0]), "--geowizard", *tiny_predictor_options(checkpoint), "--out", str(out)]
    capsys.readouterr()  # the checkpoint writer's progress
    assert main([*argv, "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no sample could be predicted (3 failed; the first: cannot load" in err[0], err
    assert not out.exists()


def test_summarize_of_seeds_where_a_run_lacks_a_metric_shows_nan(tmp_path, capsys):
    fixture = fixtures.write_scannet(tmp_path)
    samples = fixtures.open_fixture("scannet-depth", fixture)[3]
    pred = fixtures.write_planted_predictions(samples, tmp_path / "pred")
    runs = [tmp_path / "seed-0", tmp_path / "seed-1"]
    for out in runs:
        assert (
            main([*run_args("scannet-depth", fixture), "--predictions", str(pred), "--out", str(out), "--quiet"]) == 0
        )
    summary = json.loads((runs[1] / "summary.json").read_text())
    summary["metrics"]["delta2"] = None
    (runs[1] / "summary.json").write_text(json.dumps(summary))
    capsys.readouterr()
    assert main(["summarize", *map(str, runs)]) == 0
    table = capsys.readouterr().out
    assert "| seed-1 |" in table and "nan" in table and "best-of-seeds by abs_rel (seed-0)" in table
