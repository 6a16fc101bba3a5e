"""Benchmark evaluation: score depth and normal predictions by the published protocols.

Modules, from the numerical core outwards:

``alignment``    fit a prediction to metric ground truth, then clip (Marigold's protocol)
``metrics``      depth errors, normal angular errors (per-image and pooled), geometric consistency
``samples``      ``Sample`` (one ground-truth frame in the toolkit's conventions) and ``Benchmark``
``datasets``     readers of the benchmarks' own file layouts (folders or tar archives)
``predictions``  where predictions come from: folders written by any predictor, or a callable
``runner``       the loop: per-image CSV, resume, summary, run record
``cli``          the ``recon-eval`` command

The readers and metrics import neither diffusers nor GeoWizard.
"""
