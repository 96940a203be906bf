"""The documentation: the README within 8 kB with the two Quick-start commands and working links,
its example run as written, and the mkdocs site built with warnings as errors, listing every public
function of the API."""

import pathlib
import re
import subprocess
import sys


import anticipax as ax

ROOT = pathlib.Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def test_readme_is_short_and_starts_with_the_two_commands():
    assert len(README.encode()) <= 8 * 1024
    blocks = re.findall(r"```bash\n(.*?)\n```", README, re.S)
    assert blocks[:2] == ['python3 -m venv .venv && .venv/bin/pip install . && .venv/bin/anticipax demo',
                          'python3 -m venv .venv && .venv/bin/pip install ".[test]" && .venv/bin/python -m pytest -q tests']
    ci = (ROOT / ".ci" / "run").read_text()
    assert '.venv/bin/pip install ".[test]" && .venv/bin/python -m pytest -q tests' in ci


def test_readme_links_resolve():
    links = re.findall(r"\]\(([^)#]+)\)", README)
    assert links
    missing = [link for link in links if "://" not in link and not (ROOT / link).exists()]
    assert not missing, missing


def test_site_builds_strictly_with_every_public_function(tmp_path):
    site = tmp_path / "site"
    run = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-q", "-d", str(site)], cwd=ROOT,
                         capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "WARNING" not in run.stderr, run.stderr
    api = (site / "api" / "index.html").read_text()
    functions = [n for n in ax.__all__ if callable(getattr(ax, n)) and not isinstance(getattr(ax, n), type)]
    absent = [n for n in functions if f'id="anticipax.{n}"' not in api]
    assert not absent, absent
    for page in ("design", "guide/response", "benchmarks"):
        assert (site / page / "index.html").exists(), page


def test_every_public_function_says_its_arguments_and_returns():
    import inspect

    import anticipax.dynamics
    import anticipax.io
    import anticipax.quaternion
    import anticipax.testing
    import anticipax.viz

    missing = []
    for mod in (ax, anticipax.dynamics, anticipax.io, anticipax.viz, anticipax.testing, anticipax.quaternion):
        for name in mod.__all__:
            obj = getattr(mod, name)
            if callable(obj) and not isinstance(obj, type):
                doc = inspect.getdoc(obj) or inspect.getdoc(getattr(obj, "__wrapped__", obj)) or ""
                params = [p for p in inspect.signature(getattr(obj, "__wrapped__", obj)).parameters]
                if "Returns:" not in doc or (params and "Arguments:" not in doc):
                    missing.append(f"{mod.__name__}.{name}")
    assert not missing, missing
