"""Scenes with known answers, for tests, notebooks, benchmarks and the built-in example.

:mod:`recon.testing.synthetic`  analytic surfaces rendered to depth, normals and intrinsics
:mod:`recon.testing.example`    the built-in example scene of ``recon-mesh --example``
:mod:`recon.testing.quality`    mesh F-score against ground truth
:mod:`recon.testing.miniatures` miniature benchmarks in the real datasets' file layouts
"""
