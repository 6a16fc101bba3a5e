"""Export monocular cues to MonoSDF, SDFStudio, nerfstudio and dn-splatter.

``export_cues(scene, out, format)`` dispatches to one writer per format;
each takes a :class:`recon.cues.frames.CueScene` in the toolkit's
conventions and converts at the boundary (``../shared/specs/cue-formats.md``).
"""

from __future__ import annotations

from pathlib import Path

from recon.cues.frames import CueFrame, CueScene
from recon.cues.monosdf import write_monosdf
from recon.cues.nerfstudio import write_dnsplatter, write_nerfstudio
from recon.cues.sdfstudio import write_sdfstudio

#: Writers by format name: each returns (files written, the consumer's next command).
WRITERS = {
    "monosdf": write_monosdf,
    "sdfstudio": write_sdfstudio,
    "nerfstudio": write_nerfstudio,
    "dn-splatter": write_dnsplatter,
}

__all__ = ["CueFrame", "CueScene", "WRITERS", "export_cues"]


def export_cues(scene: CueScene, out: "str | Path", format: str, **options) -> tuple[list[Path], str]:
    """Write ``scene`` to ``out`` in ``format`` (a key of :data:`WRITERS`); options go to the writer."""
    if format not in WRITERS:
        raise ValueError(f"format must be one of {', '.join(WRITERS)}, got {format!r}")
    return WRITERS[format](scene, out, **options)
