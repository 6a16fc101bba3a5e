"""Export monocular cues to MonoSDF, SDFStudio, nerfstudio and dn-splatter.

``export_cues(scene, out, format)`` dispatches to one writer per format;
each takes a :class:`recon.cues.frames.CueScene` in the toolkit's
conventions and converts at the boundary (``../shared/specs/cue-formats.md``).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from functools import partial
from pathlib import Path

from recon.cues.frames import CueFrame, CueScene
from recon.cues.monosdf import planned_monosdf, write_monosdf
from recon.cues.nerfstudio import planned_nerfstudio, write_dnsplatter, write_nerfstudio
from recon.cues.sdfstudio import planned_sdfstudio, write_sdfstudio

#: Writers by format name: each returns (the files written, a list of path strings; the consumer's next command).
WRITERS = {
    "monosdf": write_monosdf,
    "sdfstudio": write_sdfstudio,
    "nerfstudio": write_nerfstudio,
    "dn-splatter": write_dnsplatter,
}

#: For each format, every file its writer may write: planned_files(out, n_frames, **options) -> paths.
PLANNERS = {
    "monosdf": planned_monosdf,
    "sdfstudio": planned_sdfstudio,
    "nerfstudio": planned_nerfstudio,
    "dn-splatter": partial(planned_nerfstudio, dn_splatter=True),
}

__all__ = ["PLANNERS", "WRITERS", "CueFrame", "CueScene", "export_cues", "planned_files"]


def export_cues(scene: CueScene, out: "str | Path", format: str, **options) -> tuple[Sequence[Path], str]:
    """Write ``scene`` to ``out`` in ``format`` (a key of :data:`WRITERS`); options go to the writer."""
    if format not in WRITERS:
        raise ValueError(f"format must be one of {', '.join(WRITERS)}, got {format!r}")
    from recon.io.outputs import output_set

    with output_set():  # the export appears complete or not at all
        return WRITERS[format](scene, out, **options)


def planned_files(format: str, out: "str | Path", n_frames: int, **options) -> Iterator[Path]:
    """Every file :func:`export_cues` may write for ``n_frames`` frames (made one at a time), to check first."""
    if format not in PLANNERS:
        raise ValueError(f"format must be one of {', '.join(PLANNERS)}, got {format!r}")
    return PLANNERS[format](out, n_frames, **options)
