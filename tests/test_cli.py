"""The command line end to end, in a subprocess as a user runs it (the error paths in this
process through ``main``, one of them in a subprocess too)."""

import json
import time

import numpy as np

import anticipax as ax

from conftest import run_cli as run, shared_path


def test_demo_and_respond_end_to_end(demo_run):
    """``anticipax demo`` responds to three threats and writes BVH, archive, metrics and pictures
    for each; ``anticipax respond`` does one from a JSON file and one from the shorthand flags (the
    compiled response comes from the demo's persistent cache), that one with ``--simulate``: its
    simulated BVH is the kinematic response up to the simulation's start, and the ball is pushed
    back."""
    tmp_path, r = demo_run
    assert r.returncode == 0, r.stderr
    assert "humanoid3d" in r.stdout and "ball at the head, front-left" in r.stdout and "min margin cm" in r.stdout
    rows = [ln for ln in r.stdout.splitlines() if ln.startswith(("ball", "large", "fast"))]
    assert len(rows) == 3 and all(" yes " in ln for ln in rows)
    c, m = ax.load_default()
    for k in range(3):
        c2, m2 = ax.load_bvh(tmp_path / "demo" / f"response_{k}.bvh")
        resp = ax.load_response(tmp_path / "demo" / f"response_{k}.npz")
        perm = [c2.joint_names.index(n) for n in c.joint_names]
        np.testing.assert_allclose(np.asarray(ax.fk(c2, m2))[:, perm], np.asarray(ax.fk(c, resp.motion)), atol=2e-5)
        doc = json.loads((tmp_path / "demo" / f"response_{k}_metrics.json").read_text())
        assert doc["hit"] and doc["metrics"]["min_margin_m"] >= 0 and doc["metrics"]["foot_skate_cm"] < 1.0
        for kind in ("filmstrip", "balance", "offsets"):
            png = tmp_path / "demo" / f"response_{k}_{kind}.png"
            assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000, png
    assert "view.html" in r.stdout and (tmp_path / "demo" / "view.html").stat().st_size > 10_000
    spec = {"direction": "front-left", "target": "head", "speed": 8, "size": 0.11, "mass": 0.45, "flight": 0.5}
    (tmp_path / "threat.json").write_text(json.dumps(spec))
    r = run("respond", "--threat", str(tmp_path / "threat.json"), "--out", str(tmp_path / "a"), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    r = run("respond", "--direction", "front-left", "--target", "head", "--speed", "8", "--size", "0.11",
            "--object-mass", "0.45", "--flight", "0.5", "--simulate", "--library", "run,getup_faceup",
            "--out", str(tmp_path / "b"), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    impact = json.loads((tmp_path / "b" / "response_impact.json").read_text())
    assert impact["hit"] and impact["start_s"] < impact["hit_time_s"] < impact["search_s"] < impact["reentry_s"]
    c2, sim = ax.load_bvh(tmp_path / "b" / "response_simulated.bvh")
    c3, kin = ax.load_bvh(tmp_path / "b" / "response.bvh")
    # the library: the clip, the run and the get-up
    assert {impact["tracked_clip"], impact["library_clip"]} <= {"clip", "run", "getup_faceup"}
    assert impact["penetration_m"] >= 0.0 and impact["foot_skate_cm"] >= 0.0 and impact["steps"] >= 0
    assert impact["fell"] is False  # a 0.45 kg ball at 8 m/s leaves the walker standing
    assert sim.num_frames == kin.num_frames
    start = int(round(impact["start_s"] / sim.frame_time_s))
    np.testing.assert_allclose(np.asarray(ax.fk(c2, sim))[:start], np.asarray(ax.fk(c3, kin))[:start], atol=1e-5)
    assert not np.allclose(np.asarray(ax.fk(c2, sim))[start + 5], np.asarray(ax.fk(c3, kin))[start + 5], atol=1e-3)
    a = ax.load_response(tmp_path / "a" / "response.npz")
    b = ax.load_response(tmp_path / "b" / "response.npz")
    d0 = ax.load_response(tmp_path / "demo" / "response_0.npz")
    np.testing.assert_array_equal(np.asarray(a.motion.rotations), np.asarray(b.motion.rotations))
    np.testing.assert_allclose(np.asarray(a.motion.rotations), np.asarray(d0.motion.rotations), atol=1e-6)


def test_an_error_in_a_real_process_is_one_line_and_exit_2(tmp_path):
    r = run("respond", "--threat", str(tmp_path / "missing.json"), "--out", str(tmp_path / "o"), cwd=tmp_path)
    assert r.returncode == 2 and "Traceback" not in r.stderr and "missing.json: no such file" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_respond_errors_are_one_line(tmp_path, cli):
    (tmp_path / "bad.json").write_text("{\"direction\": \"front\",\n \"speed\": }")
    (tmp_path / "key.json").write_text(json.dumps({"direction": "front", "colour": "red"}))
    (tmp_path / "neg.json").write_text(json.dumps({"position": [2, 1, 0], "velocity": [-5, 0, 0], "radius": -1,
                                                    "mass": 1, "appear_time": 0.3}))
    for args, words in (
        (("respond", "--threat", str(tmp_path / "missing.json")), "missing.json: no such file"),
        (("respond", "--threat", str(tmp_path / "bad.json")), "bad.json: not valid JSON: line 2"),
        (("respond", "--threat", str(tmp_path / "key.json")), "unknown key 'colour'"),
        (("respond", "--threat", str(tmp_path / "neg.json")), "radius must be a finite number of metres > 0"),
        (("respond", "--speed", "-3"), "threat speed out of range"),
        (("respond", "--direction", "up"), "threat direction must be one of"),
        (("respond", "--appear=-1"), "appear_time -1.0 s is outside the clip"),
        (("respond", "--threat", str(tmp_path / "key.json"), "--speed", "3"), "not both"),
        (("respond", "--motion", str(tmp_path / "none.bvh")), "none.bvh: no such file"),
        (("respond", "--library", "run"), "--library: the clips to return to after the impact need --simulate"),
        (("respond", "--simulate", "--library", "run,stumble"), "--library: no humanoid3d clip named 'stumble'"),
        (("respond", "--simulate", "--library", str(tmp_path / "none.bvh")), "none.bvh: no such file"),
        (("respond", "--simulate", "--library", str(shared_path("cmu-iclone", "002_01.bvh"))),
         "its skeleton (101 joints) is not the clip's (15 joints)"),
    ):
        rc, out, err = cli(*args, "--out", tmp_path / "o")
        assert rc == 2, (args, out, err)
        assert "Traceback" not in err and words in err, (args, err)
        assert len(err.strip().splitlines()) == 1


def test_info_on_a_cmu_file(tmp_path):
    r = run("info", str(shared_path("cmu-iclone", "007_01.bvh")), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "101 joints" in r.stdout and "character-creator" in r.stdout and "157 frames" in r.stdout


def test_errors_are_one_line_and_exit_2(tmp_path, cli):
    bad = tmp_path / "bad.bvh"
    bad.write_text("HIERARCHY\nROOT a\n{\nOFFSET 0 0\n")
    for args, words in (
        (("info", str(tmp_path / "missing.bvh")), "no such file"),
        (("info", str(bad)), "line 4"),
        (("demo", "--clip", "moonwalk", "--out", str(tmp_path)), "no humanoid3d clip named 'moonwalk'"),
        (("info", str(bad), "--rig", str(tmp_path / "nope.json")), "nope.json"),
    ):
        rc, out, err = cli(*args)
        assert rc == 2, (args, out, err)
        assert "Traceback" not in err and words in err, err
        assert len(err.strip().splitlines()) == 1


def test_outputs_are_checked_before_the_work(tmp_path):
    """An --out that is a file, or cannot be created, stops the command at once (no computing)."""
    (tmp_path / "afile").write_text("x")
    for args, words in ((("respond", "--out", tmp_path / "afile"), "exists and is not a folder"),
                        (("demo", "--out", tmp_path / "afile" / "sub"), "cannot create the folder"),
                        (("generate", "--n", "4", "--out", tmp_path / "afile"), "exists and is not a folder"),
                        (("view", str(tmp_path / "afile"), "--html", tmp_path), "is a folder")):
        t0 = time.perf_counter()
        r = run(*args, cwd=tmp_path)
        assert r.returncode == 2 and words in r.stderr and "Traceback" not in r.stderr, (args, r.stderr)
        assert time.perf_counter() - t0 < 60  # the import, not a compile


def test_generate_without_a_config_uses_the_embedded_default(tmp_path):
    r = run("generate", "--n", "16", "--seed", "5", "--out", tmp_path / "d", "--quiet", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "no --config: using the embedded default" in r.stderr
    ds = ax.load_dataset(tmp_path / "d", verify=True)
    assert len(ds) == 16 and ds.header["sampler"]["seed"] == 5 and abs(ds.header["clip"]["fps"] - 30.0) < 0.01


def test_respond_options_reach_the_response(tmp_path):
    """``respond --direction 60 --elevation 20 --thrown --no-startle --params FILE``: the archive's
    threat is the API's ``aimed_threat`` with those options (on the clip stored with it), its
    parameters are the file's, the hold the file's hold, and the startle is left out."""
    params = ax.RuleParams(hold_s=0.35, lean_gain=0.6)
    ax.save_params(tmp_path / "p.json", params)
    r = run("respond", "--direction", "60", "--target", "head", "--elevation", "20", "--thrown", "--no-startle",
            "--params", tmp_path / "p.json", "--out", tmp_path / "o", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    resp, character, clip = ax.load_response(tmp_path / "o" / "response.npz", with_context=True)
    want = ax.aimed_threat(character, clip, 60.0, "head", elevation_deg=20.0, thrown=True)
    for name in ("position_m", "velocity_mps", "radius_m", "mass_kg", "appear_time_s", "gravity"):
        np.testing.assert_allclose(np.asarray(getattr(resp.threat, name), np.float64),
                                   np.asarray(getattr(want, name), np.float64), rtol=0, atol=1e-5, err_msg=name)
    # thrown: it leaves upward of the straight path through the same points by g t / 2, and it
    # comes from above (20 degrees)
    straight = ax.aimed_threat(character, clip, 60.0, "head", elevation_deg=20.0)
    lift = float(resp.threat.velocity_mps[1]) - float(straight.velocity_mps[1])
    assert float(resp.threat.gravity) == 1.0 and abs(lift - 0.5 * 9.81 * 0.5) < 1e-4, lift
    assert float(straight.velocity_mps[1]) < -0.3 * float(np.linalg.norm(np.asarray(straight.velocity_mps)))
    for name in ("hold_s", "lean_gain"):
        assert abs(float(getattr(resp.params, name)) - float(getattr(params, name))) < 1e-6, name
    tl = resp.timeline
    assert bool(tl.active) and not bool(tl.startle_on) and float(resp.metrics.startle_latency_s) == 0.0
    held = float(tl.release_s) - max(float(tl.contact_s), float(tl.sustain_s))
    assert abs(held - 0.35) < 1e-5, held
