"""recon-app's page (Gradio): the inputs on the left, the mesh, the maps, the report and the downloads on the right.

The handlers only translate between the page and :mod:`recon.app.job`:
the form becomes an :class:`~recon.app.job.AppRequest`, a
:class:`~recon.app.pool.WorkerPool` runs it, and its files fill the
outputs. Each browser session gets a folder under the server's temporary
root; a new run replaces the session's previous files, and closing the
page removes them.
"""

import contextlib
import itertools
import math
import queue
import shutil
import threading
from dataclasses import dataclass
from pathlib import Path

import gradio as gr  # this module is the app's Gradio edge: recon.app.cli checks that Gradio is installed first

from recon.app.job import CAMERA_MODES, DECLARED, PAGE_LABELS, AppRequest, AppResult, page_number
from recon.app.pool import RunFailed, WorkerPool
from recon.errors import InputError, one_line

__all__ = ["AppSettings", "build_page", "page_theme"]

#: How long Gradio keeps a result's files for the page's links (its cache): every 10 minutes, the files
#: older than an hour are deleted (and all of them when the server stops).
CACHE_CLEANUP = (600, 3600)
#: recon-mesh's stages as the page names them, in order (progress bar).
STAGES = ("load", "predict", "mask", "scale/shift", "integrate", "mesh", "write", "downloads")


@dataclass(frozen=True)
class AppSettings:
    """What the server was started with (see ``recon-app --help``)."""

    root: Path
    """Temporary folder of this server, Gradio's cache folder (its uploads) and the sessions' results."""
    predictor: str
    """What predicts missing cues, for the page's header (a checkpoint, or why there is none)."""
    max_upload_mb: float = 50.0
    max_pixels: int = 16_000_000
    time_limit_s: float = 300.0


class Sessions:
    """The files of each browser session: a folder of results per run, and the uploads it used.

    A new run replaces the session's previous results; :meth:`close` (the page is closed) removes its
    results and its uploads. Both lie inside ``root``, Gradio's cache folder, so Gradio serves the
    results from there instead of keeping copies of its own, and nothing outside it is ever removed.
    """

    def __init__(self, root: Path) -> None:
        self.root = root
        self.results = root / "sessions"
        self._count = itertools.count()
        self._uploads: dict[str, set[Path]] = {}
        self._lock = threading.Lock()  # the handlers run in Gradio's threads

    def new_run(self, session: str, uploads=()) -> Path:
        """A fresh folder for the session's next run (its previous results removed); ``uploads`` go at close."""
        mine = {Path(p).resolve() for p in uploads}
        with self._lock:
            self._uploads.setdefault(session, set()).update(p for p in mine if p.is_relative_to(self.root.resolve()))
            folder = self.results / _safe(session)
            shutil.rmtree(folder, ignore_errors=True)
            run = folder / f"run-{next(self._count)}"
            run.mkdir(parents=True)
        return run

    def close(self, session: str) -> None:
        with self._lock:
            shutil.rmtree(self.results / _safe(session), ignore_errors=True)
            # Gradio keeps one file per content: two sessions that uploaded the same photo share it, and
            # it goes with the last of them.
            uploads = self._uploads.pop(session, set())
            uploads -= set().union(*self._uploads.values())
        for upload in uploads:
            upload.unlink(missing_ok=True)
            with contextlib.suppress(OSError):  # Gradio keeps each upload in a folder of its own
                upload.parent.rmdir()


def file_input(**options) -> gr.File:
    """A ``gr.File`` input (a path) whose preprocessing leaves no file behind.

    Gradio 6's ``File._process_single_file`` makes an empty ``NamedTemporaryFile(delete=False)`` in its
    cache for every file of every run and never uses it: the cache would gain one empty file per cue per
    run until the server stops. This input does the rest of what it does (the file-type check) and gives
    the uploaded path, as Gradio does. Were Gradio to rename the method, the empty files would come back
    (``tests/recon/app/test_page.py`` would say so), nothing worse.
    """
    from gradio.utils import NamedString
    from gradio_client import utils as client_utils

    field = gr.File(**options)

    def uploaded_path(data) -> str:
        if field.file_types and not client_utils.is_valid_file(data.path, field.file_types):
            raise gr.Error(f"{field.label}: upload a file of the types {', '.join(field.file_types)}")
        return NamedString(data.path)

    field._process_single_file = uploaded_path
    return field


def _safe(session: str) -> str:
    """A session id as a folder name (Gradio's are alphanumeric; anything else is dropped)."""
    return "".join(c for c in session if c.isalnum())[:64] or "anonymous"


def build_page(settings: AppSettings, workers: WorkerPool):
    """The Gradio ``Blocks`` of the app (not launched)."""
    from recon.core.config import FUSIONS, RECOMMENDED_PRIOR_WEIGHT
    from recon.core.conventions import CONVENTIONS

    sessions = Sessions(settings.root)

    def run(request: AppRequest, session: str | None, progress):
        """Run ``request`` on a worker; yield the page's outputs when the mesh is ready and when the downloads are."""
        folder = sessions.new_run(session or "anonymous", request.uploads().values())
        events: queue.Queue = queue.Queue()

        def work() -> None:
            try:
                result = workers.run(
                    request,
                    folder,
                    stage=lambda name: events.put(("stage", name)),
                    shown=lambda partial: events.put(("shown", partial)),
                )
            except RunFailed as error:
                events.put(("error", str(error)))
            except Exception as error:  # the pool itself failed: still a message, never a stack trace
                events.put(("error", f"the server failed: {one_line(error)}"))
            else:
                events.put(("done", result))

        threading.Thread(target=work, daemon=True).start()
        while True:
            kind, value = events.get()
            if kind == "stage":
                progress((STAGES.index(value), len(STAGES)) if value in STAGES else None, desc=value)
            elif kind == "error":
                yield failed(value)
                return
            else:
                yield outputs_of(value)
                if kind == "done":
                    return

    def failed(message: str) -> tuple:
        """The outputs of a run that failed: cleared, the message where the report goes (until the next run),
        and a notice at the top of the page."""
        gr.Warning(message, title="Could not reconstruct")
        return None, None, None, None, f"**Could not reconstruct**: {message}", "", None

    def outputs_of(result: AppResult) -> tuple:
        photo, depth, normals = (str(p) for p in result.pictures)
        timings = "| stage | seconds |\n|---|---:|\n" + "\n".join(f"| {n} | {t:.2f} |" for n, t in result.timings)
        model = gr.Model3D(str(result.mesh), camera_position=result.view)  # the view opens at the input camera
        return model, photo, depth, normals, result.report, timings, [str(p) for p in result.downloads]

    def reconstruct(values: dict, example: bool, session: str | None, progress):
        """The form's ``values`` (by field name) as a request, run; yields the page's outputs."""
        if example:  # it brings its own image and cues
            values = {**values, "photo": None, "depth": None, "normal": None, "mask": None}
        elif values["photo"] is None:
            yield failed("upload a photo first, or run the built-in example")
            return
        try:
            app_request = request_of(values)
        except InputError as error:
            yield failed(str(error))
            return
        yield from run(app_request, session, progress)

    with gr.Blocks(title="geowizard-recon", analytics_enabled=False, delete_cache=CACHE_CLEANUP) as page:
        gr.Markdown(
            "## geowizard-recon: a photo to a 3-D mesh\n"
            f"Depth and normal cues from GeoWizard or from your files; camera, scale and BiNI integration as in "
            f"`recon-mesh`. Predictor: {settings.predictor}. Uploads up to {settings.max_upload_mb:g} MB and "
            f"{settings.max_pixels / 1e6:g} megapixels; a run may take {settings.time_limit_s:g} s."
        )
        with gr.Row():
            with gr.Column(scale=1, min_width=320):
                photo = file_input(label="Photo", file_types=["image"], elem_id="photo")
                with gr.Row():
                    run_button = gr.Button("Reconstruct", variant="primary", elem_id="reconstruct")
                    example_button = gr.Button("Run the built-in example", elem_id="example")
                with gr.Accordion(
                    "Cues (optional: predicted by GeoWizard when missing)", open=False, elem_id="cues-panel"
                ):
                    gr.Markdown(
                        "Depth: `.npy`, 16-bit `.png`, `.exr`; normals: `.npy`, `.png`; mask: nonzero `.png`, `.npy`"
                    )
                    depth = file_input(label=PAGE_LABELS["--depth"], elem_id="depth")
                    normal = file_input(label=PAGE_LABELS["--normal"], elem_id="normal")
                    mask = file_input(label=PAGE_LABELS["--mask"], elem_id="mask")
                    declared = declared_fields("cues")
                    depth_scale = number_field(
                        "--depth-scale", "needed for a 16-bit PNG, e.g. 1000 for millimetres", "depth-scale"
                    )
                    convention = gr.Dropdown(
                        sorted(CONVENTIONS),
                        value="geowizard",
                        label=PAGE_LABELS["--normal-convention"],
                        elem_id="normal-convention",
                    )
                declared |= {name: declared_field(name) for name in ON_TOP}
                with gr.Accordion("Camera", open=False, elem_id="camera-panel"):
                    camera = gr.Radio(
                        list(CAMERA_MODES), value=next(iter(CAMERA_MODES)), label="Camera from", elem_id="camera"
                    )
                    camera_value = number_field("--fov", "degrees, pixels or mm, as chosen above", "camera-value")
                    declared |= declared_fields("camera")
                with gr.Accordion("Scale gauge", open=False, elem_id="gauge-panel"):
                    median_depth = number_field("--median-depth", "empty: the domain's default", "median-depth")
                    anchor = gr.Textbox(
                        "",
                        label=PAGE_LABELS["--anchor"],
                        info="instead of the median: ROW COL METRES",
                        placeholder="e.g. 240 320 2.5",
                        elem_id="anchor",
                    )
                with gr.Accordion("Reconstruction", open=False, elem_id="reconstruction-panel"):
                    fusion = gr.Dropdown(list(FUSIONS), value="auto", label=PAGE_LABELS["--fusion"], elem_id="fusion")
                    prior_weight = number_field(
                        "--prior-weight",
                        f"BiNI's depth-prior weight; given alone it means fusion 'prior' "
                        f"(recommended {RECOMMENDED_PRIOR_WEIGHT:g})",
                        "prior-weight",
                    )
                    declared |= declared_fields("reconstruction")
                with gr.Accordion("Mesh", open=False, elem_id="mesh-panel"):
                    decimate = gr.Slider(
                        0.05, 1.0, value=1.0, step=0.05, label=PAGE_LABELS["--decimate"], elem_id="decimate"
                    )
                    watertight = gr.Checkbox(
                        False,
                        label=PAGE_LABELS["--watertight"],
                        info="screened Poisson; vertex colours",
                        elem_id="watertight",
                    )
                    declared |= declared_fields("output")
            with gr.Column(scale=2):
                model = gr.Model3D(label="Mesh", clear_color=(1.0, 1.0, 1.0, 1.0), height=480, elem_id="mesh")
                with gr.Row():
                    shown_photo = gr.Image(label="Photo", type="filepath", format="png", elem_id="shown-photo")
                    shown_depth = gr.Image(label="Depth", type="filepath", format="png", elem_id="shown-depth")
                    shown_normals = gr.Image(label="Normals", type="filepath", format="png", elem_id="shown-normals")
                report = gr.Markdown(elem_id="report")
                timings = gr.Markdown(elem_id="timings")
                downloads = gr.File(label="Downloads", file_count="multiple", interactive=False, elem_id="downloads")
        fields = {"photo": photo, "depth": depth, "normal": normal, "mask": mask, "depth_scale": depth_scale}
        fields |= {"normal_convention": convention, "camera": camera, "camera_value": camera_value}
        fields |= {"median_depth": median_depth, "anchor": anchor, "fusion": fusion, "prior_weight": prior_weight}
        fields |= {"decimate": decimate, "watertight": watertight, **declared}
        shown = [model, shown_photo, shown_depth, shown_normals, report, timings, downloads]

        def named(values: dict) -> dict:
            return {name: values[component] for name, component in fields.items()}

        # Gradio gives a set of inputs as one dict by component, and the session and the progress bar by
        # the parameters' annotation and default.
        def from_photo(values: dict, request: gr.Request, progress=gr.Progress()):  # noqa: B008
            yield from reconstruct(named(values), False, request.session_hash, progress)

        def from_example(values: dict, request: gr.Request, progress=gr.Progress()):  # noqa: B008
            yield from reconstruct(named(values), True, request.session_hash, progress)

        # One queue for both buttons, as many at a time as there are workers.
        limit = dict(concurrency_id="reconstruction", concurrency_limit=len(workers.workers))
        run_button.click(from_photo, set(fields.values()), shown, api_name="reconstruct", **limit)
        example_button.click(from_example, set(fields.values()), shown, api_name="reconstruct_example", **limit)

        def close(request: gr.Request) -> None:
            sessions.close(request.session_hash or "anonymous")

        page.unload(close)
    return page


def page_theme():
    """Gradio's default theme with the system's fonts: the default downloads Google fonts, and a server
    without internet would wait for them."""
    system = ["ui-sans-serif", "system-ui", "sans-serif"]
    return gr.themes.Default(font=system, font_mono=["ui-monospace", "monospace"])


#: Declared options the page shows above the panels (every other one goes to the panel of its group).
ON_TOP = ("domain",)
#: Declared options the page does not show: glTF fixes the mesh frame.
NOT_SHOWN = ("frame",)


def declared_fields(group: str) -> dict:
    """The page's field of each option :data:`~recon.app.job.DECLARED` places in ``group``, by field name."""
    names = [n for n, d in DECLARED.items() if d.metadata["option"]["group"] == group]
    return {name: declared_field(name) for name in names if name not in ON_TOP + NOT_SHOWN}


def declared_field(name: str):
    """The field of a declared option: a choice, a check box, or a text field for an optional number."""
    declared = DECLARED[name]
    option = declared.metadata["option"]
    label, info, elem_id = option["label"], option["help"], name.replace("_", "-")
    if "choices" in option:
        choose = gr.Radio if len(option["choices"]) <= 3 else gr.Dropdown
        return choose(list(option["choices"]), value=declared.default, label=label, info=info, elem_id=elem_id)
    if option.get("action") == "store_true":
        return gr.Checkbox(declared.default, label=label, info=info, elem_id=elem_id)
    return gr.Textbox("", label=label, info=f"{info}; empty: {declared.default:g}", placeholder="auto", elem_id=elem_id)


def request_of(values: dict) -> AppRequest:
    """The request of the form's ``values`` (by field name): numbers read from their text, the declared
    options checked as their declarations say; raises :class:`InputError` in the page's words."""
    numbers = {
        name: page_number(values[name], PAGE_LABELS[option])
        for name, option in (
            ("depth_scale", "--depth-scale"),
            ("camera_value", "--fov"),
            ("median_depth", "--median-depth"),
            ("prior_weight", "--prior-weight"),
        )
    }
    settings = tuple((name, values[name]) for name in DECLARED if name in values)
    plain = ("photo", "depth", "normal", "mask", "normal_convention", "camera", "fusion", "decimate", "watertight")
    return AppRequest(
        **{name: values[name] for name in plain},
        **numbers,
        anchor=parse_anchor(values["anchor"]),
        settings=settings,
    )


def number_field(option: str, info: str, elem_id: str):
    """A text field for an optional number (see :func:`recon.app.job.page_number`), labelled as the page names
    ``option``."""
    return gr.Textbox("", label=PAGE_LABELS[option], info=info, placeholder="auto", elem_id=elem_id)


def parse_anchor(text: str) -> tuple[float, float, float] | None:
    """The known-depth field, "ROW COL METRES", as three finite numbers (None when empty)."""
    if not text or not text.strip():
        return None
    try:
        values = tuple(float(v) for v in text.split())
    except ValueError:
        values = ()
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise InputError(f"{PAGE_LABELS['--anchor']!r} is ROW COL METRES (three finite numbers), got {text.strip()!r}")
    return values
