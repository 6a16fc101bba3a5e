"""GeoWizard's conditioning inputs: geometry switcher, scene-distribution decoupler, v2 prompts.

Both switches are one-hot vectors encoded by taking the sine and the cosine
of the one-hot values themselves (no frequencies): a 4-vector for the
geometry [sin(g), cos(g)] and a 6-vector for the domain [sin(d), cos(d)].
v1 feeds their concatenation (10 values) to the UNet's "projection" class
embedding, which adds it to the time embedding; v2 feeds only the geometry
part (4 values) and puts the domain into a text prompt.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from geowizard.config import DOMAINS

# Note the order: the released model was trained with depth = [0, 1], normal = [1, 0].
_GEOMETRY_ONE_HOT = {"depth": (0.0, 1.0), "normal": (1.0, 0.0)}


def check_domain(domain: str) -> str:
    if domain not in DOMAINS:
        raise ValueError(f"domain must be one of {', '.join(DOMAINS)}; got {domain!r}")
    return domain


def _sin_cos(one_hot: np.ndarray) -> np.ndarray:
    return np.concatenate([np.sin(one_hot), np.cos(one_hot)])


def geometry_embedding(geometry: str) -> np.ndarray:
    """(4,) float64 [sin(g0), sin(g1), cos(g0), cos(g1)] for 'depth' or 'normal'."""
    if geometry not in _GEOMETRY_ONE_HOT:
        raise ValueError(f"geometry must be 'depth' or 'normal', got {geometry!r}")
    return _sin_cos(np.asarray(_GEOMETRY_ONE_HOT[geometry]))


def domain_embedding(domain: str) -> np.ndarray:
    """(6,) float64 [sin(d0..d2), cos(d0..d2)] of the domain's one-hot vector."""
    one_hot = np.zeros(len(DOMAINS))
    one_hot[DOMAINS.index(check_domain(domain))] = 1.0
    return _sin_cos(one_hot)


def class_labels(domain: str, members: int, *, version: str = "v1") -> torch.Tensor:
    """(2 * members, 10 | 4) float32 class labels for a batch laid out [depth × members, normal × members]."""
    return batch_class_labels([domain] * members, version=version)


def batch_class_labels(domains: Sequence[str], *, version: str = "v1") -> torch.Tensor:
    """(2B, 10 | 4) float32 class labels for B samples laid out [depth × B, normal × B].

    Row i (depth) and row B + i (normal) belong to sample i, whose domain is ``domains[i]``: the
    geometry part is repeated per branch, the domain part (v1 only) tiled over both branches.
    """
    if version not in ("v1", "v2"):
        raise ValueError(f"version must be 'v1' or 'v2', got {version!r}")
    rows = []
    for geometry in ("depth", "normal"):
        for domain in domains:
            label = geometry_embedding(geometry)
            if version == "v1":
                label = np.concatenate([label, domain_embedding(domain)])
            rows.append(label)
    return torch.tensor(np.stack(rows), dtype=torch.float32)


def domain_prompt(domain: str) -> str:
    """The v2 text prompt, e.g. 'indoor geometry'."""
    return f"{check_domain(domain)} geometry"
