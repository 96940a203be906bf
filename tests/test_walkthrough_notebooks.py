"""The notebooks in ``notebooks/`` run top to bottom in a fresh kernel (nbclient), on the small
sizes they are written with, and each ends with the figures it promises: PNG images in the last
code cell's output. (Named to run after the tuning tests: with the session's compilation cache,
the tuning notebook reuses the program they compiled.)"""

import base64
import os
import sys

import nbformat
import pytest
from nbclient import NotebookClient

from conftest import ROOT

NOTEBOOKS = ("quickstart", "datasets", "tuning", "dynamics")


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_the_notebook_runs_and_ends_with_its_figures(name, tmp_path, monkeypatch):
    # the kernel is this interpreter's (its environment's python first on the path)
    monkeypatch.setenv("PATH", os.path.dirname(sys.executable) + os.pathsep + os.environ.get("PATH", ""))
    monkeypatch.setenv("MPLBACKEND", "Agg")
    nb = nbformat.read(ROOT / "notebooks" / f"{name}.ipynb", as_version=4)
    client = NotebookClient(nb, timeout=1500, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}})
    client.execute()  # a failing cell raises, with its traceback
    code = [c for c in nb.cells if c.cell_type == "code"]
    errors = [o for c in code for o in c.outputs if o.output_type == "error"]
    assert not errors, errors
    images = [o for o in code[-1].outputs if o.output_type == "display_data" and "image/png" in o.data]
    assert images, f"{name}: the last cell shows no figure"
    for o in images:
        png = base64.b64decode(o.data["image/png"])
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000, (name, len(png))
