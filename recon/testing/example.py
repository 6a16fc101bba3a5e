"""The built-in example: a synthetic scene rendered by the toolkit, with GeoWizard-like cues.

``recon-mesh --example OUT`` reconstructs it end to end. The image is
shaded from the analytic normals (a checkerboard floor, coloured objects);
the cues are what GeoWizard would output for it: the exact depth passed
through an affine map and normalised to [0, 1] (0 near), and the exact
normals. The true depth and intrinsics come along for checking.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from recon.core.camera import Intrinsics, backproject
from recon.testing.synthetic import SCENES, ray_cast

if TYPE_CHECKING:  # pragma: no cover
    from recon.core.config import ReconstructionConfig
    from recon.inputs import PhotoInputs, PredictorFinder


@dataclass(frozen=True)
class ExampleScene:
    """image (H, W, 3) uint8; depth_affine (H, W) float32 in [0, 1]; normals_cv (H, W, 3) float32;
    depth_true (H, W) float64 metres (NaN where nothing is hit); intrinsics; domain."""

    image: np.ndarray
    depth_affine: np.ndarray
    normals_cv: np.ndarray
    depth_true: np.ndarray
    intrinsics: Intrinsics
    domain: str


def example_scene(
    width: int = 768, height: int = 576, *, scene: str = "floor", fov_deg: float = 60.0, seed: int = 0
) -> ExampleScene:
    """Render a :data:`recon.testing.synthetic.SCENES` scene and make GeoWizard-like cues for it."""
    K = Intrinsics.from_fov(width, height, fov_deg)
    depth, normals, hit, surface = ray_cast(K, SCENES[scene])
    rng = np.random.default_rng(seed)
    distorted = rng.uniform(0.5, 2.0) * depth + rng.uniform(-0.5, 0.5)
    lo, hi = np.nanmin(distorted), np.nanmax(distorted)
    depth_affine = np.where(hit, (distorted - lo) / (hi - lo), 1.0).astype(np.float32)
    image = _shade(depth, normals, hit, K, surface)
    return ExampleScene(
        image, depth_affine, normals.astype(np.float32), depth, K, "object" if scene == "object" else "indoor"
    )


def example_inputs(config: "ReconstructionConfig", *, find_predictor: "PredictorFinder | None" = None) -> "PhotoInputs":
    """What ``recon-mesh --example`` reconstructs: GeoWizard on the example's image when ``find_predictor(False)``
    finds a predictor, else its rendered cues, with ``note`` saying why (the scene's own domain either way)."""
    from recon.inputs import PhotoInputs, check_anchor, released_checkpoint

    scene = example_scene()
    config = replace(config, domain=scene.domain)
    check_anchor(config, scene.intrinsics.size)  # before a model is loaded
    predictor, note = (find_predictor or released_checkpoint)(False)
    depth, normal = (scene.depth_affine, scene.normals_cv) if predictor is None else (None, None)
    return PhotoInputs(scene.image, depth, normal, None, scene.intrinsics.size, config, predictor, note)


_PALETTE = np.array(
    [
        [0.80, 0.78, 0.72],
        [0.55, 0.70, 0.85],
        [0.85, 0.45, 0.35],
        [0.45, 0.75, 0.45],
        [0.90, 0.75, 0.35],
        [0.65, 0.50, 0.80],
    ]
)


def _shade(depth: np.ndarray, normals: np.ndarray, hit: np.ndarray, K: Intrinsics, surface: np.ndarray) -> np.ndarray:
    """Lambertian shading of a colour per surface; surfaces facing up get a checkerboard."""
    points = backproject(np.where(hit, depth, 1.0), K)
    light = np.array([-0.4, -0.6, -0.7])
    light /= np.linalg.norm(light)
    shade = 0.3 + 0.7 * np.clip(normals @ light, 0, 1)
    floor = normals[..., 1] < -0.9  # facing up (OpenCV y points down)
    checker = (np.floor(points[..., 0] * 2) + np.floor(points[..., 2] * 2)) % 2
    albedo = np.where(
        floor[..., None],
        np.where(checker[..., None] > 0, [0.85, 0.82, 0.75], [0.35, 0.32, 0.3]),
        _PALETTE[surface % len(_PALETTE)],
    )
    rgb = np.where(hit[..., None], albedo * shade[..., None], [0.75, 0.85, 0.95])
    return (np.clip(rgb, 0, 1) * 255).astype(np.uint8)
