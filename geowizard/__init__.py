"""GeoWizard joint depth + normal diffusion predictor (Fu et al., ECCV 2024).

``from geowizard import GeoWizardPipeline`` (imported lazily: diffusers and
transformers load only when the pipeline is used).
"""

from __future__ import annotations

__all__ = ["GeoWizardPipeline", "Prediction"]


def __getattr__(name: str):
    if name == "GeoWizardPipeline":
        from geowizard.pipeline import GeoWizardPipeline

        return GeoWizardPipeline
    if name == "Prediction":
        from geowizard.output import Prediction

        return Prediction
    raise AttributeError(f"module 'geowizard' has no attribute {name!r}")
