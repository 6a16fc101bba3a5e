"""Options of the main job, as frozen dataclasses with a docstring under each field.

Kept free of numpy and of the numerical modules, so that the command-line
tools read their defaults (and print ``--help``) without starting them.
:class:`ReconstructionConfig` is re-exported by :mod:`recon.pipeline`
and :class:`MeshConfig` by :mod:`recon.core.mesh`, where they are used.
"""

from __future__ import annotations

from dataclasses import Field, dataclass, field, fields
from typing import Literal

from recon.argtypes import nonnegative_float, positive_int

DepthKind = Literal["affine", "metric"]
Frame = Literal["opencv", "opengl"]
Fusion = Literal["auto", "normals", "cue", "prior", "none"]
#: The fusion regimes of :func:`recon.core.fusion.fuse`.
FUSIONS: tuple[str, ...] = ("auto", "normals", "cue", "prior", "none")

#: The scene domains GeoWizard is conditioned on; each has its default median depth (recon.core.scale_shift).
DOMAINS: tuple[str, ...] = ("indoor", "outdoor", "object")

#: Largest image or map (height × width) a reader accepts unless told otherwise: 64 megapixels.
DEFAULT_MAX_PIXELS = 64_000_000

#: The scale-free BiNI prior weight of ``fusion="prior"`` (the toolkit's former default): the
#: normals decide the shape over about 10 pixels, the prior the depth at larger scales.
RECOMMENDED_PRIOR_WEIGHT = 1e-2


def option(
    default, *, help: str, label: str, group: str = "reconstruction", flag: str | None = None, **argparse_options
):
    """A field that is also an option of ``recon-mesh`` and of ``recon-app``'s page, declared once.

    ``recon-mesh``'s parser adds one argument per such field (:func:`declared_options`), named
    ``--<field-name>`` unless ``flag`` says otherwise, in the help section ``group`` ("cues", "camera",
    "reconstruction" or "output"), with argparse's ``add_argument`` keywords (``choices``, ``type``,
    ``action``); the parsed value fills the field. The page shows a field named ``label`` in its panel of
    ``group``: a choice for ``choices``, a check box for ``action="store_true"``, else a text field read
    with ``type``.
    """
    declared = {"flag": flag, "help": help, "label": label, "group": group, **argparse_options}
    return field(default=default, metadata={"option": declared})


def declared_options(config_class) -> list[Field]:
    """The fields of ``config_class`` that are declared with :func:`option`, in declaration order."""
    return [f for f in fields(config_class) if "option" in f.metadata]


def option_flag(declared: Field) -> str:
    """The command-line flag of a field declared with :func:`option` (``--<field-name>`` unless it says)."""
    return declared.metadata["option"]["flag"] or "--" + declared.name.replace("_", "-")


@dataclass(frozen=True)
class MeshConfig:
    """Discontinuity thresholds and cleaning of :func:`recon.core.mesh.depth_to_mesh`."""

    max_rel_depth_jump: float = 0.08
    """Cut a face when (max - min) / min of its corner depths exceeds this."""
    max_normal_jump_deg: float = 60.0
    """Cut a face when two of its corners' normals differ by more than this (degrees)."""
    min_bini_weight: float = 0.005
    """Cut a face with a grid edge whose BiNI row weight is below this (0.5 = smooth, 0 = switched off) ..."""
    bini_min_rel_depth_jump: float = 0.03
    """... when its relative depth range also exceeds this (BiNI switches off many edges of thin
    structures with only a small step; cutting those fragments them)."""
    min_component_fraction: float = 0.002
    """Drop connected pieces with fewer faces than this fraction of all faces (and fewer than 10 faces)."""
    face_fraction: float = 1.0
    """Fraction of the faces kept by quadric decimation (recon.core.mesh.decimate); 1 keeps every grid face."""

    def __post_init__(self) -> None:
        if not 0 < self.face_fraction <= 1:
            raise ValueError(f"face_fraction must lie in (0, 1], got {self.face_fraction}")


@dataclass(frozen=True)
class ReconstructionConfig:
    """Options of :func:`recon.reconstruct` (the command line's defaults come from here)."""

    domain: str = option(
        "indoor",
        choices=DOMAINS,
        label="Scene domain",
        help="GeoWizard scene domain; also picks the default median depth",
    )
    """GeoWizard scene domain: 'indoor', 'outdoor' or 'object'; also picks the default median depth."""
    depth_kind: DepthKind = option(
        "affine",
        choices=("affine", "metric"),
        group="cues",
        label="Depth kind",
        help="affine-invariant (GeoWizard, 0 near) or metric z-depth",
    )
    """Whether the depth cue is affine-invariant (GeoWizard, [0, 1], 0 near) or metric z-depth."""
    median_depth: float | None = None
    """Scale gauge: median depth in metres (default: per domain, see recon.core.scale_shift)."""
    anchor: tuple[tuple[int, int], float] | None = None
    """Scale gauge: ((row, col), metres) known distance at a pixel."""
    fusion: Fusion = "auto"
    """How the depth cue and the normals are combined (recon.core.fusion): 'auto' picks 'normals' or 'cue'
    from how noisy the cue is next to the normals; 'prior' is BiNI with ``prior_weight`` from its
    reference start (the former default); 'none' the normals alone."""
    prior_weight: float | None = None
    """Scale-free BiNI prior weight; None: the chosen regime's own (recon.core.fusion)."""
    k: float = option(
        2.0, flag="-k", type=nonnegative_float, label="Discontinuity sharpness k", help="BiNI discontinuity sharpness"
    )
    """BiNI sigmoid sharpness."""
    bini_max_iter: int = option(150, type=positive_int, label="BiNI iteration limit", help="BiNI iteration limit")
    """BiNI iteration limit."""
    bini_tol: float | None = None
    """BiNI relative-energy tolerance; None: the fusion regime's own."""
    keep_background: bool = option(
        False, action="store_true", label="Keep the sky (outdoor scenes)", help="outdoor: keep the sky/far region"
    )
    """Keep the far/sky region of outdoor scenes."""
    sky_min_depth: float = 0.97
    """Sky test (outdoor): affine depth above this ..."""
    sky_max_angle_deg: float = 20.0
    """... and normal within this many degrees of facing straight down the optical axis."""
    sky_min_piece: float = 0.001
    """Pieces of sky, or of scene within the sky, smaller than this fraction of the image switch sides."""
    undetermined_focal: Literal["default", "estimate"] = option(
        "default",
        choices=("default", "estimate"),
        group="camera",
        label="When the cues do not determine the focal length",
        help="when the cues do not determine the focal length: the default field of view, or the estimate",
    )
    """When the cues do not determine the focal length (recon.core.scale_shift): 'default' uses
    ``default_fov_deg``, 'estimate' keeps the estimate (both with a warning)."""
    default_fov_deg: float = 60.0
    """The horizontal field of view used then: a normal lens (about 31 mm full-frame equivalent)."""
    frame: Frame = option(
        "opengl",
        choices=("opengl", "opencv"),
        group="output",
        label="Mesh frame",
        help="mesh frame (y up, z toward the viewer; .glb is always opengl)",
    )
    """Output frame of the mesh: 'opengl' (y up, z toward the viewer) or 'opencv'."""
    mesh: MeshConfig = field(default_factory=MeshConfig)
    """Discontinuity cuts and cleaning of the mesh."""
