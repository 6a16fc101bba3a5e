"""Benchmark evaluation: score depth and normal predictions by the published protocols.

Modules, from the numerical core outwards:

``alignment``    fit a prediction to metric ground truth, then clip (Marigold's protocol)
``metrics``      depth errors, normal angular errors (per-image and pooled), geometric consistency
``resize``       predictions of another shape resized to the ground truth (when asked)
``samples``      ``Sample``: one ground-truth frame in the toolkit's conventions
``datasets``     readers of the benchmarks' own file layouts (folders or tar archives)
``benchmarks``   each benchmark's reader, split checksum, depth range, aggregation and published numbers
``predictions``  where predictions come from: folders written by any predictor, or a callable
``scoring``      one sample scored by its benchmark's protocol; the normal frame self-check
``summary``      dataset values from the per-image rows, and their table beside the paper's
``runner``       the loop: per-image CSV, resume, shards, the run record
``monosdf``      the MonoSDF ScanNet mesh protocol (TSDF re-fusion, vertex distances)
``diligent``     the toolkit's own stages on DiLiGenT (BiNI, shift/scale and focal recovery)
``live``         GeoWizard run during an evaluation (the only module that drives the predictor)
``fixtures``     miniature benchmarks in their real formats, for tests and examples
``cli``          the ``recon-eval`` command

The readers and metrics import neither diffusers nor GeoWizard.
"""
