"""The datasets a run file names, opened, and their mixture (spec §3.1, R1).

A run file's ``datasets`` entry is a folder in the generic layout, or a mapping that names an adapter::

    datasets:
      - my_data                                   # geowizard_dataset.json inside
      - {type: hypersim, path: hypersim, camera_parameters: metadata_camera_parameters.csv,
         split_file: metadata_images_split_scene_v1.csv, split: train, weight: 1}
      - {type: gobjaverse, path: gobjaverse, views: ["00000", "00010", "00020", "00030"], weight: 2}
      - {type: reference, path: metric3d_data, datasets: [hypersim, replica]}   # the reference's own layout

Mixing as the reference does (``dataset_mixture: concat``) draws every sample once per epoch, so each
dataset's share is its size's. ``weighted`` gives dataset d the share w_d / Σw instead: an epoch holds
N = max_d(n_d Σw / w_d) samples, so that every sample of every dataset appears at least once, and the
datasets with more share than size repeat theirs (each pass in its own order).
"""

from __future__ import annotations

import functools
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from geowizard.training.data.sample import Sample
from recon.errors import InputError

__all__ = ["ADAPTERS", "MixtureDataset", "dataset_weight", "open_dataset"]

#: The adapter of each ``type``, and the keys its mapping may hold besides ``type``, ``path`` and ``weight``.
ADAPTERS = {
    "folder": (),
    "hypersim": ("camera_parameters", "split_file", "split"),
    "gobjaverse": ("views", "fit"),
    "reference": ("datasets",),
}
#: Keys of an adapter mapping that are paths (read from the run file's folder).
PATH_KEYS = ("path", "camera_parameters", "split_file")


def open_dataset(
    spec: "str | os.PathLike[str] | Mapping", *, source: "str | Path" = "the run file"
) -> Sequence[Sample]:
    """The dataset of one ``datasets`` entry; errors name ``source``."""
    from geowizard.training.data.folder import FolderDataset

    if not isinstance(spec, Mapping):
        return FolderDataset(spec)
    kind = spec.get("type", "folder")
    if kind not in ADAPTERS:
        raise InputError(f"unknown dataset type {kind!r}; use one of {', '.join(ADAPTERS)}", source)
    unknown = sorted(set(spec) - {"type", "path", "weight", *ADAPTERS[kind]})
    if unknown or "path" not in spec:
        problem = f"unknown keys {', '.join(unknown)}" if unknown else "no path"
        raise InputError(f"a {kind} dataset entry has {problem}", source)
    options = {key: spec[key] for key in ADAPTERS[kind] if key in spec}
    if kind == "folder":
        return FolderDataset(spec["path"])
    if kind == "hypersim":
        from geowizard.training.data.hypersim import HypersimDataset

        if "camera_parameters" not in options:
            raise InputError(
                "a hypersim dataset entry needs camera_parameters (metadata_camera_parameters.csv)", source
            )
        return HypersimDataset(spec["path"], **options)
    if kind == "reference":
        from geowizard.training.data.reference_layout import reference_datasets

        return MixtureDataset(reference_datasets(spec["path"], options.get("datasets")))  # concatenated, as there
    from geowizard.training.data.gobjaverse import GObjaverseDataset

    if "views" in options:
        options["views"] = tuple(options["views"])
    if "fit" in options:
        options["fit"] = None if options["fit"] is None else tuple(options["fit"])
    return GObjaverseDataset(spec["path"], **options)


def dataset_weight(spec: "str | os.PathLike[str] | Mapping", dataset: Sequence[Sample]) -> float:
    """The mixing weight of an entry: its ``weight``, else its folder manifest's, else 1."""
    if isinstance(spec, Mapping) and "weight" in spec:
        weight = spec["weight"]
    else:
        weight = getattr(getattr(dataset, "manifest", None), "weight", 1.0)
    if not (isinstance(weight, (int, float)) and weight > 0):
        raise ValueError(f"a dataset weight must be a positive number, got {weight!r}")
    return float(weight)


class MixtureDataset(Sequence):
    """Several datasets as one sequence: concatenated (``weights=None``) or at the given shares.

    Parameters
    ----------
    datasets : sequence of sequences of Sample
    weights : sequence of float, optional
        One per dataset; see the module documentation for the epoch they make.
    seed : int
        Orders each dataset's repeated passes.
    """

    def __init__(self, datasets: Sequence[Sequence[Sample]], weights: Sequence[float] | None = None, *, seed=0):
        self.datasets = list(datasets)
        sizes = np.array([len(d) for d in self.datasets], dtype=np.int64)
        if not len(sizes) or sizes.min() == 0:
            raise ValueError("a mixture needs datasets with samples")
        if weights is None:
            counts = sizes
        else:
            shares = np.asarray(weights, dtype=np.float64) / np.sum(weights)
            epoch = int(np.ceil(np.max(sizes / shares)))
            counts = np.maximum(np.rint(shares * epoch).astype(np.int64), sizes)
        self.sizes, self.counts, self.seed = sizes, counts, seed
        self.starts = np.concatenate([[0], np.cumsum(counts)])

    def __len__(self) -> int:
        return int(self.starts[-1])

    def __getitem__(self, index: int) -> Sample:
        if not 0 <= index < len(self):
            raise IndexError(index)
        d = int(np.searchsorted(self.starts, index, side="right") - 1)
        passes, position = divmod(int(index - self.starts[d]), int(self.sizes[d]))
        if passes:  # a repeat pass over the dataset, in its own order
            position = int(_pass_order(self.seed, d, passes, int(self.sizes[d]))[position])
        return self.datasets[d][position]

    def shares(self) -> list[float]:
        """Each dataset's share of an epoch."""
        return (self.counts / self.counts.sum()).tolist()

    def __repr__(self) -> str:
        parts = ", ".join(f"{n} x{c / n:.2g}" for n, c in zip(self.sizes, self.counts))
        return f"MixtureDataset({len(self)} per epoch: {parts})"


@functools.lru_cache(maxsize=16)
def _pass_order(seed: int, dataset: int, repeat: int, size: int) -> np.ndarray:
    order = np.random.default_rng([seed, dataset, repeat]).permutation(size)
    order.flags.writeable = False  # shared by every caller of the cache
    return order
