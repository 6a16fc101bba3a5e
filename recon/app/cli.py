"""``recon-app [options]``: the local web page of the toolkit (reconstruct, inspect, download).

Examples::

    recon-app                                   # http://127.0.0.1:7860, GeoWizard when its checkpoint is found
    recon-app --checkpoint geowizard-checkpoint --port 8000
    recon-app --host 0.0.0.0 --workers 2        # other machines may connect: mind who can reach it

The page runs what ``recon-mesh`` runs. The built-in example works
without a checkpoint (its rendered cues); a photo without depth and
normal cues needs GeoWizard. Every run happens in a worker process with a
time limit; uploads are bounded in bytes and pixels; the files of a
session are removed when its page is closed and all of them when the
server stops.

Exit status: 0 stopped (Ctrl-C), 2 bad options or Gradio missing.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
from pathlib import Path

from recon.argtypes import positive_float, positive_int
from recon.cli.common import ArgumentParser, run_cli
from recon.errors import InputError

PROG = "recon-app"


def build_parser() -> argparse.ArgumentParser:
    from geowizard.config import PredictorConfig
    from recon import __version__

    parser = ArgumentParser(
        prog=PROG,
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="\n\n".join(__doc__.split("\n\n")[1:]),
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s (geowizard-recon) {__version__}")
    server = parser.add_argument_group("server")
    server.add_argument(
        "--host", default="127.0.0.1", help="address to listen on (default: %(default)s, this machine only)"
    )
    server.add_argument("--port", type=positive_int, default=7860, help="port (default: %(default)s)")
    server.add_argument(
        "--share", action="store_true", help="also publish the page through a public Gradio link (needs internet)"
    )
    limits = parser.add_argument_group("limits for a shared machine")
    limits.add_argument(
        "--workers",
        type=positive_int,
        default=1,
        help="reconstructions run at the same time, one process each; the rest wait in the queue (default: 1)",
    )
    limits.add_argument(
        "--max-queue",
        "--queue-size",
        dest="max_queue",
        type=positive_int,
        default=20,
        help="requests that may wait for a worker; one more is told at once that the queue is full "
        "(default: %(default)s)",
    )
    limits.add_argument(
        "--max-upload-mb", type=positive_float, default=50.0, help="largest upload, MB (default: %(default)g)"
    )
    limits.add_argument(
        "--max-pixels",
        type=positive_int,
        default=16_000_000,
        help="largest image or cue map, height x width (default: %(default)d)",
    )
    limits.add_argument(
        "--time-limit", type=positive_float, default=300.0, help="longest run, seconds (default: %(default)g)"
    )
    parser.add_argument("--quiet", action="store_true", help="print only errors")
    parser.add_argument("--debug", action="store_true", help="tracebacks for unexpected errors")
    PredictorConfig.add_arguments(parser)
    return parser


def import_gradio():
    """Gradio, or a one-line :class:`recon.extras.MissingExtraError` that says how to install it."""
    from recon.extras import require

    require("app", "recon-app")
    import gradio

    return gradio


def predictor_summary(config) -> str:
    """The page's one line on what predicts missing cues (located now: fast, nothing loaded)."""
    from geowizard.loading import CheckpointNotFoundError
    from recon.extras import MissingExtraError

    try:
        _, identity = config.locate()
    except MissingExtraError as error:
        return f"none ({error}); the built-in example uses its rendered cues, photos need depth and normal cues"
    except CheckpointNotFoundError:
        return (
            f"none (GeoWizard checkpoint {config.checkpoint} not found: start recon-app with --checkpoint DIR); "
            f"the built-in example uses its rendered cues, photos need depth and normal cues"
        )
    return f"GeoWizard `{identity}`, {config.num_inference_steps} steps, ensemble {config.ensemble_size}"


def serve(args: argparse.Namespace) -> int:
    from geowizard.config import PredictorConfig

    root = Path(tempfile.mkdtemp(prefix="recon-app-"))
    os.environ["GRADIO_TEMP_DIR"] = str(root)  # Gradio keeps its uploads and its cache in our folder
    os.environ.setdefault("GRADIO_ANALYTICS_ENABLED", "False")
    import_gradio()
    from recon.app.page import AppSettings, build_page, page_theme
    from recon.app.pool import WorkerPool

    config = PredictorConfig.from_args(args)
    settings = AppSettings(
        root=root,
        predictor=predictor_summary(config),
        max_upload_mb=args.max_upload_mb,
        max_pixels=args.max_pixels,
        time_limit_s=args.time_limit,
    )
    workers = WorkerPool(args.workers, predictor=config, max_pixels=args.max_pixels, time_limit_s=args.time_limit)
    try:
        workers.start()  # the workers warm up while the server starts
        page = build_page(settings, workers)
        page.queue(max_size=args.max_queue)
        try:
            _, url, share_url = page.launch(
                server_name=args.host,
                server_port=args.port,
                share=args.share,
                max_file_size=int(args.max_upload_mb * 1e6),  # bytes
                prevent_thread_lock=True,
                quiet=True,
                show_error=True,
                theme=page_theme(),
            )
        except OSError as error:  # the port is taken, the address is not this machine's
            raise InputError(f"cannot serve on {args.host}:{args.port}: {error}") from None
        if not args.quiet:
            print(f"{PROG}: serving {url}" + (f" and {share_url}" if share_url else "") + " (Ctrl-C stops)", flush=True)
        page.block_thread()
    finally:
        workers.stop()
        shutil.rmtree(root, ignore_errors=True)
    return 0


def main(argv: "list[str] | None" = None) -> int:
    from recon.cli.common import configure_logging

    args = build_parser().parse_args(argv)
    configure_logging(PROG, args.quiet)
    return run_cli(PROG, lambda: serve(args), debug=args.debug)


if __name__ == "__main__":
    sys.exit(main())
