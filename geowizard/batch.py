"""``PredictTask``: ``geowizard predict``'s per-image work as a :mod:`recon.batch` task (local loop or Ray)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from geowizard.config import PredictorConfig


@dataclass(frozen=True)
class PredictTask:
    """Predict one image and write its nine files (:func:`geowizard.output.write_prediction`), named by its stem.

    Attributes
    ----------
    out : Path
        The output folder (shared by every worker).
    config : PredictorConfig
        As the user gave it: its settings guard the folder.
    loaded : PredictorConfig
        ``config`` with the checkpoint folders the driver resolved, which every worker loads (no download).
    checkpoint_identity : str
        A digest of the checkpoint's files.
    domain : str
    normal_convention : str
        Of ``<stem>_normal.npy/.png``.
    max_pixels : int
    """

    out: Path
    config: PredictorConfig
    loaded: PredictorConfig
    checkpoint_identity: str
    domain: str
    normal_convention: str
    max_pixels: int

    tool = "geowizard predict"
    guarded = True

    @classmethod
    def create(cls, out: Path, config: PredictorConfig, *, domain: str, normal_convention: str, max_pixels: int):
        """Resolve the checkpoint on the driver (a one-line error when it is missing) and build the task."""
        loaded, identity = config.resolved()
        return cls(Path(out), config, loaded, identity, domain, normal_convention, max_pixels)

    def options(self) -> dict:
        settings = self.config.settings()
        settings.pop("device")  # recorded in the manifest's engine, not a different prediction
        return {
            **settings,
            "checkpoint_identity": self.checkpoint_identity,
            "domain": self.domain,
            "normal_convention": self.normal_convention,
        }

    def outputs(self, key: str) -> list[Path]:
        from geowizard.output import output_files

        return output_files(self.out, key)

    def check(self, item) -> None:
        from recon.io.images import image_size

        image_size(item.path, max_pixels=self.max_pixels)  # the header: a bad file is found before the model loads

    def open(self):
        from geowizard.output import write_prediction
        from recon.io.images import open_image

        predict = self.loaded.load_predictor(progress=False)

        def run(item) -> None:
            prediction = predict(open_image(item.path, max_pixels=self.max_pixels), self.domain)
            write_prediction(self.out, item.key, prediction, self.normal_convention)

        return run
