"""A one-view GLB seen from behind in a browser: its back renders (``doubleSided``), as it does from the front.

three.js (npm, installed into ``.node/`` by ``make install``) renders the GLB
in headless Chromium from the input camera and from the mirror position behind
the surface; the same file with ``doubleSided`` switched off is the control, whose
back faces are culled. Skips, saying why, without Chromium, Playwright or three.js.
"""

from __future__ import annotations

import functools
import http.server
import io
import shutil
import threading
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from recon.cli.recon_mesh import main
from tests.recon.test_cli_edges import args, files, scene  # noqa: F401  (a 96x72 object scene and its cues)

ROOT = Path(__file__).resolve().parents[2]
THREE = ROOT / ".node" / "node_modules" / "three"

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def browser():
    playwright_api = pytest.importorskip("playwright.sync_api", reason="needs Playwright (pip install playwright)")
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        pytest.skip("needs Chromium (Debian: apt-get install chromium)")
    if not THREE.is_dir():
        pytest.skip(f"needs three.js in {THREE} (make install does it when npm is present)")
    with playwright_api.sync_playwright() as playwright:
        launched = playwright.chromium.launch(
            executable_path=chromium, headless=True, args=["--enable-unsafe-swiftshader", "--use-angle=swiftshader"]
        )
        yield launched
        launched.close()


@pytest.fixture
def site(tmp_path):
    """A loopback HTTP server of a folder holding the viewer page and three.js (ES modules need http://)."""
    (tmp_path / "three").symlink_to(THREE, target_is_directory=True)
    shutil.copy(ROOT / "tests" / "tools" / "glb_view.html", tmp_path / "view.html")
    handler = functools.partial(QuietHandler, directory=str(tmp_path))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield tmp_path, f"http://127.0.0.1:{server.server_address[1]}"
    server.shutdown()
    thread.join()


class QuietHandler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *_) -> None:
        pass


def covered_fraction(browser, url: str) -> float:
    """The fraction of the 256² canvas that is not the white background."""
    page = browser.new_page()
    try:
        page.goto(url)
        page.wait_for_function("document.title !== ''", timeout=60_000)
        assert page.title() == "rendered", page.title()
        pixels = np.asarray(Image.open(io.BytesIO(page.locator("canvas").screenshot())).convert("RGB"))
    finally:
        page.close()
    return float(np.mean(pixels.min(axis=2) < 240))


def single_sided_copy(glb: Path, out: Path) -> None:
    from pygltflib import GLTF2

    gltf = GLTF2().load(str(glb))
    assert gltf.materials and all(material.doubleSided for material in gltf.materials)
    for material in gltf.materials:
        material.doubleSided = False
    gltf.save(str(out))


def test_the_back_of_a_one_view_mesh_renders(browser, site, files):  # noqa: F811
    folder, base = site
    assert main(args(files, folder / "mesh.glb")) == 0
    single_sided_copy(folder / "mesh.glb", folder / "single.glb")
    front = covered_fraction(browser, f"{base}/view.html?glb=mesh.glb&view=front")
    back = covered_fraction(browser, f"{base}/view.html?glb=mesh.glb&view=back")
    culled = covered_fraction(browser, f"{base}/view.html?glb=single.glb&view=back")
    assert front > 0.05
    assert back > 0.5 * front, (front, back)
    assert culled < 0.2 * back, (back, culled)  # the control: without doubleSided the back vanishes
