"""Predictor settings shared by the library and every command-line tool (``PredictorConfig``).

The defaults here are the toolkit's: 10 DDIM steps and an ensemble of 3
(the reference script uses 10 and 10), seed 0, 768 px processing
resolution, float32. The command-line options of ``geowizard predict``,
``recon-mesh`` and ``recon-cues`` are generated from this class, so their
help cannot drift from it; the reference script's spellings
(``--denoise_steps``, ``--ensemble_size``, ``--processing_res``,
``--half_precision``) are accepted as aliases.
"""

from __future__ import annotations

import argparse
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Literal

from geowizard.loading import (
    DEFAULT_REPO_ID,
    DEFAULT_REVISION,
    SD2_FOLDERS,
    SD2_REPO_ID,
    V1_FOLDERS,
    V2_FOLDERS,
    checkpoint_identity,
    locate_release,
)
from recon.core.config import DOMAINS  # noqa: F401  (GeoWizard's domains are the toolkit's)
from recon.extras import require

DTYPES = ("float32", "float16", "bfloat16")
#: Scene domains of GeoWizard's decoupler, in its one-hot order (here, so that --help needs no torch).


@dataclass(frozen=True)
class PredictorConfig:
    """How to load GeoWizard and how to run it."""

    checkpoint: str = DEFAULT_REPO_ID
    """Local folder in the released layout, or a Hugging Face Hub id."""
    revision: str | None = DEFAULT_REVISION
    """Hub revision (default: the pinned release; ignored for local folders)."""
    model_version: Literal["v1", "v2"] = "v1"
    """v1 (CLIP image conditioning, the release) or v2 (text-conditioned UNet)."""
    base_checkpoint: str = SD2_REPO_ID
    """v2 only: the Stable Diffusion 2 folder or Hub id its VAE and text encoder come from."""
    num_inference_steps: int = 10
    """DDIM steps (the reference script: 10)."""
    ensemble_size: int = 3
    """Ensemble members (the reference script: 10; 3 is about 3x faster and close in accuracy)."""
    seed: int = 0
    """Noise seed, the same for every image."""
    processing_resolution: int = 768
    """Longer side the model runs at; 0 keeps the input size."""
    timestep_spacing: Literal["leading", "trailing"] = "leading"
    """'leading' is the reference schedule; 'trailing' is a faster few-step deviation."""
    dtype: Literal["float32", "float16", "bfloat16"] = "float32"
    """Weights and activations; half precision needs a GPU to be faster."""
    device: str | None = None
    """torch device (default: cuda when available, else cpu)."""

    def __post_init__(self) -> None:
        if self.model_version not in ("v1", "v2"):
            raise ValueError(f"model_version must be 'v1' or 'v2', got {self.model_version!r}")
        if not (isinstance(self.num_inference_steps, int) and self.num_inference_steps >= 1):
            raise ValueError(f"num_inference_steps must be a positive integer, got {self.num_inference_steps!r}")
        if not (isinstance(self.ensemble_size, int) and self.ensemble_size >= 1):
            raise ValueError(f"ensemble_size must be a positive integer, got {self.ensemble_size!r}")
        if not (isinstance(self.processing_resolution, int) and self.processing_resolution >= 0):
            raise ValueError(f"processing_resolution must be an integer >= 0, got {self.processing_resolution!r}")
        if self.timestep_spacing not in ("leading", "trailing"):
            raise ValueError(f"timestep_spacing must be 'leading' or 'trailing', got {self.timestep_spacing!r}")
        if self.dtype not in DTYPES:
            raise ValueError(f"dtype must be one of {', '.join(DTYPES)}, got {self.dtype!r}")

    # ------------------------------------------------------------------ use
    def call_options(self, domain: str) -> dict:
        """Keyword arguments of :meth:`GeoWizardPipeline.__call__` for one image of ``domain``."""
        return dict(
            domain=domain,
            num_inference_steps=self.num_inference_steps,
            ensemble_size=self.ensemble_size,
            seed=self.seed,
            processing_resolution=self.processing_resolution,
            timestep_spacing=self.timestep_spacing,
            show_progress=False,
        )

    def settings(self) -> dict:
        """Every setting as plain values (for cache keys and manifests)."""
        return asdict(self)

    def locate(self) -> tuple[list[Path], str]:
        """The checkpoint folders this config loads, and their identity; fast (no model code is imported).

        Raises :class:`geowizard.loading.CheckpointNotFoundError` (with how
        to download it) when the checkpoint is neither a folder nor cached
        nor downloadable, and :class:`recon.extras.MissingExtraError` when the
        ``predict`` extra (torch, diffusers, ...) is not installed.
        """
        require("predict", "GeoWizard's prediction")
        root, base = locate_release(
            self.checkpoint, self.model_version, revision=self.revision, base_path_or_repo_id=self.base_checkpoint
        )
        if base is None:
            folders = [root / name for name in V1_FOLDERS]
        else:
            folders = [root / name for name in V2_FOLDERS] + [base / name for name in SD2_FOLDERS]
        return folders, checkpoint_identity(*folders)

    def resolved(self) -> tuple["PredictorConfig", str]:
        """This config with its checkpoint (and v2 base) replaced by the local folders :meth:`locate` finds, and
        their identity: what batch workers load, so that none of them downloads (on a cluster, a shared path)."""
        folders, identity = self.locate()
        local = replace(self, checkpoint=str(folders[0].parent), revision=None)
        if self.model_version == "v2":
            local = replace(local, base_checkpoint=str(folders[-1].parent))
        return local, identity

    def load_pipeline(self, *, progress: bool = True):
        """The :class:`geowizard.GeoWizardPipeline` this config describes, on its device and dtype.

        ``progress=False`` silences the weight-loading bars of diffusers and transformers.
        """
        require("predict", "GeoWizard's prediction")
        import torch

        from geowizard.pipeline import GeoWizardPipeline

        if not progress:
            from geowizard.loading import disable_loading_bars

            disable_loading_bars()
        return GeoWizardPipeline.from_pretrained(
            self.checkpoint,
            version=self.model_version,
            revision=self.revision,
            base_path_or_repo_id=self.base_checkpoint,
            device=self.device,
            torch_dtype=getattr(torch, self.dtype),
        )

    def load_predictor(self, *, progress: bool = True):
        """``predict(image, domain)``: the pipeline of :meth:`load_pipeline`, called with this config's options.

        ``progress``: the weight-loading bars, and on a terminal a bar over the denoising steps of each
        prediction (logs get none: no carriage-return frames).
        """
        import sys

        pipe = self.load_pipeline(progress=progress)
        show = progress and sys.stderr.isatty()

        def predict(image, domain: str):
            return pipe(image, **{**self.call_options(domain), "show_progress": show})

        return predict

    # ------------------------------------------------------------------ command line
    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        """Add the predictor options to ``parser`` (a group titled "GeoWizard predictor")."""
        from recon.argtypes import nonnegative_int, positive_int

        d = cls()
        group = parser.add_argument_group("GeoWizard predictor")
        group.add_argument(
            "--checkpoint",
            default=d.checkpoint,
            help="local folder in the released layout, or a Hub id (default: %(default)s)",
        )
        group.add_argument("--revision", default=d.revision, help="Hub revision (default: the pinned release)")
        group.add_argument(
            "--model-version",
            choices=["v1", "v2"],
            default=d.model_version,
            help="GeoWizard v1 (the release) or v2 (default: %(default)s)",
        )
        group.add_argument(
            "--base-checkpoint",
            default=d.base_checkpoint,
            help="v2 only: Stable Diffusion 2 folder or Hub id (default: %(default)s)",
        )
        # Each count under three spellings: ours, the diffusers argument's, the reference script's.
        counts = {
            "num_inference_steps": (("--steps", "--num-inference-steps", "--denoise_steps"), positive_int, "N"),
            "ensemble_size": (("--ensemble", "--ensemble-size", "--ensemble_size"), positive_int, "N"),
            "processing_resolution": (
                ("--processing-res", "--processing-resolution", "--processing_res"),
                nonnegative_int,
                "PX",
            ),
        }
        helps = {
            "num_inference_steps": "DDIM steps (default: %(default)s, as the reference)",
            "ensemble_size": "ensemble members (default: %(default)s; the reference script uses 10)",
            "processing_resolution": "longer side the model runs at; 0: native (default: %(default)s)",
        }
        for name, (flags, kind, metavar) in counts.items():
            group.add_argument(
                *flags, dest=name, type=kind, default=getattr(d, name), metavar=metavar, help=helps[name]
            )
        group.add_argument("--seed", type=int, default=d.seed, help="noise seed (default: %(default)s)")
        group.add_argument(
            "--timestep-spacing",
            choices=["leading", "trailing"],
            default=d.timestep_spacing,
            help="'trailing' is a faster few-step deviation from the reference (default: %(default)s)",
        )
        precision = group.add_mutually_exclusive_group()
        precision.add_argument(
            "--dtype", choices=DTYPES, default=d.dtype, help="weights and activations (default: %(default)s)"
        )
        precision.add_argument(
            "--half-precision",
            "--half_precision",
            dest="dtype",
            action="store_const",
            const="float16",
            help="same as --dtype float16 (the reference's flag)",
        )
        group.add_argument("--device", default=d.device, help="torch device (default: cuda if available, else cpu)")

    def to_arguments(self) -> list[str]:
        """The options of :meth:`add_arguments` that describe this config (settings that are None are left out,
        so they take the defaults): how a tool hands its predictor to another tool's command line."""
        values = {flag: getattr(self, name) for name, flag in _FLAGS.items()}
        return [text for flag, value in values.items() if value is not None for text in (flag, str(value))]

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> "PredictorConfig":
        """The config that :meth:`add_arguments`' options describe."""
        return cls(
            checkpoint=args.checkpoint,
            revision=args.revision,
            model_version=args.model_version,
            base_checkpoint=args.base_checkpoint,
            num_inference_steps=args.num_inference_steps,
            ensemble_size=args.ensemble_size,
            seed=args.seed,
            processing_resolution=args.processing_resolution,
            timestep_spacing=args.timestep_spacing,
            dtype=args.dtype,
            device=args.device,
        )


#: The option of each PredictorConfig field, as :meth:`PredictorConfig.add_arguments` spells it first.
_FLAGS = {
    "checkpoint": "--checkpoint",
    "revision": "--revision",
    "model_version": "--model-version",
    "base_checkpoint": "--base-checkpoint",
    "num_inference_steps": "--steps",
    "ensemble_size": "--ensemble",
    "seed": "--seed",
    "processing_resolution": "--processing-res",
    "timestep_spacing": "--timestep-spacing",
    "dtype": "--dtype",
    "device": "--device",
}
