"""The command line end to end, in a subprocess as a user runs it, including its error paths."""

import os
import subprocess
import sys

import numpy as np

import anticipax as ax

from conftest import shared_path


def run(*args, cwd=None):
    env = dict(os.environ, ANTICIPAX_CACHE=os.path.join(str(cwd), ".cache"))
    return subprocess.run([sys.executable, "-m", "anticipax.cli", *args], capture_output=True, text=True, cwd=cwd, env=env, timeout=300)


def test_demo_writes_the_clip_back_as_bvh(tmp_path):
    r = run("demo", "--out", str(tmp_path / "out"), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "humanoid3d" in r.stdout and "15 joints" in r.stdout and "balance margin" in r.stdout
    out = tmp_path / "out" / "humanoid3d_walk.bvh"
    c2, m2 = ax.load_bvh(out)
    c, m = ax.load_default()
    assert m2.num_frames == m.num_frames
    perm = [c2.joint_names.index(n) for n in c.joint_names]
    np.testing.assert_allclose(np.asarray(ax.fk(c2, m2))[:, perm], np.asarray(ax.fk(c, m)), atol=2e-6)


def test_info_on_a_cmu_file(tmp_path):
    r = run("info", str(shared_path("cmu-iclone", "007_01.bvh")), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "101 joints" in r.stdout and "character-creator" in r.stdout and "157 frames" in r.stdout


def test_errors_are_one_line_and_exit_2(tmp_path):
    bad = tmp_path / "bad.bvh"
    bad.write_text("HIERARCHY\nROOT a\n{\nOFFSET 0 0\n")
    for args, words in (
        (("info", str(tmp_path / "missing.bvh")), "no such file"),
        (("info", str(bad)), "line 4"),
        (("demo", "--clip", "moonwalk", "--out", str(tmp_path)), "no humanoid3d clip named 'moonwalk'"),
        (("info", str(bad), "--rig", str(tmp_path / "nope.json")), "nope.json"),
    ):
        r = run(*args, cwd=tmp_path)
        assert r.returncode == 2, (args, r.stdout, r.stderr)
        assert "Traceback" not in r.stderr and words in r.stderr, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1
