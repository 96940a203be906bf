"""Stills of the viewer: the page rendered to PNG by a headless Chromium (``anticipax view --png``).

Chromium is not a Python package: the one on the machine is used (``chromium``,
``chromium-browser``, ``google-chrome`` on ``PATH``, or the program ``ANTICIPAX_CHROMIUM`` names).
The page is opened as ``page.html#still``, which hides its controls, at a window sized for its
panels; WebGL may be the GPU's or Chromium's software renderer (SwiftShader), so a machine
without a GPU renders the same picture.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
from pathlib import Path

__all__ = ["find_chromium", "render_still", "still_size"]

_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
#: a closed network refuses Chromium's own connections; these turn them off (and the first-run UI)
_QUIET = ("--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run",
          "--disable-quic", "--disable-default-apps", "--hide-scrollbars", "--mute-audio")
_PNG = b"\x89PNG\r\n\x1a\n"


def find_chromium() -> str:
    """The Chromium to render with (see the module's note).

    Returns:
        The program's path.

    Raises:
        FileNotFoundError: none is installed (or ``ANTICIPAX_CHROMIUM`` names no program).
    """
    named = os.environ.get("ANTICIPAX_CHROMIUM")
    if named:
        path = shutil.which(named)
        if path is None:
            raise FileNotFoundError(f"ANTICIPAX_CHROMIUM={named!r}: no such program")
        return path
    for name in _NAMES:
        path = shutil.which(name)
        if path:
            return path
    raise FileNotFoundError("--png renders the page in a headless Chromium, and none is on PATH (Debian: apt-get "
                            "install chromium; or set ANTICIPAX_CHROMIUM to the program)")


def still_size(num_panels: int, width: int = 1280) -> tuple[int, int]:
    """The window for a still of ``num_panels`` side by side (at most three a row, as the page
    lays them out), the panels at 4:3 with room for the titles, timeline and legend.

    Arguments:
        num_panels: the panels shown.
        width: the window's width, pixels.

    Returns:
        ``(width, height)`` in pixels.
    """
    cols = max(1, min(int(num_panels), 3 if width > 900 else 1))
    rows = -(-max(1, int(num_panels)) // cols)
    panel = round(0.75 * (width // cols - 12))
    return int(width), int(rows * (panel + 90) + 60 + 16 * max(1, min(num_panels, 3)) + 70)


def render_still(html_path, png_path, size: tuple[int, int], timeout_s: float = 120.0) -> str:
    """Render the viewer page ``html_path`` (as written by :func:`~anticipax.viz.write_viewer`,
    whose ``start_s`` is the moment shown) to ``png_path``.

    Arguments:
        html_path: the page.
        png_path: the PNG to write (replaced atomically).
        size: the window, ``(width, height)`` pixels.
        timeout_s: how long Chromium may take.

    Returns:
        The PNG's path.
    """
    exe = find_chromium()
    url = Path(html_path).resolve().as_uri() + "#still"
    with tempfile.TemporaryDirectory(prefix="anticipax-still-") as tmp:
        shot = os.path.join(tmp, "still.png")
        args = [exe, "--headless", f"--user-data-dir={os.path.join(tmp, 'profile')}", *_QUIET,
                "--enable-unsafe-swiftshader", f"--window-size={size[0]},{size[1]}", "--virtual-time-budget=5000",
                f"--screenshot={shot}", url]
        if hasattr(os, "geteuid") and os.geteuid() == 0:
            args.insert(1, "--no-sandbox")  # Chromium's sandbox refuses to run as root
        try:
            r = subprocess.run(args, capture_output=True, text=True, timeout=timeout_s)
        except subprocess.TimeoutExpired:
            raise OSError(f"{exe}: no still after {timeout_s:.0f} s") from None
        ok = os.path.isfile(shot) and open(shot, "rb").read(8) == _PNG
        if not ok:
            tail = "; ".join(line for line in r.stderr.strip().splitlines()[-3:])
            raise OSError(f"{exe} wrote no picture of {html_path} (exit {r.returncode}): {tail}")
        tmp_out = f"{png_path}.tmp{os.getpid()}"
        shutil.copyfile(shot, tmp_out)
        os.replace(tmp_out, png_path)
    return os.fspath(png_path)
