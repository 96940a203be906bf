"""The viewer page in headless Chromium (Playwright driving Debian's chromium), for the tests that
look at it: console messages, the requests it makes, and its canvases as pixels."""

import contextlib
import io
import os
import shutil

import matplotlib.image
import numpy as np
import pytest

#: Chromium's own connections are refused on a closed network: these turn them off. WebGL comes
#: from SwiftShader, Chromium's software renderer, on a machine without a GPU.
FLAGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
         "--disable-sync", "--no-first-run", "--disable-quic", "--enable-unsafe-swiftshader"]
#: What software WebGL says of itself whenever the compositor reads a frame back (a performance
#: note of the driver, not of the page): left out of the console messages the tests check.
DRIVER_NOTE = "GL Driver Message (OpenGL, Performance"


def chromium() -> str:
    """Debian's chromium; a skip without it, unless ``ANTICIPAX_REQUIRE_BROWSER=1`` (CI)."""
    path = shutil.which("chromium") or shutil.which("chromium-browser")
    if path is None:
        if os.environ.get("ANTICIPAX_REQUIRE_BROWSER") == "1":
            pytest.fail("ANTICIPAX_REQUIRE_BROWSER=1 but no chromium on PATH (.ci/run installs Debian's chromium)")
        pytest.skip("needs Chromium for the browser test (Debian: apt-get install chromium; .ci/run installs it)")
    return path


@contextlib.contextmanager
def browser_page(width=1280, height=900):
    """A page with the network off: ``(page, errors, requests)``; ``errors`` collects console
    errors and warnings (less the driver's notes) and page errors, ``requests`` every URL asked for."""
    from playwright.sync_api import sync_playwright

    exe = chromium()
    errors, requests = [], []
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=exe, args=FLAGS, headless=True)
        try:
            context = browser.new_context(viewport={"width": width, "height": height}, offline=True)
            page = context.new_page()
            page.on("console", lambda m: errors.append(m.text)
                    if m.type in ("error", "warning") and DRIVER_NOTE not in m.text else None)
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.on("request", lambda r: requests.append(r.url))
            yield page, errors, requests
        finally:
            browser.close()


def open_viewer(page, path):
    """Open a viewer page and wait for it to be drawn."""
    page.goto(path.as_uri())
    page.wait_for_function("window.anticipaxViewer && window.anticipaxViewer.ready")


def pixels(png) -> np.ndarray:
    """A PNG (bytes or a path) as ``(H, W, 3)`` integers 0-255."""
    img = matplotlib.image.imread(io.BytesIO(png) if isinstance(png, bytes) else png)[..., :3]
    return np.round(np.asarray(img, float) * 255).astype(int)


def panel(page, i=0) -> np.ndarray:
    """Panel ``i``'s canvas as pixels."""
    return pixels(page.locator("#panels canvas").nth(i).screenshot())
