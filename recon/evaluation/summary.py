"""Dataset values from per-image rows, and their Markdown table beside the published numbers."""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from recon.core.metrics import DEPTH_METRICS, NORMAL_METRICS, PooledNormalErrors
from recon.errors import InputError, shown
from recon.evaluation.protocols import Benchmark, Split
from recon.evaluation.scoring import EvalSettings
from recon.io.structured import field, read_json

#: Share of images with a negative fitted scale above which a depth file is probably disparity.
NEGATIVE_SCALE_SHARE = 0.05


def _mean_of(rows: Iterable[dict], column: str) -> float | None:
    values = [float(r[column]) for r in rows if r.get(column) not in (None, "")]
    values = [v for v in values if math.isfinite(v)]
    return float(np.mean(values)) if values else None


def summarise(
    benchmark: Benchmark, rows: list[dict], pooled: PooledNormalErrors | None, settings: EvalSettings, split: Split
) -> dict:
    """The dataset values from the per-image rows (and the pooled normal state)."""
    scored = [r for r in rows if r.get("status") == "ok"]
    counts = {status: sum(r.get("status") == status for r in rows) for status in ("ok", "missing", "failed")}
    summary: dict = {
        "benchmark": benchmark.id,
        "task": benchmark.task,
        "n": len(rows),
        "n_scored": counts["ok"],
        "n_missing": counts["missing"],
        "n_failed": counts["failed"],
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
        summary["metrics"] = dict(pooled_stats if primary == "pooled" else per_image)
        summary["per_image"] = per_image
        summary["pooled"] = pooled_stats
        summary["n_undefined_normals"] = int(sum(int(r.get("normal_n_undefined") or 0) for r in scored))
    gc = _mean_of(scored, "gc")
    if gc is not None:
        summary["metrics"]["gc"] = gc
    summary["paper"] = {method: dict(values) for method, values in benchmark.paper.items()}
    summary["delta_to_paper"] = _deltas(summary["metrics"], benchmark)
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


def read_summary(folder: Path) -> dict:
    """A run's ``summary.json``, every field the tables read checked for its type."""
    path = folder / "summary.json"
    try:
        summary = read_json(path)
    except InputError as error:
        raise InputError(f"not a finished recon-eval run ({error.what})", path) from None
    field(summary, "benchmark", str, path)
    if field(summary, "task", str, path) not in ("depth", "normal"):
        raise InputError(f"the field task must be depth or normal, got {shown(summary['task'])}", path)
    for name in ("n", "n_scored", "n_missing", "n_failed"):
        field(summary, name, int, path, low=0)
    for name in field(summary, "metrics", dict, path):
        field(summary["metrics"], name, (float, type(None)), path)
    return summary


def seed_table(folders: list[Path]) -> str:
    """Runs of one benchmark with several seeds: per seed, mean ± std, and the best seed (the paper's protocol)."""
    summaries = [read_summary(f) for f in folders]
    if len({s["benchmark"] for s in summaries}) != 1:
        raise InputError("summarize combines runs of one benchmark; these differ", folders[0])
    task = summaries[0]["task"]
    key = "abs_rel" if task == "depth" else "mean"  # lower is better for both
    names = [n for n in summaries[0]["metrics"] if summaries[0]["metrics"][n] is not None]
    # A metric a later run lacks (or could not compute) is NaN in the table, never a formatting error.
    values = {n: np.array([s["metrics"].get(n) for s in summaries], dtype=float) for n in names}
    lines = ["| run | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for i, folder in enumerate(folders):
        lines.append(f"| {folder.name} | " + " | ".join(f"{values[n][i]:.4f}" for n in names) + " |")
    lines.append(
        "| mean ± std | " + " | ".join(f"{v.mean():.4f} ± {v.std(ddof=0):.4f}" for v in values.values()) + " |"
    )
    if key not in values or np.all(np.isnan(values[key])):
        raise InputError(f"no run has a {key} to rank the seeds by", folders[0] / "summary.json")
    best = int(np.nanargmin(values[key]))
    lines.append(
        f"| best-of-seeds by {key} ({folders[best].name}) | "
        + " | ".join(f"{values[n][best]:.4f}" for n in names)
        + " |"
    )
    return "\n".join(lines) + "\n"
