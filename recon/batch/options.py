"""How a batch runs: the engine, its workers, the attempt bound (``BatchOptions``), and their command-line options."""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from typing import Literal


@dataclass(frozen=True)
class BatchOptions:
    """Engine settings of :func:`recon.batch.run_batch`; none of them changes an output.

    Attributes
    ----------
    engine : {'local', 'ray'}
        'local' runs the items in this process; 'ray' in Ray Data actors, one model each.
    address : str or None
        Ray cluster address ('auto' on a cluster's head, or 'HOST:6379'); None: ``ray.init()``'s own
        choice (``RAY_ADDRESS``, a running local cluster, else a new local instance).
    workers : int or None
        Most model replicas (None: the cluster's GPUs / ``gpus_per_worker``, else CPUs / ``cpus_per_worker``).
    gpus_per_worker : float or None
        GPUs per replica, fractional allowed (None: 1 on a cluster with GPUs, else 0).
    cpus_per_worker : int or None
        CPUs (and torch/numba threads) per replica (None: 2 with a GPU, 1 without; the local engine: every core).
    max_attempts : int
        Worker deaths tolerated per item before it is failed instead of retried again.
    overwrite : bool
        Recompute every item, even complete ones, and accept other settings than the folder's.
    verbose : bool
        Show Ray's own logs and progress bars.
    """

    engine: Literal["local", "ray"] = "local"
    address: str | None = None
    workers: int | None = None
    gpus_per_worker: float | None = None
    cpus_per_worker: int | None = None
    max_attempts: int = 3
    overwrite: bool = False
    verbose: bool = False

    def __post_init__(self) -> None:
        if self.engine not in ("local", "ray"):
            raise ValueError(f"engine must be 'local' or 'ray', got {self.engine!r}")
        for name in ("workers", "cpus_per_worker"):
            value = getattr(self, name)
            if value is not None and not (isinstance(value, int) and value >= 1):
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if self.gpus_per_worker is not None and not self.gpus_per_worker >= 0:
            raise ValueError(f"gpus_per_worker must be >= 0, got {self.gpus_per_worker!r}")
        if not (isinstance(self.max_attempts, int) and self.max_attempts >= 1):
            raise ValueError(f"max_attempts must be a positive integer, got {self.max_attempts!r}")

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> "BatchOptions":
        """The options :func:`add_batch_arguments` describes; ``--address`` implies ``--ray``.

        Raises :class:`recon.extras.MissingExtraError` when Ray is asked for and not installed.
        """
        from recon.extras import require

        if args.ray or args.address:
            require("ray", "--ray" if args.ray else "--address")
        return cls(
            engine="ray" if args.ray or args.address else "local",
            address=args.address,
            workers=args.workers,
            gpus_per_worker=args.gpus_per_worker,
            cpus_per_worker=args.cpus_per_worker,
            max_attempts=args.max_attempts,
            overwrite=args.overwrite,
            verbose=args.debug,
        )


def add_batch_arguments(parser: argparse.ArgumentParser) -> None:
    """The option group every multi-item command shares (a group titled "many inputs")."""
    from recon.argtypes import nonnegative_float, positive_int

    group = parser.add_argument_group("many inputs (resume, Ray)")
    group.add_argument("--ray", action="store_true", help='run on Ray (pip install "geowizard-recon[ray]")')
    group.add_argument("--address", metavar="ADDR", help="Ray cluster to join ('auto' on its head); implies --ray")
    group.add_argument("--workers", type=positive_int, metavar="N", help="most model replicas (default: fill Ray)")
    group.add_argument("--gpus-per-worker", type=nonnegative_float, metavar="F", help="GPUs per replica, 0.5 allowed")
    group.add_argument(
        "--cpus-per-worker",
        type=positive_int,
        metavar="N",
        help="CPUs and threads per replica (default: Ray 2 with a GPU, else 1; local: all)",
    )
    group.add_argument(
        "--max-attempts",
        type=positive_int,
        default=3,
        metavar="K",
        help="worker deaths tolerated per input before it is failed (default: %(default)s)",
    )
    group.add_argument(
        "--overwrite", action="store_true", help="recompute complete outputs, also when made with other settings"
    )
