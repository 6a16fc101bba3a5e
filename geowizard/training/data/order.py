"""Which samples a micro-batch holds and how they are augmented, from counters alone (spec R5).

Sample ``i`` of a run (counting from 0 over every micro-batch of every process) is position
``i mod N`` of a permutation drawn from (seed, epoch = i div N); its crop, flip and colours come from
a generator seeded with (seed, epoch, position). Micro-batch ``k`` holds samples ``k·B … k·B + B − 1``.
Nothing depends on a stream's history, so a resumed run draws exactly what it would have drawn, a
data-loading worker computes the same thing as the main process, and the process that asks does not
matter.
"""

from __future__ import annotations

import functools
from collections.abc import Iterator, Sequence
from dataclasses import replace

import numpy as np
import torch

from geowizard.training.data.sample import Sample
from geowizard.training.data.transforms import PHOTOMETRIC, flip, photometric, random_crop

__all__ = ["FLIP_PROBABILITY", "MicroBatches", "epoch_order", "micro_batch_index"]

#: Probability of a horizontal flip (the reference's 0.4).
FLIP_PROBABILITY = 0.4


def micro_batch_index(step: int, accumulation: int, world_size: int, rank: int, a: int) -> int:
    """The global index of micro-batch ``a`` of optimiser step ``step`` on process ``rank`` of ``world_size``.

    Accelerate's sharding order, (step·A + a)·W + rank: one process accumulating A = 2 draws the very
    micro-batches that two processes with A = 1 draw.
    """
    return (step * accumulation + a) * world_size + rank


def usable(sample: Sample) -> Sample:
    """``sample`` as a dataset gave it, refused when it would train on the fill value alone: no valid pixel,
    or valid depth that is not finite and positive (every adapter's samples pass here before their crop)."""
    from recon.errors import InputError

    if not sample.valid.any():
        raise InputError("no pixel holds valid depth: the sample would train on the fill value alone", sample.name)
    measured = sample.depth[sample.valid]
    if not (np.all(np.isfinite(measured)) and measured.min() > 0):
        raise InputError("depth marked valid must be finite and positive", sample.name)
    return sample


class MicroBatches(torch.utils.data.Dataset):
    """Item ``k``: the list of ``batch_size`` augmented samples of global micro-batch ``k``.

    Parameters
    ----------
    dataset : sequence of Sample
    seed : int
    batch_size : int
        Samples per micro-batch (per process).
    resolution : (height, width)
        Of the random crops.
    """

    def __init__(self, dataset: Sequence[Sample], *, seed: int, batch_size: int, resolution: tuple[int, int]):
        if not len(dataset):
            raise ValueError("the dataset is empty")
        self.dataset, self.seed, self.batch_size, self.resolution = dataset, seed, batch_size, tuple(resolution)

    def __getitem__(self, k: int) -> list[Sample]:
        return [self.sample(i) for i in range(k * self.batch_size, (k + 1) * self.batch_size)]

    def sample(self, i: int) -> Sample:
        """Sample ``i`` of the run, cropped, flipped and recoloured by its own draws."""
        epoch, position = divmod(i, len(self.dataset))
        order = epoch_order(self.seed, epoch, len(self.dataset))
        rng = np.random.default_rng([self.seed, epoch, position])
        sample = random_crop(usable(self.dataset[int(order[position])]), *self.resolution, rng)
        sample = flip(sample) if rng.random() < FLIP_PROBABILITY else sample
        return replace(sample, rgb=photometric(sample.rgb, rng, *PHOTOMETRIC[sample.domain]))

    def loader(self, indices: Sequence[int], num_workers: int = 0) -> Iterator[list[Sample]]:
        """The micro-batches ``indices`` in order, read ahead by ``num_workers`` processes (0: on demand)."""
        if num_workers == 0:
            return (self[k] for k in indices)
        return iter(
            torch.utils.data.DataLoader(
                self, sampler=indices, batch_size=None, num_workers=num_workers, collate_fn=_keep, prefetch_factor=2
            )
        )


@functools.lru_cache(maxsize=4)
def epoch_order(seed: int, epoch: int, count: int) -> np.ndarray:
    """The data order of ``epoch``: a permutation of ``count`` drawn from (seed, epoch). Cached, because every
    sample of the epoch looks into it (drawing it costs about 0.1 s per million samples)."""
    order = np.random.default_rng([seed, epoch]).permutation(count)
    order.flags.writeable = False
    return order


def _keep(samples: list[Sample]) -> list[Sample]:
    """The DataLoader's collate function: samples stay numpy ``Sample`` objects (encoded on the device later)."""
    return samples
