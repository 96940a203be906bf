"""Test configuration: float64 everywhere, strict dtype and rank promotion (as optimistix does),
and the real data in ../shared/data (skipped, with the reason, in a clone that lacks it)."""

import atexit
import os
import pathlib
import shutil
import subprocess
import sys
import tempfile

# two host devices, so the dataset tests can compare one device with two (XLA reads this once, at
# the first use of a device; it leaves the cache keys and everything run on the default device alone)
if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2").strip()

import jax  # noqa: E402

from anticipax._src.xla import quick_compile  # noqa: E402

# LLVM's optimisation off, as the command line's demo does: the suite compiles far more than it
# runs (a response compiles in about half the time, and runs 2-3x slower). The HLO programs are the
# same: a response agrees with the default's to 1e-9 rad (test_compile), and the tuning program
# keeps the default (xla.TUNING: it runs once per step)
quick_compile()

# a persistent compilation cache for the session, shared with the processes it starts (the
# notebooks' kernels read it from the environment): a program compiled by one test is not compiled
# again by a notebook that runs it with the same shapes; removed at exit. Under pytest-xdist the
# workers inherit the controller's folder, so one worker's programs are the other's cache hits.
_CACHE = os.environ.get("ANTICIPAX_TEST_JAX_CACHE", "")
if not _CACHE or not os.path.isdir(_CACHE):
    _CACHE = tempfile.mkdtemp(prefix="anticipax-test-jax-cache-")
    os.environ["ANTICIPAX_TEST_JAX_CACHE"] = _CACHE
    atexit.register(shutil.rmtree, _CACHE, ignore_errors=True)
os.environ["JAX_COMPILATION_CACHE_DIR"] = _CACHE
os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "1"
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_numpy_dtype_promotion", "strict")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
SHARED = pathlib.Path(os.environ.get("ANTICIPAX_SHARED_DATA", ROOT.parent / "shared" / "data"))
CMU_FILES = ("002_01.bvh", "002_04.bvh", "007_01.bvh")
CMU_FRAMES = {"002_01.bvh": 171, "002_04.bvh": 241, "007_01.bvh": 157}


def shared_path(*parts) -> pathlib.Path:
    p = SHARED.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"needs the project's reference data at {SHARED} (not part of a user's clone; CI always has it)")
    return p


@pytest.fixture(scope="session")
def default_character():
    import anticipax as ax

    return ax.load_default()


@pytest.fixture(scope="session", params=CMU_FILES)
def cmu(request):
    import anticipax as ax

    path = shared_path("cmu-iclone", request.param)
    character, motion = ax.load_bvh(path)
    return request.param, path, character, motion


@pytest.fixture(scope="session")
def cmu_walk():
    import anticipax as ax

    return ax.load_bvh(shared_path("cmu-iclone", "002_01.bvh"))


@pytest.fixture
def rng():
    return np.random.default_rng(0)


def run_cli(*args, cwd, cache=None):
    """``anticipax ARGS`` in a subprocess, as a user runs it (persistent cache in ``cache``, by
    default the session's: a program one command compiled, another finds there)."""
    env = dict(os.environ, ANTICIPAX_CACHE=str(cache or _CACHE))
    return subprocess.run([sys.executable, "-m", "anticipax", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, env=env, timeout=600)


@pytest.fixture(scope="session")
def demo_run(tmp_path_factory):
    """``anticipax demo`` once per session: ``(folder it ran in, CompletedProcess)``; its output
    is in ``folder/demo``, its compiled programs in the session's cache (later runs reuse them)."""
    root = tmp_path_factory.mktemp("demo-run")
    return root, run_cli("demo", "--out", root / "demo", cwd=root)


@pytest.fixture
def cli(monkeypatch, capsys):
    """``anticipax ARGS`` in this process (no subprocess start-up, no persistent cache):
    returns ``(exit status, stdout, stderr)``."""
    from anticipax._src.cli import main

    monkeypatch.setenv("ANTICIPAX_CACHE", "off")

    def run(*args):
        capsys.readouterr()
        rc = main([str(a) for a in args])
        out = capsys.readouterr()
        return rc, out.out, out.err

    return run


# -- running in parallel (pytest-xdist, ``-n auto --dist loadgroup`` in pyproject.toml) --------------
#: Modules that run on one worker, in this order: the tuning notebook reuses the tuning program
#: test_objectives compiled (the session's persistent cache), and the viewer tests reuse the
#: session's ``anticipax demo`` run (a session fixture is made once per worker).
_GROUPS = {"test_objectives": "tuning", "test_cli": "demo", "test_viz": "demo"}
#: Single tests in another module's group: the tuning notebook after test_objectives (the other
#: notebooks share nothing with it and run in a group of their own, on whichever worker is free)
_TEST_GROUPS = {"test_the_notebook_runs_and_ends_with_its_figures[tuning]": "tuning"}


def pytest_xdist_auto_num_workers(config):
    """``-n auto``: one worker per core, at most four (each worker compiles its own programs and
    holds them in memory; more than four gain little on this suite)."""
    return max(1, min(os.cpu_count() or 1, 4))


#: The longest groups first (minutes on two cores), so that no worker starts one near the end.
_FIRST = ("tuning", "demo", "test_dataset", "test_walkthrough_notebooks", "test_balance", "test_rules")


def pytest_collection_modifyitems(config, items):
    def group(item):
        if item.name in _TEST_GROUPS:
            return _TEST_GROUPS[item.name]
        module = item.module.__name__.rsplit(".", 1)[-1] if item.module is not None else item.nodeid
        return _GROUPS.get(module, module)

    rank = lambda item: _FIRST.index(group(item)) if group(item) in _FIRST else len(_FIRST)
    items.sort(key=rank)  # stable: each module's own order is kept
    for item in items:
        item.add_marker(pytest.mark.xdist_group(group(item)))
