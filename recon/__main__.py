"""``python -m recon mesh|cues|eval|app ...`` runs ``recon-mesh``, ``recon-cues``, ``recon-eval`` or ``recon-app``."""

import sys

TOOLS = {
    "mesh": "recon.cli.recon_mesh",
    "cues": "recon.cues.cli",
    "eval": "recon.evaluation.cli",
    "app": "recon.app.cli",
}
USAGE = (
    "usage: python -m recon {mesh,cues,eval,app} ...  (the same as recon-mesh, recon-cues, recon-eval, recon-app)\n"
    "  mesh   a photo (or a folder of photos) to a mesh\n"
    "  cues   monocular cues for MonoSDF, SDFStudio, nerfstudio and dn-splatter\n"
    "  eval   score depth and normal predictions on the benchmarks\n"
    "  app    the local web page: reconstruct, inspect and download"
)


def main(argv: "list[str] | None" = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help"):
        print(USAGE)
        return 0 if argv else 2
    if argv[0] == "--version":
        from recon import __version__

        print(f"geowizard-recon {__version__}")
        return 0
    if argv[0] not in TOOLS:
        print(f"python -m recon: error: unknown tool {argv[0]!r}; choose mesh, cues, eval or app", file=sys.stderr)
        return 2
    import importlib

    return importlib.import_module(TOOLS[argv[0]]).main(argv[1:])


if __name__ == "__main__":
    sys.exit(main())
