"""recon-app in a real browser: headless Chromium (Debian's package) driven by Playwright against a served app."""

import io
import json
import os
import queue
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import zipfile

import numpy as np
import pytest
import trimesh
from PIL import Image

from recon.testing.example import example_scene
from tests.conftest import tiny_predictor_options
from tests.recon.app.test_job import load_mesh, vertex_colors

pytestmark = pytest.mark.slow

#: The 3-D view's clear colour (recon.app.page): white.
BACKGROUND = np.array([255, 255, 255])


@pytest.fixture(scope="module")
def browser():
    pytest.importorskip("gradio", reason="recon-app needs Gradio (pip install 'geowizard-recon[app]')")
    sync_api = pytest.importorskip("playwright.sync_api", reason="the browser tests need Playwright")
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        pytest.skip("the browser tests need Chromium (Debian: apt-get install chromium)")
    with sync_api.sync_playwright() as playwright:
        # SwiftShader: WebGL on the CPU, so the 3-D view renders on a machine without a GPU.
        launched = playwright.chromium.launch(
            executable_path=chromium, headless=True, args=["--enable-unsafe-swiftshader", "--use-angle=swiftshader"]
        )
        yield launched
        launched.close()


class ServedApp:
    """``recon-app`` on a free port of this machine, its temporary files under ``tmp``.

    Its output is read to the end by a thread of its own, so an app that logs more than a pipe holds
    never blocks on a write (and so never fails to stop).
    """

    def __init__(self, tmp, *options: str) -> None:
        with socket.socket() as probe:
            probe.bind(("127.0.0.1", 0))
            port = probe.getsockname()[1]
        self.tmp = tmp / "server-tmp"
        self.tmp.mkdir()
        env = {**os.environ, "TMPDIR": str(self.tmp), "PYTHONUNBUFFERED": "1"}
        command = [sys.executable, "-m", "recon", "app", "--port", str(port), *options]
        self.process = subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.url = f"http://127.0.0.1:{port}/"
        self.lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._read_output, daemon=True).start()
        line = self.lines.get(timeout=300)  # the first line: "serving URL", or the error that stopped it
        assert line.startswith(f"recon-app: serving {self.url}"), line

    def _read_output(self) -> None:
        for line in self.process.stdout:
            self.lines.put(line)
        self.lines.put("")  # the app closed its output: it is stopping

    @property
    def root(self):
        """The server's temporary folder."""
        (root,) = self.tmp.glob("recon-app-*")
        return root

    @property
    def sessions(self):
        return self.root / "sessions"

    def stop(self, signum: int = signal.SIGTERM) -> int:
        """Signal the app and wait until it has exited (it removes its files first).

        SIGTERM, not SIGINT: a process started in the background of a non-interactive shell (as CI may
        start the suite) inherits SIGINT ignored, and so does the app; it never saw the Ctrl-C.
        """
        self.process.send_signal(signum)
        try:
            return self.process.wait(timeout=300)  # a bound for a broken app, not a pause: exit ends the wait
        finally:
            self.process.kill()


@pytest.fixture
def served(tmp_path, request):
    apps = []

    def serve(*options: str) -> ServedApp:
        apps.append(ServedApp(tmp_path, *options))
        return apps[-1]

    yield serve
    for app in apps:
        if app.process.poll() is None:
            app.stop()


def upload(page, path, attempts: int = 3) -> None:
    """Give the photo input a file and wait until the page lists it.

    Gradio's upload has a known race between its upload and upload-progress requests
    (gradio-app/gradio#9514): now and then the file reaches the server but the page never lists it.
    A user would reload the page and try again; so does this helper.
    """
    from playwright.sync_api import TimeoutError as PlaywrightTimeout

    for attempt in range(attempts):
        try:
            page.set_input_files("#photo input[type=file]", str(path))
            page.wait_for_selector(listed("photo", path), timeout=40_000)
            return
        except PlaywrightTimeout:
            if attempt == attempts - 1:
                raise
            page.reload()
            page.wait_for_selector("#example")


def wait_for_run(page, timeout_s: float = 240) -> None:
    """Until the downloads of the run are listed (the last output to arrive)."""
    page.wait_for_function("document.querySelectorAll('#downloads a').length >= 5", timeout=timeout_s * 1000)


def rendered_mesh(page, timeout_s: float = 60) -> np.ndarray:
    """(H, W, 3) screenshot of the 3-D view once the mesh covers part of it (it loads and renders after the file)."""
    deadline = time.monotonic() + timeout_s
    while True:
        shot = np.asarray(Image.open(io.BytesIO(page.locator("#mesh canvas").screenshot())).convert("RGB"))
        if mesh_pixels(shot).mean() > 0.01 or time.monotonic() > deadline:
            return shot
        time.sleep(1)


def mesh_pixels(shot: np.ndarray) -> np.ndarray:
    return np.abs(shot.astype(int) - BACKGROUND).max(axis=2) > 8


def download(page, href: str) -> bytes:
    response = page.request.get(href)
    assert response.ok, response.status
    return response.body()


def check_downloads(page, tmp_path) -> dict[str, bytes]:
    """Every download link returns its file: the meshes load with faces and colours, the cue folders unzip."""
    links = [link.get_attribute("href") for link in page.locator("#downloads a").all()]
    files = {href.rsplit("/", 1)[-1]: download(page, href) for href in links}
    assert sorted(files) == sorted(["mesh.glb", "mesh.ply", "mesh_obj.zip", "cues_monosdf.zip", "cues_nerfstudio.zip"])
    for name in ("mesh.glb", "mesh.ply"):
        mesh = load_mesh(io.BytesIO(files[name]), name.split(".")[1])
        assert len(mesh.faces) > 0 and len(vertex_colors(mesh)) == len(mesh.vertices)
    with zipfile.ZipFile(io.BytesIO(files["mesh_obj.zip"])) as archive:
        archive.extractall(tmp_path / "obj")
    obj = trimesh.load(tmp_path / "obj" / "mesh.obj", force="mesh", process=False)
    assert len(obj.faces) > 0 and obj.visual.material.image is not None
    with zipfile.ZipFile(io.BytesIO(files["cues_monosdf.zip"])) as archive:
        assert "scan1/cameras.npz" in archive.namelist() and "scan1/000000_depth.npy" in archive.namelist()
    with zipfile.ZipFile(io.BytesIO(files["cues_nerfstudio.zip"])) as archive:
        assert "transforms.json" in archive.namelist() and "depths/frame_000000.png" in archive.namelist()
    return files


def test_the_example_in_a_browser_bad_uploads_and_downloads(browser, served, tmp_path):
    app = served()
    page = browser.new_page(viewport={"width": 1400, "height": 1100})
    page.goto(app.url)
    page.wait_for_selector("#example")
    page.screenshot(path=tmp_path / "before.png", full_page=True)

    # An upload that is not an image: a readable message on the page, and the server goes on serving.
    broken = tmp_path / "holiday.png"
    broken.write_bytes(b"\x89PNG\r\n\x1a\nnot really")
    upload(page, broken)
    page.click("#reconstruct")
    page.wait_for_selector("#report >> text=not a readable image", timeout=60_000)  # and a notice at the top
    text = page.inner_text("body")
    assert "Traceback" not in text and str(app.tmp) not in text  # no stack trace, no server path

    page.click("#example")
    wait_for_run(page)
    shot = rendered_mesh(page)
    page.screenshot(path=tmp_path / "after.png", full_page=True)
    covered = mesh_pixels(shot)
    assert 0.05 < covered.mean() < 0.95, covered.mean()
    # The textured mesh shows the photo's colours: a dark or metallic material would not.
    photo = example_scene().image.reshape(-1, 3).mean(0)
    seen = shot[covered].mean(0)
    measured = {"covered": covered.mean(), "mean_rgb_seen": seen.tolist(), "mean_rgb_photo": photo.tolist()}
    (tmp_path / "render.json").write_text(json.dumps(measured))  # beside the screenshots, for the record
    # Measured: the matte material 27 levels off at most (the view frames the scene differently from the
    # photo) and 1.05 times as bright; glTF's default metallic material 41 levels off and 0.69 times as bright.
    luminance = np.array([0.299, 0.587, 0.114])
    assert np.abs(seen - photo).max() < 35 and 0.85 < (seen @ luminance) / (photo @ luminance) < 1.25, measured
    for picture in ("#shown-photo", "#shown-depth", "#shown-normals"):
        size = page.locator(f"{picture} img").evaluate("img => [img.naturalWidth, img.naturalHeight]")
        assert size == [768, 576], picture
    assert "fx = 665.0 px" in page.locator("#report").inner_text()
    assert "integrate" in page.locator("#timings").inner_text()
    check_downloads(page, tmp_path)

    # Closing the page removes the session's results and uploads; stopping the server removes the rest.
    assert len(list(app.root.rglob("mesh.glb"))) == 1 and list(app.root.rglob("holiday.png"))  # served, not copied
    page.close()
    deadline = time.monotonic() + 30
    while any(app.sessions.iterdir()) and time.monotonic() < deadline:
        time.sleep(0.5)
    assert not any(app.sessions.iterdir())
    assert not list(app.root.rglob("mesh.glb")) and not list(app.root.rglob("holiday.png"))
    assert app.stop() == 0
    assert not list(app.tmp.glob("recon-app-*"))


def test_sigterm_stops_the_app_and_removes_the_users_files(browser, served, tmp_path):
    app = served()
    page = browser.new_page()
    page.goto(app.url)
    photo = tmp_path / "mine.png"
    Image.fromarray(example_scene(64, 48).image).save(photo)
    upload(page, photo)
    assert list(app.root.rglob("mine.png"))  # the upload is on the server
    assert app.stop(signal.SIGTERM) == 0
    assert not list(app.tmp.glob("recon-app-*"))


def test_a_photo_predicted_by_the_tiny_checkpoint(browser, served, tmp_path):
    from geowizard.testing import save_tiny_checkpoint

    checkpoint = save_tiny_checkpoint(tmp_path / "tiny")
    app = served(*tiny_predictor_options(checkpoint, steps=1, resolution=32))
    photo = tmp_path / "photo.jpg"
    Image.fromarray(example_scene(128, 96).image).save(photo)
    page = browser.new_page(viewport={"width": 1400, "height": 1100})
    page.goto(app.url)
    assert "GeoWizard" in page.locator("text=Predictor:").inner_text()
    upload(page, photo)
    page.click("#reconstruct")
    wait_for_run(page)
    assert "predicted by GeoWizard" in page.locator("#report").inner_text()
    assert mesh_pixels(rendered_mesh(page)).mean() > 0.01
    check_downloads(page, tmp_path)


def test_the_limits_of_a_shared_machine(browser, served, tmp_path):
    app = served("--max-upload-mb", "0.05", "--max-pixels", "10000", "--time-limit", "2")
    page = browser.new_page(viewport={"width": 1400, "height": 1100})
    page.goto(app.url)
    big = tmp_path / "big.png"
    Image.fromarray(np.random.default_rng(0).integers(0, 255, (200, 200, 3), dtype=np.uint8)).save(big)  # 120 kB
    page.set_input_files("#photo input[type=file]", str(big))
    page.wait_for_selector("text=/exceed|too large/i", timeout=30_000)
    many = tmp_path / "many.png"
    Image.fromarray(np.zeros((120, 120, 3), np.uint8)).save(many)  # 14400 pixels, a few hundred bytes
    upload(page, many)
    page.click("#reconstruct")
    page.wait_for_selector("#report >> text=/0.0144 megapixels, over the limit of 0.01/", timeout=60_000)
    page.click("#example")  # the full-size example takes longer than 2 s
    page.wait_for_selector("#report >> text=/2 s time limit/", timeout=60_000)
    text = page.inner_text("body")
    assert "Traceback" not in text and str(app.tmp) not in text


def choose(page, field: str, option: str) -> None:
    """Pick ``option`` in the page's radio group or dropdown ``field`` (an elem_id)."""
    radio = page.locator(f"#{field} label:has-text('{option}')")
    if radio.count():
        radio.first.click()
        return
    page.locator(f"#{field} input").click()
    page.get_by_role("option", name=option, exact=True).click()


def type_into(page, field: str, text: str) -> None:
    page.locator(f"#{field} :is(input, textarea)").first.fill(text)


def listed(field: str, path) -> str:
    """The selector of ``path`` listed by the file input ``field`` (its cell; the text splits stem and suffix
    into two elements where the column is narrow)."""
    return f'#{field} td.filename[aria-label="{path.name}"]'


def give_file(page, field: str, path, attempts: int = 3) -> None:
    """Give the file input ``field`` a file and wait until the page lists it; on Gradio's upload race (see
    :func:`upload`) the page keeps its empty input, and the file is given again."""
    from playwright.sync_api import TimeoutError as PlaywrightTimeout

    for attempt in range(attempts):
        page.set_input_files(f"#{field} input[type=file]", str(path))
        try:
            page.wait_for_selector(listed(field, path), timeout=60_000)
            return
        except PlaywrightTimeout:
            if attempt == attempts - 1:
                page.screenshot(path=path.parent / f"upload-{field}.png", full_page=True)
                raise


def test_a_user_opens_every_panel_uploads_cues_and_changes_each_option(browser, served, tmp_path):
    """The whole form, as a user fills it: the mesh is the one recon-mesh makes of the same files and options."""
    from recon.cli.recon_mesh import main
    from recon.io.maps import write_depth

    scene = example_scene(128, 96)
    Image.fromarray(scene.image).save(tmp_path / "photo.png")
    write_depth(tmp_path / "depth.png", scene.depth_affine + 1.0, scale=1000.0)  # 16-bit PNG, 1000 per unit
    np.save(tmp_path / "normal.npy", scene.normals_cv)
    app = served()
    page = browser.new_page(viewport={"width": 1400, "height": 1400})
    page.goto(app.url)
    page.wait_for_selector("#example")
    upload(page, tmp_path / "photo.png")  # first: its retry reloads the page, which closes the panels
    for panel in ("cues-panel", "camera-panel", "gauge-panel", "reconstruction-panel", "mesh-panel"):
        page.locator(f"#{panel} > button").first.click()
    give_file(page, "depth", tmp_path / "depth.png")
    give_file(page, "normal", tmp_path / "normal.npy")
    type_into(page, "depth-scale", "1000")
    choose(page, "normal-convention", "opencv")
    choose(page, "domain", "object")
    choose(page, "camera", "horizontal field of view (degrees)")
    type_into(page, "camera-value", "60")
    type_into(page, "median-depth", "2.5")
    choose(page, "fusion", "prior")
    type_into(page, "prior-weight", "0.02")
    type_into(page, "k", "3")
    type_into(page, "bini-max-iter", "100")
    choose(page, "undetermined-focal", "estimate")
    page.locator("#keep-background input[type=checkbox]").check()
    page.locator("#decimate input[type=number]").fill("0.5")
    page.locator("#decimate input[type=number]").press("Tab")
    page.click("#reconstruct")
    wait_for_run(page)
    page.screenshot(path=tmp_path / "form.png", full_page=True)
    files = check_downloads(page, tmp_path)

    cues = ["--depth", str(tmp_path / "depth.png"), "--depth-scale", "1000", "--normal", str(tmp_path / "normal.npy")]
    options = ["--normal-convention", "opencv", "--domain", "object", "--fov", "60", "--median-depth", "2.5"]
    options += ["--fusion", "prior", "--prior-weight", "0.02", "-k", "3", "--decimate", "0.5", "--quiet"]
    options += ["--bini-max-iter", "100", "--undetermined-focal", "estimate", "--keep-background"]
    assert main([str(tmp_path / "photo.png"), str(tmp_path / "cli.glb"), *cues, *options]) == 0
    on_page = trimesh.load(io.BytesIO(files["mesh.glb"]), file_type="glb", force="mesh", process=False)
    from_cli = trimesh.load(tmp_path / "cli.glb", force="mesh", process=False)
    assert np.array_equal(on_page.faces, from_cli.faces)
    np.testing.assert_allclose(on_page.vertices, from_cli.vertices, rtol=0, atol=1e-6)
    assert "fx = 110.9 px" in page.locator("#report").inner_text()  # 60 degrees over 128 pixels

    # Two ways to give the scale at once: refused, in the page's words.
    choose(page, "depth-kind", "metric")
    type_into(page, "anchor", "48 64 2.0")
    page.click("#reconstruct")
    page.wait_for_selector("#report >> text=/not allowed with/", timeout=60_000)
    refused = page.locator("#report").inner_text()
    assert "'Median depth, metres'" in refused and "'Known depth'" in refused and "--" not in refused, refused

    # The anchor alone, and the watertight surface: a Poisson mesh, as recon-mesh makes it.
    type_into(page, "median-depth", "")
    page.locator("#watertight input[type=checkbox]").check()
    page.click("#reconstruct")
    page.wait_for_selector("#report >> text=/Poisson|vertices/", timeout=240_000)
    wait_for_run(page)
    files = check_downloads(page, tmp_path)
    options = [o for o in options if o not in ("--median-depth", "2.5")]
    watertight = [*cues, *options, "--depth-kind", "metric", "--anchor", "48", "64", "2.0", "--watertight"]
    assert main([str(tmp_path / "photo.png"), str(tmp_path / "cli_watertight.glb"), *watertight]) == 0
    on_page = trimesh.load(io.BytesIO(files["mesh.glb"]), file_type="glb", force="mesh", process=False)
    from_cli = trimesh.load(tmp_path / "cli_watertight.glb", force="mesh", process=False)
    np.testing.assert_allclose(on_page.bounds, from_cli.bounds, rtol=0, atol=0.01 * np.ptp(from_cli.bounds))
    text = page.inner_text("body")
    assert "Traceback" not in text and str(app.tmp) not in text
