"""Run one per-item task over many inputs, on this machine or on Ray, with resume, a manifest and a failed list.

``geowizard predict``, the prediction stage of ``recon-cues`` and
``recon-mesh`` on a folder share this runner. A task (:class:`BatchTask`)
says which files an item writes and how to compute them; the runner lists
what is left to do, runs the same per-item function in-process (the local
engine) or in Ray Data actors (``--ray``, one model per actor), and keeps
the run's state in the output folder's ``.batch/``. The design and its
measurements are in ``../shared/specs/scale-out.md``.
"""

from recon.batch.items import BatchItem, check_unique_keys
from recon.batch.options import BatchOptions, add_batch_arguments
from recon.batch.runner import BatchSummary, BatchTask, run_batch
from recon.batch.state import finished_keys, state_folder

__all__ = [
    "BatchItem",
    "BatchOptions",
    "BatchSummary",
    "BatchTask",
    "add_batch_arguments",
    "check_unique_keys",
    "finished_keys",
    "run_batch",
    "state_folder",
]
