"""Dataset values from per-image rows, and their Markdown table beside the published numbers."""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterable

import numpy as np

from recon.evaluation.benchmarks import Benchmark, Split
from recon.evaluation.metrics import DEPTH_METRICS, NORMAL_METRICS, PooledNormalErrors
from recon.evaluation.scoring import EvalSettings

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
