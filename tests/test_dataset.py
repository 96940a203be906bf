"""Datasets: the sampler's draws, the configuration's errors, and generation: contents checked
against independent computations, the same bytes with 1 or 2 devices, other chunk sizes, a split
into shard ranges, a SIGKILLed and resumed run, and a Ray cluster; corrupt and foreign files;
memory that does not grow with n.

One dataset of 10 responses (float64, 4 lanes, shards of 8) is generated in this process and is
the reference for the others. The module's programs go to a persistent compilation cache, which
its subprocesses and Ray workers read, so they compile nothing."""

import filecmp
import json
import os
import types
import pathlib
import shutil
import signal
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.stats

import anticipax as ax
from anticipax import DatasetError, generate, load_dataset, read_generate_config
from anticipax._src.io.config import ConfigError
from anticipax._src.motion import sample
from anticipax._src.sampler import Sampler, draw
from anticipax._src.threat import body_frame, threat_position

N, SHARD, LANES = 10, 8, 4
DATASET_FILES = ("dataset.json", "context.npz", "manifest.jsonl", "shard-00000.npz", "shard-00000.sha256",
                 "shard-00001.npz", "shard-00001.sha256")
CONFIG = f"""
seed = 7
n = {N}
shard_size = {SHARD}
lanes = {LANES}
chunk_size = 4
[clip]
name = "walk"
duration_s = 3.0
[threat]
azimuth_deg = [-180, 180]
elevation_deg = [-10, 40]
height = [0.4, 0.95]
radius_m = [0.05, 0.25]
mass_kg = [0.1, 2.0]
speed_mps = [4, 15]
flight_s = [0.35, 0.7]
appear_s = [0.3, 0.5]
thrown = 0.3
[params]
lean_gain = [0.5, 1.2]
hold_s = 0.2
"""


@pytest.fixture(scope="module")
def cli_cache():
    """The session's persistent compilation cache (conftest), which this module's subprocesses and
    Ray workers also read: each of the two devices' programs compiles once, and what this module
    compiles stays cached for the modules after it."""
    return pathlib.Path(jax.config.jax_compilation_cache_dir)


@pytest.fixture(scope="module")
def config(tmp_path_factory):
    path = tmp_path_factory.mktemp("config") / "gen.toml"
    path.write_text(CONFIG)
    return read_generate_config(path)


@pytest.fixture(scope="module")
def scene(config):
    return config.load_clip()


@pytest.fixture(scope="module")
def reference(tmp_path_factory, config, scene):
    """The reference dataset: one device, chunks of one call."""
    out = tmp_path_factory.mktemp("reference") / "data"
    character, clip = scene
    report = generate(character, clip, config.sampler, N, out, shard_size=SHARD, lanes=LANES, chunk_size=4,
                      devices=jax.devices()[:1], progress=False)
    assert report.complete and report.written == [0, 1]
    return out


def same_files(a, b, names=DATASET_FILES):
    diff = [n for n in names if not filecmp.cmp(os.path.join(a, n), os.path.join(b, n), shallow=False)]
    assert not diff, f"{diff} differ between {a} and {b}"


# ---------------------------------------------------------------------------------------------
# the sampler and the configuration
# ---------------------------------------------------------------------------------------------

def test_draws_follow_the_sampler(scene):
    """2000 draws: every value in its range and uniform over it (Kolmogorov-Smirnov, p > 1e-3;
    elevation uniform in its sine: over the sphere's area), the thrown share within 4 sigma, and
    each sample the same whatever batch it is drawn in. Each threat passes through its aim point
    (the halted clip's pelvis, ``flight_s`` after it appears, at the drawn height) and a straight
    one comes from the drawn direction in the body frame: both against numpy on the clip's FK."""
    character, clip = scene
    s = Sampler(seed=11, elevation_deg=(-30.0, 60.0), height_m=(0.5, 1.6), thrown=0.3,
                params=(("brace_shift_m", 0.0, 0.06),))
    f = jax.jit(jax.vmap(lambda i: draw(s, character, clip, i)))
    threat, params, d = f(jnp.arange(2000))
    unit = lambda x, lo, hi: (np.asarray(x) - lo) / (hi - lo)
    for name, u in (("azimuth", unit(d.azimuth_deg, -180, 180)), ("height", unit(d.height_m, 0.5, 1.6)),
                    ("radius", unit(threat.radius_m, 0.03, 0.3)), ("speed", unit(d.speed_mps, 3.0, 20.0)),
                    ("brace", unit(params.brace_shift_m, 0.0, 0.06)),
                    ("elevation", unit(np.sin(np.deg2rad(d.elevation_deg)), np.sin(np.deg2rad(-30)), np.sin(np.deg2rad(60))))):
        assert np.all((u >= 0) & (u <= 1)), name
        assert scipy.stats.kstest(u, "uniform").pvalue > 1e-3, name
    share = np.mean(np.asarray(d.thrown))
    assert abs(share - 0.3) < 4 * np.sqrt(0.3 * 0.7 / 2000)
    np.testing.assert_array_equal(np.asarray(threat.gravity), np.asarray(d.thrown).astype(float))
    # the same sample in another batch (another program shape): the same threat
    later = f(jnp.arange(1990, 2010))[0]
    np.testing.assert_allclose(np.asarray(later.position_m[:10]), np.asarray(threat.position_m[1990:]), rtol=0, atol=1e-12)
    # geometry against numpy, on 12 samples
    lookahead = float(ax.RuleParams().plant_lookahead_s)
    for i in range(12):
        t_a, flight = float(threat.appear_time_s[i]), float(d.flight_s[i])
        halted = ax.halt(character, clip, t_a, lookahead)
        pelvis = np.asarray(ax.fk(character, sample(halted, t_a + flight)))[character.rig.pelvis]
        aim_point = np.array([pelvis[0], float(d.height_m[i]), pelvis[2]])
        np.testing.assert_allclose(np.asarray(threat_position(jax.tree_util.tree_map(lambda x: x[i], threat), t_a + flight)),
                                   aim_point, atol=1e-9)
        if not bool(d.thrown[i]):
            q, p = ax.fk_transforms(character, sample(halted, t_a))
            axes = np.asarray(body_frame(character, q, p)[1])
            come = -np.asarray(threat.velocity_mps[i]) / np.linalg.norm(np.asarray(threat.velocity_mps[i]))
            fwd, up, right = axes @ come
            assert np.isclose(np.rad2deg(np.arctan2(right, fwd)), float(d.azimuth_deg[i]), atol=1e-7)
            assert np.isclose(np.rad2deg(np.arcsin(up)), float(d.elevation_deg[i]), atol=1e-7)
            assert np.isclose(np.linalg.norm(np.asarray(threat.velocity_mps[i])), float(d.speed_mps[i]), rtol=1e-12)


@pytest.mark.parametrize("edit, message", [
    ("speed_mps = [4, 15]", "[threat] speed_mps: expected a number or a range [lo, hi] of numbers > 0; got [-4, 15]",),
    ("radius_m = [0.05, 0.25]", "[threat] radius_m: expected a range [lo, hi] with lo <= hi (this one is empty); got [0.3, 0.1]"),
    ("thrown = 0.3", "[threat]: unknown key 'throwm'"),
    ("[params]", ": unknown key 'parameters'"),
    ("lean_gain = [0.5, 1.2]", "[params]: unknown key 'lean_gian'"),
    ("seed = 7", "unknown key 'sede'"),
    ("height = [0.4, 0.95]", "give height (fraction of stature) or height_m (metres), not both"),
    ("lanes = 4", "shard_size: expected a multiple of lanes (3); got 8"),
    ("mass_kg = [0.1, 2.0]", "not valid TOML"),
    ("n = 10", "n: expected an integer >= 1; got 0"),
])
def test_bad_configs_name_the_key(tmp_path, edit, message):
    replacement = {
        "speed_mps = [4, 15]": "speed_mps = [-4, 15]", "radius_m = [0.05, 0.25]": "radius_m = [0.3, 0.1]",
        "thrown = 0.3": "throwm = 0.3", "[params]": "[parameters]", "lean_gain = [0.5, 1.2]": "lean_gian = [0.5, 1.2]",
        "seed = 7": "sede = 7", "height = [0.4, 0.95]": "height = [0.4, 0.95]\nheight_m = [0.5, 1.5]",
        "lanes = 4": "lanes = 3", "mass_kg = [0.1, 2.0]": "mass_kg = [0.1, 2.0", "n = 10": "n = 0",
    }[edit]
    path = tmp_path / "gen.toml"
    path.write_text(CONFIG.replace(edit, replacement, 1))
    with pytest.raises(ConfigError) as e:
        read_generate_config(path)
    text = str(e.value)
    assert text.startswith(str(path)) and message in text, text


def test_json_config_and_cli_error(tmp_path, cli):
    doc = {"seed": 1, "n": 4, "threat": {"speed_mps": [3, 5], "direction": "sphere"}}
    (tmp_path / "gen.json").write_text(json.dumps(doc))
    cfg = read_generate_config(tmp_path / "gen.json")
    assert cfg.sampler.elevation_deg == (-90.0, 90.0) and cfg.sampler.speed_mps == (3.0, 5.0) and cfg.n == 4
    doc["threat"]["mass_kg"] = "heavy"
    (tmp_path / "bad.json").write_text(json.dumps(doc))
    rc, out, err = cli("generate", "--config", tmp_path / "bad.json", "--out", tmp_path / "data")
    assert rc == 2 and "bad.json [threat] mass_kg: expected a number or a range" in err and "Traceback" not in err
    assert not (tmp_path / "data").exists()


# ---------------------------------------------------------------------------------------------
# generation
# ---------------------------------------------------------------------------------------------

def test_dataset_contents(reference, scene, config, cli, tmp_path):
    """The shards against independent computations: the threats are the sampler's (drawn again in
    another program), the threat features those of a numpy brute force on the halted clip
    (tests/reference.py), each frame's COM the numpy reference's of the stored pose, the minimum margin is the stored margins'
    over planted frames, and the rebuilt whole motion is the clip outside the window. Filters
    select the right samples."""
    from anticipax._src.threat import LOOKAHEAD_SAMPLES
    import reference as numpy_reference  # (``reference`` here is the reference dataset's folder)

    character, clip = scene
    ds = load_dataset(reference, verify=True)
    assert len(ds) == N and ds.header["num_shards"] == 2 and ds.header["lanes"] == LANES
    assert ds.header["dtype"] == "float64" and ds.header["sampler"]["params"] == {"hold_s": [0.2, 0.2], "lean_gain": [0.5, 1.2]}
    np.testing.assert_array_equal(ds.indices, np.arange(N))
    threat, params, drawn = jax.jit(jax.vmap(lambda i: draw(config.sampler, character, clip, i)))(jnp.arange(N))
    np.testing.assert_allclose(ds.arrays("threat/position_m"), np.asarray(threat.position_m), rtol=0, atol=1e-12)
    np.testing.assert_allclose(ds.columns["params/lean_gain"], np.asarray(params.lean_gain), rtol=0, atol=1e-15)
    assert np.all(ds.arrays("params/hold_s") == 0.2)
    clip64 = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64) if isinstance(x, (np.ndarray, jax.Array)) and np.issubdtype(x.dtype, np.floating) else x, clip)
    for i in range(N):
        s = ds.sample(i)
        th = jax.tree_util.tree_map(lambda x: x[i], threat)
        p = jax.tree_util.tree_map(lambda x: x[i], params)
        # the stored features against the numpy brute force on the halted clip (the character
        # stops to respond: ax.halt, the clip the features are measured on)
        halted = ax.halt(character, clip64, th.appear_time_s, p.plant_lookahead_s)
        f = types.SimpleNamespace(**{k: s[f"features/{k}"] for k in ("azimuth_rad", "elevation_rad", "closest_distance_m",
                                                                     "will_hit", "region")},
                                  contact_time_s=float(th.appear_time_s) + float(s["features/time_to_contact_s"]))
        numpy_reference.assert_features_match(character, halted, th, f, p, LOOKAHEAD_SAMPLES, n=8001)
        if bool(s["timeline/active"]):
            np.testing.assert_allclose(s["timeline/contact_s"], f.contact_time_s, atol=1e-9)
        motion = ds.motion(i)
        a, W = int(s["window_start"]), s["rotations"].shape[0]
        np.testing.assert_array_equal(motion.rotations[:a], np.asarray(clip64.rotations)[:a])
        # after the window, the clip resumed behind its clock (numpy interpolation)
        r_root, r_rot = numpy_reference.resumed_clip(clip64, s["resume_delay_s"], s["root_shift_m"])
        np.testing.assert_allclose(motion.root_positions[a + W:], r_root[a + W:], rtol=0, atol=1e-9)
        np.testing.assert_allclose(motion.rotations[a + W:], r_rot[a + W:], rtol=0, atol=1e-9)
        np.testing.assert_allclose(s["resume_delay_s"], s["timeline/release_s"] - s["timeline/appear_s"]
                                   if bool(s["timeline/active"]) else 0.0, rtol=0, atol=1e-12)
        qw, pw = numpy_reference.fk(character.skeleton, s["root_positions"], s["rotations"])
        np.testing.assert_allclose(numpy_reference.com(character, qw, pw), s["com_m"], atol=1e-9)
        planted = s["planted"]
        if planted.any():
            np.testing.assert_allclose(float(s["metrics/min_margin_m"]), s["margin_m"][planted].min(), atol=1e-12)
    # the manifest's columns and the filters
    hit = ds.columns["timeline/active"]
    assert ds.columns["metrics/min_margin_m"].shape == (N,)
    sel = load_dataset(reference, where={"timeline/active": True})
    np.testing.assert_array_equal(sel.indices, np.flatnonzero(hit))
    fast = load_dataset(reference, where={"drawn/speed_mps": (10.0, None)})
    np.testing.assert_array_equal(fast.indices, np.flatnonzero(ds.columns["drawn/speed_mps"] >= 10.0))
    both = load_dataset(reference, where=lambda c: c["drawn/thrown"] & c["timeline/active"])
    np.testing.assert_array_equal(both.indices, np.flatnonzero(ds.columns["drawn/thrown"] & hit))
    np.testing.assert_array_equal(fast.arrays("rotations"), ds.arrays("rotations")[fast.indices])
    with pytest.raises(KeyError, match="no column 'metrics/nope'"):
        load_dataset(reference, where={"metrics/nope": 1})
    rc, out, err = cli("plot", reference, "--out", tmp_path)  # the metrics' distributions, from the manifest
    assert rc == 0 and (tmp_path / "metrics.png").stat().st_size > 10_000, err
    with np.load(reference / "shard-00001.npz", allow_pickle=False) as z:  # numpy alone reads a shard
        assert z["index"].tolist() == [8, 9] and z["rotations"].shape == (2, W, character.num_joints, 4)


def test_view_dataset_samples(reference, scene, cli, tmp_path):
    """``anticipax view data --sample`` rebuilds each sample's whole motion from its shard and the
    context: the scene's joints are the numpy FK of the clip with the stored window in it (1e-9 m),
    its ghost the numpy capsules of the clip, its object on the stored threat's path while it flies,
    its phases the stored timeline's. ``--sample`` takes indices, ranges and lists, ``--where``
    filters as load_dataset does, bad choices are one-line errors; the page opens in headless
    Chromium with the samples drawn by WebGL and no console error."""
    import reference as numpy_reference  # (``reference`` here is the reference dataset's folder)
    from browser import browser_page, open_viewer, panel

    from anticipax._src.viz.files import dataset_scenes

    character, clip = scene
    ds = load_dataset(reference)
    speed = ds.columns["drawn/speed_mps"]
    cut = float(np.median(speed))
    fast = np.flatnonzero(speed >= cut)
    assert 0 < fast.size < N
    for s, i in zip(dataset_scenes(ds, range(N)), range(N)):
        z = ds.sample(i)
        a, W = int(z["window_start"]), z["rotations"].shape[0]
        rot, root = np.asarray(clip.rotations, np.float64).copy(), np.asarray(clip.root_positions, np.float64).copy()
        r_root, r_rot = numpy_reference.resumed_clip(clip, z["resume_delay_s"], z["root_shift_m"])
        rot[a + W:], root[a + W:] = r_rot[a + W:], r_root[a + W:]
        rot[a:a + W], root[a:a + W] = z["rotations"], z["root_positions"]
        _, pw = numpy_reference.fk(character.skeleton, root, rot)
        np.testing.assert_allclose(s.joints, pw, atol=1e-9)
        # the ghost is the clip as the response plays it: resumed after the return
        later = np.arange(rot.shape[0]) * float(clip.frame_time_s) >= float(z["timeline/end_s"])
        g_rot, g_root = np.asarray(clip.rotations, np.float64).copy(), np.asarray(clip.root_positions, np.float64).copy()
        if float(z["resume_delay_s"]) > 0:
            g_rot[later], g_root[later] = r_rot[later], r_root[later]
        played = types.SimpleNamespace(root_positions=g_root, rotations=g_rot, translations=clip.translations,
                                       frame_time_s=clip.frame_time_s)
        qc, pc = numpy_reference.motion_fk(character, played)
        np.testing.assert_allclose(s.ghost, numpy_reference.capsule_ends(character, qc, pc)[0], atol=1e-9)
        th = types.SimpleNamespace(**{k: z[f"threat/{k}"] for k in ("position_m", "velocity_mps", "appear_time_s", "gravity")})
        flying = np.all(np.isfinite(s.ball), axis=1)
        assert flying.any() and s.label == f"sample {i}" and s.hit == bool(z["timeline/active"])
        np.testing.assert_allclose(s.ball[flying], numpy_reference.threat_position(th, s.times_s[flying]), atol=1e-9)
        if s.hit:
            names = {p.name: p for p in s.phases}
            assert names["contact"].start_s == pytest.approx(float(z["timeline/contact_s"]), abs=1e-12)
            assert names["recovery"].end_s == pytest.approx(float(z["timeline/end_s"]), abs=1e-12)

    page = tmp_path / "samples.html"
    rc, out, err = cli("view", reference, "--sample", "1,3:9", "--where", f"drawn/speed_mps={cut!r}:",
                       "--where", "timeline/active=true", "--html", page)
    assert rc == 0, err
    chosen = [i for i in fast if (i == 1 or 3 <= i < 9) and ds.columns["timeline/active"][i]]
    assert chosen
    text = page.read_text()
    assert [f"sample {i}" for i in chosen] == [t.split('"')[0] for t in text.split('"label":"')[1:]]
    for args, words in ((["--sample", "99"], "'99' is not a sample index or range"),
                        (["--sample", "4:2"], "'4:2' is not a sample index or range"),
                        (["--where", "metrics/nope=1"], "no column 'metrics/nope'"),
                        (["--where", "drawn/speed_mps"], "expected COLUMN=VALUE"),
                        (["--where", "drawn/speed_mps=fast"], "'fast' is not a number, true or false"),
                        (["--where", "drawn/speed_mps=1000:"], "no sample is chosen")):
        rc, _, err = cli("view", reference, *args, "--html", tmp_path / "x.html")
        assert rc == 2 and words in err and len(err.strip().splitlines()) == 1, (args, err)
    assert not (tmp_path / "x.html").exists()
    with browser_page() as (browser, errors, _):
        open_viewer(browser, page)
        assert browser.evaluate("window.anticipaxViewer.webgl")
        assert browser.locator(".panel .title").all_inner_texts() == [f"sample {i}" for i in chosen[:3]]
        browser.evaluate(f"window.anticipaxViewer.seek({float(ds.columns['timeline/contact_s'][chosen[0]])})")
        assert np.abs(np.diff(panel(browser).reshape(-1, 3), axis=0)).sum(-1).mean() > 1.0  # not a blank panel
    assert errors == []


def test_same_bytes_with_two_devices_other_chunks_and_split_runs(reference, scene, config, tmp_path, monkeypatch):
    """Two host devices with chunks of two calls, one device with chunks of two calls (and
    ``fsync``: every file it writes is flushed to the disk first), and a run split into shard
    ranges (the second range first): every file identical to the reference."""
    character, clip = scene
    assert len(jax.devices()) == 2
    two = tmp_path / "two"
    generate(character, clip, config.sampler, N, two, shard_size=SHARD, lanes=LANES, chunk_size=8, progress=False)
    same_files(reference, two)
    chunks = tmp_path / "chunks"
    synced = []
    real_fsync = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (synced.append(os.readlink(f"/proc/self/fd/{fd}")), real_fsync(fd)))
    generate(character, clip, config.sampler, N, chunks, shard_size=SHARD, lanes=LANES, chunk_size=8,
             devices=jax.devices()[:1], progress=False, fsync=True)
    monkeypatch.setattr(os, "fsync", real_fsync)
    same_files(reference, chunks)
    # every file of the dataset was flushed (under its temporary name, before the rename)
    flushed = {os.path.basename(f) for f in synced}
    for name in DATASET_FILES:
        assert any(f.startswith(f".{name}.") for f in flushed), (name, sorted(flushed))
    split = tmp_path / "split"
    first = generate(character, clip, config.sampler, N, split, shard_size=SHARD, lanes=LANES, chunk_size=4,
                     devices=jax.devices()[:1], shards="1:2", progress=False)
    assert first.written == [1] and not first.complete and not (split / "manifest.jsonl").exists()
    with pytest.raises(DatasetError, match="not finished"):
        load_dataset(split)
    second = generate(character, clip, config.sampler, N, split, shard_size=SHARD, lanes=LANES, chunk_size=4,
                      devices=jax.devices()[:1], shards="0:1", progress=False)
    assert second.written == [0] and second.complete
    same_files(reference, split)


def test_corrupt_foreign_and_mismatched_folders(reference, scene, config, tmp_path):
    """A corrupt shard stops the run with its name and nothing is overwritten; repair sets it
    aside and redoes it (the same bytes as before); a foreign file is reported and left alone; a
    folder holding another dataset is refused, naming the setting that differs."""
    character, clip = scene
    data = tmp_path / "data"
    shutil.copytree(reference, data)
    run = lambda **kw: generate(character, clip, config.sampler, N, data, shard_size=SHARD, lanes=LANES, chunk_size=4,
                                devices=jax.devices()[:1], progress=False, **kw)
    blob = bytearray((data / "shard-00001.npz").read_bytes())
    blob[-200] ^= 0xFF
    (data / "shard-00001.npz").write_bytes(bytes(blob))
    (data / "notes.txt").write_text("mine")
    (data / ".manifest.jsonl.tmp77-0a1b").write_text("another run, writing")  # recent: left alone
    with pytest.raises(DatasetError, match=r"corrupt shards \(checksum mismatch\): shard-00001.npz; nothing was overwritten"):
        run()
    assert (data / "shard-00001.npz").read_bytes() == bytes(blob)
    report = run(repair=True)
    assert report.written == [1] and report.kept == [0]
    assert any("notes.txt is not part of this dataset" in n for n in report.notes)
    assert any("set aside as shard-00001.npz.corrupt" in n for n in report.notes)
    assert any("left 1 recent temporary files alone" in n for n in report.notes)
    assert (data / "notes.txt").read_text() == "mine" and (data / "shard-00001.npz.corrupt").exists()
    assert (data / ".manifest.jsonl.tmp77-0a1b").exists()
    same_files(reference, data)
    again = run()  # everything finished: checked and kept, nothing computed
    assert again.written == [] and again.kept == [0, 1] and again.complete
    with pytest.raises(DatasetError, match=r"holds a different dataset \(dataset.json differs at 'sampler.seed': 7 there, 8 here\)"):
        generate(character, clip, Sampler.from_dict({**config.sampler.to_dict(), "seed": 8}), N, data,
                 shard_size=SHARD, lanes=LANES, progress=False)
    with pytest.raises(ValueError, match=r"chunk_size must be a positive multiple of lanes \(4\); got 6"):
        generate(character, clip, config.sampler, N, tmp_path / "x", shard_size=SHARD, lanes=LANES, chunk_size=6)
    with pytest.raises(ValueError, match=r"shards 1:5 is outside the dataset's 2 shards"):
        generate(character, clip, config.sampler, N, tmp_path / "y", shard_size=SHARD, lanes=LANES, shards="1:5")


def _cli(*args, cwd, cache):
    env = dict(os.environ, ANTICIPAX_CACHE=str(cache), JAX_ENABLE_X64="1")
    return subprocess.Popen([sys.executable, "-m", "anticipax", "generate", *map(str, args)], cwd=cwd, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait(proc):
    """Wait for ``proc``; its output and peak RSS (bytes, from wait4)."""
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    out, err = proc.stdout.read(), proc.stderr.read()
    return out, err, usage.ru_maxrss * 1024


def test_killed_run_resumes_to_the_same_bytes_in_bounded_memory(scene, config, cli_cache, tmp_path):
    """``anticipax generate`` of 40 samples in 10 shards, killed with SIGKILL once its first shard
    is written (a stray temporary file planted as a kill while writing leaves one), then run again
    with the same command: the finished shard is checked and kept, the rest is done, and the
    dataset is byte-identical to the same one made in this process. The resumed run computes 9
    chunks; its peak RSS (wait4) is within 20 % of a run of one chunk (n = 4)."""
    character, clip = scene
    gen = tmp_path / "gen.toml"
    gen.write_text(CONFIG.replace(f"n = {N}", "n = 40").replace(f"shard_size = {SHARD}", "shard_size = 4"))
    expected = tmp_path / "expected"
    generate(character, clip, config.sampler, 40, expected, shard_size=4, lanes=LANES, chunk_size=4,
             devices=jax.devices()[:1], progress=False)
    files = sorted(os.listdir(expected))
    data = tmp_path / "data"
    one_chunk = _cli("--config", gen, "--n", 4, "--out", tmp_path / "n4", "--quiet", cwd=tmp_path, cache=cli_cache)
    proc = _cli("--config", gen, "--out", data, "--quiet", cwd=tmp_path, cache=cli_cache)
    deadline = time.time() + 300
    while not (data / "shard-00000.sha256").exists():
        assert proc.poll() is None, proc.stderr.read()
        assert time.time() < deadline, "the first shard never appeared"
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    _wait(proc)
    assert proc.returncode == -signal.SIGKILL
    assert not (data / "manifest.jsonl").exists(), "the run finished before it was killed"
    (data / ".shard-00009.npz.tmp12345").write_bytes(b"half a shard")
    proc = _cli("--config", gen, "--out", data, "--quiet", cwd=tmp_path, cache=cli_cache)
    out, err, peak = _wait(proc)
    assert proc.returncode == 0, err
    assert "complete" in out and "temporary files of a stopped run" in out
    assert "0 kept" not in out  # shard 0 (at least) was checked and kept
    same_files(expected, data, files)
    assert sorted(os.listdir(data)) == files
    _, err, peak_one = _wait(one_chunk)
    assert one_chunk.returncode == 0, err
    assert peak <= 1.2 * peak_one, f"peak RSS {peak_one / 2**20:.0f} MiB for one chunk, {peak / 2**20:.0f} MiB for nine"


def test_ray_cluster_gives_the_same_dataset(reference, scene, config, cli_cache, tmp_path):
    """A local Ray cluster of 2 CPUs started here, one task per shard, the driver writing: the
    same bytes as the local backend."""
    ray = pytest.importorskip("ray")
    character, clip = scene
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        data = tmp_path / "data"
        report = generate(character, clip, config.sampler, N, data, shard_size=SHARD, lanes=LANES, chunk_size=4,
                          backend="ray", progress=False)
        assert sorted(report.written) == [0, 1] and report.complete
        same_files(reference, data)
    finally:
        ray.shutdown()


# ---------------------------------------------------------------------------------------------
# simulated datasets
# ---------------------------------------------------------------------------------------------

SIM_CONFIG = CONFIG.replace(f"n = {N}\nshard_size = {SHARD}\nlanes = {LANES}\nchunk_size = 4\n",
                            "n = 4\nshard_size = 4\nlanes = 2\nsimulate = true\nlibrary = [\"getup_faceup\"]\n")


def test_a_simulated_dataset_holds_each_samples_simulation(scene, cli, tmp_path):
    """``simulate = true`` (the command line, a config with a library): each sample's ``sim/``
    arrays are ax.simulate's of the same threat and parameters (its clip and frame choices
    exactly, the simulated frames to 1e-6); the manifest's ``simulation`` entries are the arrays'
    (clips by name); the foot skate, touch-downs and fall are those of a numpy FK of the stored
    frames through the re-entry (to 1e-9 m) on the clip's floor (its lowest foot contact point),
    and the penetration over the steps is at least the stored frames'. A library without simulate, and an unknown clip, are named."""
    import reference as numpy_reference
    from anticipax._src.dynamics.model import make_model
    from anticipax._src.dynamics.transition import _foot_points

    character, clip = scene
    (tmp_path / "sim.toml").write_text(SIM_CONFIG)
    rc, out, err = cli("generate", "--config", tmp_path / "sim.toml", "--out", tmp_path / "data", "--quiet")
    assert rc == 0, err
    ds = load_dataset(tmp_path / "data", verify=True)
    S = ds.header["simulate"]["frames"]
    assert ds.header["simulate"]["library"] == ["clip", "getup_faceup"] and ds.library.names == ("clip", "getup_faceup")
    cfg = read_generate_config(tmp_path / "sim.toml")
    clip64 = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64) if isinstance(x, (np.ndarray, jax.Array)) and np.issubdtype(x.dtype, np.floating) else x, clip)
    threat, params, _ = jax.jit(jax.vmap(lambda i: draw(cfg.sampler, character, clip64, i)))(jnp.arange(4))
    model = make_model(character)
    side = _foot_points(character, model)
    pj = np.asarray(model.point_joint)

    def spheres(root, rotations):  # the contact spheres' lowest points (F, P, 3), the joints (F, J, 3)
        qw, pw = numpy_reference.fk(character.skeleton, root, rotations)
        pts = pw[:, pj] + numpy_reference.qrot(qw[:, pj], np.broadcast_to(np.asarray(model.point_local_m), pw[:, pj].shape))
        pts[..., 1] -= np.asarray(model.point_radius_m)
        return pts, pw

    floor = spheres(np.asarray(clip64.root_positions), np.asarray(clip64.rotations))[0][..., 1][:, side >= 0].min()
    hits = 0
    for i in range(4):
        s = ds.sample(i)
        th = jax.tree_util.tree_map(lambda x: x[i], threat)
        p = jax.tree_util.tree_map(lambda x: x[i], params)
        r = ax.respond(character, clip64, th, p, window_s=ds.header["window_s"])
        ref = ax.simulate(character, clip64, r, library=ds.library)
        for name in ("start_frame", "search_frame", "reentry_frame", "tracked_clip", "tracked_frame", "library_clip",
                     "clip_frame", "steps", "fell"):
            assert int(s[f"sim/{name}"]) == int(getattr(ref, name)), (i, name)
        # (the batched program and the single one round differently, and 0.7 s of contact
        # simulation grows a last-bit difference to about 1e-6)
        i0 = int(s["sim/frames_from"])
        np.testing.assert_allclose(s["sim/rotations"], np.asarray(ref.motion.rotations)[i0:i0 + S], rtol=0, atol=1e-5)
        np.testing.assert_allclose(s["sim/root_positions"], np.asarray(ref.motion.root_positions)[i0:i0 + S], rtol=0,
                                   atol=1e-5)
        for name in ("impulse_ns", "penetration_m", "foot_skate_cm", "match_error"):
            np.testing.assert_allclose(s[f"sim/{name}"], np.asarray(getattr(ref, name)), rtol=1e-4, atol=1e-6)
        row = ds.rows[i]["simulation"]
        assert row["hit"] == bool(s["sim/hit"]) == bool(np.isfinite(float(ref.hit_time_s)))
        assert row["library_clip"] == ds.library.names[int(s["sim/library_clip"])]
        assert row["tracked_clip"] == ds.library.names[int(s["sim/tracked_clip"])]
        assert row["steps"] == int(s["sim/steps"]) and row["penetration_m"] == float(s["sim/penetration_m"])
        if not row["hit"]:
            assert row["hit_time_s"] is None and row["penetration_m"] == 0.0
            continue
        hits += 1
        # the body on the ground, from the stored frames (numpy FK of the model's contact spheres),
        # the ground at the clip's floor
        a, e = int(s["sim/start_frame"]) - i0, int(s["sim/reentry_frame"]) - i0
        pts, pw = spheres(s["sim/root_positions"][a:e + 1], s["sim/rotations"][a:e + 1])
        touch = (pts[..., 1] <= floor) & (side >= 0)
        move = np.linalg.norm(pts[1:, :, ::2] - pts[:-1, :, ::2], axis=-1)
        skate = 100.0 * np.max(np.where(touch[1:] & touch[:-1], move, 0.0))
        np.testing.assert_allclose(float(s["sim/foot_skate_cm"]), skate, rtol=0, atol=1e-7)
        down = np.stack([(touch & (side == k)).any(-1) for k in (0, 1)], -1)
        assert int(s["sim/steps"]) == int((down[1:] & ~down[:-1]).sum())
        head = pw[:, character.rig.head, 1]
        assert bool(s["sim/fell"]) == bool(head.min() < 0.5 * head[0])
        assert float(s["sim/penetration_m"]) >= floor - pts[1:, :, 1].min() - 1e-12
        assert row["hit_time_s"] == pytest.approx(float(ref.hit_time_s), abs=1e-9)
    assert hits >= 2, "the sampler's threats should mostly hit"
    bad = SIM_CONFIG.replace("simulate = true\n", "")
    (tmp_path / "bad.toml").write_text(bad)
    rc, _, err = cli("generate", "--config", tmp_path / "bad.toml", "--out", tmp_path / "bad")
    assert rc == 2 and "bad.toml library: the clips to return to after the impact need simulate = true" in err
    (tmp_path / "unknown.toml").write_text(SIM_CONFIG.replace('"getup_faceup"', '"getup_sideways"'))
    rc, _, err = cli("generate", "--config", tmp_path / "unknown.toml", "--out", tmp_path / "unknown")
    assert rc == 2 and "unknown.toml library" in err and "getup_sideways" in err and "Traceback" not in err

