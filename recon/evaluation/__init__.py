"""Benchmark evaluation: score depth and normal predictions by the published protocols.

Modules, from the numerical core outwards (the metrics themselves are
:mod:`recon.core.metrics`, shared with training validation):

``alignment``      fit a prediction to metric ground truth, then clip (Marigold's protocol)
``resize``         predictions of another shape resized to the ground truth (when asked)
``samples``        ``Sample``: one ground-truth frame in the toolkit's conventions
``datasets``       readers of the benchmarks' own file layouts (folders or tar archives)
``protocols``      each benchmark's reader, split checksum, depth range, aggregation and published numbers
``predictions``    where predictions come from: folders written by any predictor, or a callable
``scoring``        one sample scored by its benchmark's protocol; the normal frame self-check
``summary``        dataset values from the per-image rows, and their table beside the paper's
``runs``           the loop: per-image CSV, resume, shards, the run record
``mesh_protocol``  the MonoSDF ScanNet mesh protocol (TSDF re-fusion, vertex distances)
``diligent``       the toolkit's own stages on DiLiGenT (BiNI, shift/scale and focal recovery)
``live``           GeoWizard run during an evaluation (the only module that drives the predictor)
``cli``            the ``recon-eval`` command

Miniature benchmarks in the real formats, for tests and examples, are
:mod:`recon.testing.miniatures`. The readers and metrics import neither
diffusers nor GeoWizard. What users call is importable from here::

    from recon.evaluation import align_depth, depth_errors, normal_error_map, normal_stats, evaluate
"""

from __future__ import annotations

from recon._lazy import lazy_exports

#: Public name -> the module that defines it (loaded on first use).
_EXPORTS = {
    # alignment and the metrics
    "ALIGNMENTS": "recon.evaluation.alignment",
    "align_depth": "recon.evaluation.alignment",
    "least_squares_fit": "recon.core.metrics",
    "depth_errors": "recon.core.metrics",
    "normal_error_map": "recon.core.metrics",
    "normal_stats": "recon.core.metrics",
    "PooledNormalErrors": "recon.core.metrics",
    "geometric_consistency": "recon.core.metrics",
    "DEPTH_METRICS": "recon.core.metrics",
    "NORMAL_METRICS": "recon.core.metrics",
    # the mesh protocol
    "read_scene": "recon.evaluation.mesh_protocol",
    "score_scene": "recon.evaluation.mesh_protocol",
    "vertex_metrics": "recon.evaluation.mesh_protocol",
    "MeshScores": "recon.evaluation.mesh_protocol",
    # benchmarks, predictions and runs
    "get_benchmark": "recon.evaluation.protocols",
    "load_split": "recon.evaluation.protocols",
    "PredictionFolder": "recon.evaluation.predictions",
    "CallablePredictions": "recon.evaluation.predictions",
    "EvalSettings": "recon.evaluation.scoring",
    "Source": "recon.evaluation.runs",
    "evaluate": "recon.evaluation.runs",
    "merge_runs": "recon.evaluation.runs",
    "markdown_table": "recon.evaluation.summary",
}

__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
