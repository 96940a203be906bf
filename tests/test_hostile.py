"""Careless and hostile input: damaged archives, crafted dataset folders, deeply nested JSON, a
string where a boolean belongs, absurd durations, a NaN threat under jit. Each is refused with a
message naming the file and what is wrong (one line and exit status 2 on the command line), and
nothing outside the dataset's folder is read."""

import io
import json
import os
import re
import signal
import subprocess
import sys
import time
import zipfile

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import anticipax as ax
from anticipax._src.io.archive import FORMAT as ARCHIVE, MAX_EXPANSION_BYTES, encode_tree, load_tree, write_npz
from anticipax._src.io.generate_config import read_generate_config
from anticipax._src.threat import GRAVITY_MPS2, MAX_SPEED_MPS, threat_from_spec

from conftest import _CACHE, run_cli as run, shared_path
from helpers import bvhio_world_positions


def test_damaged_archives_are_named(tmp_path):
    (tmp_path / "empty.npz").write_bytes(b"")
    (tmp_path / "cut.npz").write_bytes(b"PK\x03\x04 the rest is missing")
    np.savez(tmp_path / "list.npz", __tree__=np.array("[1, 2]"))
    np.savez(tmp_path / "class.npz", __tree__=np.array(json.dumps(
        {"format": ARCHIVE, "kind": "response", "tree": {"class": "os:system", "fields": {}, "static": {}}})))
    np.savez(tmp_path / "key.npz", __tree__=np.array(json.dumps({"format": ARCHIVE, "kind": "response",
                                                                 "tree": {"array": "nothing"}})))
    # a byte flipped inside a member (its CRC no longer matches), and a member whose header
    # claims 2**50 float64s (an 8 PiB allocation) in 64 bytes
    tree = np.array(json.dumps({"format": ARCHIVE, "kind": "response", "tree": {"array": "x"}}))
    write_npz(tmp_path / "crc.npz", {"__tree__": tree, "x": np.arange(64.0)})
    data = bytearray((tmp_path / "crc.npz").read_bytes())
    data[data.index(np.arange(64.0).tobytes()) + 100] ^= 0xFF
    (tmp_path / "crc.npz").write_bytes(bytes(data))
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<f8", "fortran_order": False, "shape": (2 ** 50,)})
    with zipfile.ZipFile(tmp_path / "huge.npz", "w") as zf:
        zf.writestr("__tree__.npy", _npy(tree))
        zf.writestr("x.npy", header.getvalue() + bytes(64))
    for name, words in (("empty", "not a numpy archive"), ("cut", "not a numpy archive"),
                        ("list", "not a JSON object"), ("class", "refusing to rebuild class"),
                        ("key", "array 'nothing' is missing"), ("crc", "damaged .*Bad CRC-32 for file 'x.npy'"),
                        ("huge", "damaged .*MemoryError")):
        with pytest.raises(ValueError, match=words) as e:
            ax.load_response(tmp_path / f"{name}.npz")
        assert f"{name}.npz" in str(e.value)
        r = run("plot", tmp_path / f"{name}.npz", cwd=tmp_path)
        assert r.returncode == 2 and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


def _fake_dataset(folder, shard_line):
    folder.mkdir()
    header = {"format": "anticipax-dataset/1", "n": 1, "num_shards": 1, "shard_size": 1, "arrays": {}}
    (folder / "dataset.json").write_text(json.dumps(header))
    sample = {"index": 0, "shard": 0}
    (folder / "manifest.jsonl").write_text(json.dumps(shard_line) + "\n" + json.dumps(sample) + "\n")


def test_a_manifest_cannot_send_the_reader_outside_its_folder(tmp_path):
    for k, line in enumerate(({"shard": 0, "file": "../../../../etc/passwd", "sha256": "0" * 64},
                              {"shard": 0, "file": "/dev/zero", "sha256": "0" * 64},
                              {"shard": [0], "file": "shard-00000.npz", "sha256": "0" * 64})):
        _fake_dataset(tmp_path / f"d{k}", line)
        with pytest.raises(ax.DatasetError, match="manifest.jsonl"):
            ax.load_dataset(tmp_path / f"d{k}", verify=True)


def test_deeply_nested_json_is_one_line(tmp_path):
    deep = "[" * 100_000 + "]" * 100_000
    (tmp_path / "threat.json").write_text(deep)
    (tmp_path / "gen.json").write_text('{"threat": ' + deep + "}")
    for args, words in ((("respond", "--threat", tmp_path / "threat.json", "--out", tmp_path / "o"),
                         "nested too deeply"),
                        (("respond", "--params", tmp_path / "threat.json", "--out", tmp_path / "o"),
                         "threat.json: nested too deeply to be a parameter file"),
                        (("generate", "--config", tmp_path / "gen.json", "--n", "4", "--out", tmp_path / "d"),
                         "nested too deeply"),
                        (("respond", "--appear", "1e7", "--out", tmp_path / "o"), "cycle: duration_s 1e+07 s")):
        r = run(*args, cwd=tmp_path)
        assert r.returncode == 2 and words in r.stderr and "Traceback" not in r.stderr, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1
    folder = _tiny_dataset(tmp_path / "data", manifest=lambda lines: lines[:2] + [deep])
    with pytest.raises(ax.DatasetError, match="manifest.jsonl: line 3 is nested too deeply to be a manifest line"):
        ax.load_dataset(folder)


def test_a_string_is_not_a_boolean_and_durations_have_limits(default_character):
    character, clip = default_character
    with pytest.raises(ValueError, match="t.json: thrown must be true or false; got 'no'"):
        threat_from_spec({"direction": "front", "thrown": "no"}, "t.json", character, ax.cycle(clip, 3.0))
    with pytest.raises(ValueError, match="cycle: duration_s 1e\\+07 s"):
        ax.cycle(clip, 1e7)


def test_existing_outputs_are_kept_without_force(tmp_path):
    """A command whose outputs exist already stops before any work (one line, exit status 2,
    within seconds: no program is compiled), and the files are left as they were."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "response.bvh").write_text("my hand-edited take\n")
    r = run("respond", "--direction", "front", "--out", out, cwd=tmp_path)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "response.bvh: exists already" in r.stderr and "--force" in r.stderr
    assert (out / "response.bvh").read_text() == "my hand-edited take\n"
    assert sorted(p.name for p in out.iterdir()) == ["response.bvh"]
    (tmp_path / "tune.toml").write_text('kind = "protect"\n')
    (out / "params.json").write_text("{}\n")
    r = run("tune", "--config", tmp_path / "tune.toml", "--out", out, cwd=tmp_path)
    assert r.returncode == 2 and "params.json: exists already" in r.stderr, r.stderr


def test_no_write_follows_a_link(tmp_path):
    """Every file anticipax writes goes through one writer: a temporary file made exclusively
    beside the target, then renamed over it. A link at the target is replaced, not written
    through, so the file it pointed to is untouched; the new file has the umask's permissions."""
    import stat

    from anticipax._src.io.archive import write_bytes

    outside = tmp_path / "outside.txt"
    outside.write_text("precious\n")
    target = tmp_path / "response.bvh"
    target.symlink_to(outside)
    character, clip = ax.load_default()
    ax.save_bvh(target, character, clip)
    assert outside.read_text() == "precious\n"
    assert not target.is_symlink() and target.read_text().startswith("HIERARCHY")
    link = tmp_path / "metrics.json"
    link.symlink_to(outside)
    write_bytes(link, b"{}\n")
    assert outside.read_text() == "precious\n" and link.read_bytes() == b"{}\n" and not link.is_symlink()
    mask = os.umask(0o022)
    os.umask(mask)
    assert stat.S_IMODE(os.stat(link).st_mode) == 0o666 & ~mask
    assert sorted(p.name for p in tmp_path.iterdir()) == ["metrics.json", "outside.txt", "response.bvh"]


def _capsules_numpy(character, pose_motion):
    """The body's capsules at frame 0 of a held pose, as numpy ``(segments (C, 2, 3), radii (C,))``."""
    from anticipax._src.body import body_capsules, capsule_segments

    q, p = ax.fk_transforms(character, pose_motion.pose(0))
    return np.asarray(capsule_segments(character, q, p)), np.asarray(body_capsules(character)[1])


def _closest_gap_numpy(start, velocity, gravity, radius, segs, radii, horizon_s):
    """Smallest surface gap between a sphere on the path ``start + v t + g t^2 / 2`` (``t`` in
    ``[0, horizon_s]``, ``g`` = 9.81 m/s^2 down times ``gravity``) and the capsules: a dense search
    over time refined by golden sections (independent of the package's geometry)."""
    g = np.array([0.0, -GRAVITY_MPS2 * gravity, 0.0])
    ab = segs[:, 1] - segs[:, 0]

    def gap(t):
        c = start + velocity * t + 0.5 * g * t * t
        u = np.clip(np.sum((c - segs[:, 0]) * ab, -1) / np.maximum(np.sum(ab * ab, -1), 1e-18), 0.0, 1.0)
        return np.min(np.linalg.norm(c - (segs[:, 0] + u[:, None] * ab), axis=-1) - radii) - radius

    ts = np.linspace(0.0, horizon_s, 200001)
    c = start[None] + velocity[None] * ts[:, None] + 0.5 * g[None] * ts[:, None] ** 2
    u = np.clip(np.einsum("tcx,cx->tc", c[:, None] - segs[None, :, 0], ab) / np.maximum(np.sum(ab * ab, -1), 1e-18), 0, 1)
    d = np.min(np.linalg.norm(c[:, None] - (segs[None, :, 0] + u[..., None] * ab[None]), axis=-1) - radii[None], -1)
    k = int(np.argmin(d))
    lo, hi = ts[max(k - 1, 0)], ts[min(k + 1, len(ts) - 1)]
    for _ in range(60):
        m1, m2 = lo + 0.382 * (hi - lo), hi - 0.382 * (hi - lo)
        lo, hi = (lo, m2) if gap(m1) < gap(m2) else (m1, hi)
    return gap(0.5 * (lo + hi))


@pytest.mark.parametrize("gravity", [False, True])
def test_a_fast_threat_is_not_missed(default_character, gravity):
    """A threat aimed at the head is judged a hit at every speed from 4 to 200 m/s (the look-ahead
    is sampled 64 times, so at 200 m/s the ball moves almost 5 m between samples), and one passing
    5 cm beyond the miss margin is judged a miss; the closest distance agrees with a numpy closest
    approach to 1 mm. Straight and thrown (a ballistic arc); the body holds still."""
    character, clip = default_character
    still = ax.Motion(jnp.broadcast_to(clip.root_positions[:1], (90, 3)),
                      jnp.broadcast_to(clip.rotations[:1], (90, *clip.rotations.shape[1:])), clip.frame_time_s)
    segs, radii = _capsules_numpy(character, still)
    params = ax.RuleParams()
    margin, horizon = float(params.miss_margin_m), float(params.lookahead_s)
    features = jax.jit(lambda th: ax.threat_features(character, still, th))
    for speed in (4.0, 20.0, 80.0, 200.0):
        th = ax.aimed_threat(character, still, "front-left", "head", speed_mps=speed, radius_m=0.06,
                             appear_time_s=0.1, flight_s=0.5, thrown=gravity, halted=False)
        pos, vel, grav = np.asarray(th.position_m), np.asarray(th.velocity_mps), float(th.gravity)
        f = features(th)
        assert bool(f.will_hit), speed
        side = np.cross(vel, [0.0, 1.0, 0.0])
        side /= np.linalg.norm(side)
        # the sideways offset at which the sphere passes margin + 5 cm from the body (bisection)
        lo, hi = 0.0, 1.5
        for _ in range(25):
            mid = 0.5 * (lo + hi)
            gap = _closest_gap_numpy(pos + mid * side, vel, grav, 0.06, segs, radii, horizon)
            lo, hi = (mid, hi) if gap < margin + 0.05 else (lo, mid)
        wide = eqx.tree_at(lambda t: t.position_m, th, jnp.asarray(pos + hi * side, th.position_m.dtype))
        fw = features(wide)
        assert not bool(fw.will_hit), speed
        np.testing.assert_allclose(float(fw.closest_distance_m), margin + 0.05, atol=1e-3)


def test_a_chunk_size_of_zero_and_a_body_of_no_size_are_refused(tmp_path):
    """``--chunk-size 0`` is an error naming the flag (it used to be replaced by the default
    silently), and a BVH file whose OFFSETs are all zero is refused when loaded (it used to load as
    a character 0 m tall with a NaN centre of mass)."""
    r = run("generate", "--n", 8, "--chunk-size", 0, "--out", tmp_path / "data", cwd=tmp_path)
    assert r.returncode == 2 and "--chunk-size must be a positive multiple of the lanes" in r.stderr, r.stderr
    assert not (tmp_path / "data").exists()
    text = shared_path("cmu-iclone", "002_01.bvh").read_text()
    hierarchy, motion = text.split("MOTION", 1)
    zero = tmp_path / "zero.bvh"
    zero.write_text(re.sub(r"OFFSET\s+\S+\s+\S+\s+\S+", "OFFSET 0 0 0", hierarchy) + "MOTION" + motion)
    with pytest.raises(ax.BVHError, match=r"zero.bvh: the skeleton measures 0 m across .*every OFFSET is zero"):
        ax.load_bvh(zero)
    r = run("info", zero, cwd=tmp_path)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "every OFFSET is zero" in r.stderr


def _tree_bvh(path, parents, offsets_cm, frames):
    """A BVH file of the tree ``parents`` (each joint after its parent), three rotation channels
    per joint (and the root's position), ``frames (T, J, 3)`` Euler angles in degrees; joints
    written depth first, named ``b{index}``."""
    J = len(parents)
    kids = [[] for _ in range(J)]
    for j in range(1, J):
        kids[parents[j]].append(j)
    lines, order, stack = ["HIERARCHY"], [], [(0, 0, False)]
    while stack:  # iterative: the chain is deeper than Python's recursion
        j, d, closing = stack.pop()
        ind = " " * min(d, 8)
        if closing:
            lines.append(ind + "}")
            continue
        order.append(j)
        lines += [f"{ind}{'ROOT' if j == 0 else 'JOINT'} b{j}", ind + "{",
                  f"{ind} OFFSET {offsets_cm[j][0]:.4f} {offsets_cm[j][1]:.4f} {offsets_cm[j][2]:.4f}",
                  f"{ind} CHANNELS {6 if j == 0 else 3} " + ("Xposition Yposition Zposition " if j == 0 else "")
                  + "Zrotation Xrotation Yrotation"]
        if not kids[j]:
            lines += [f"{ind} End Site", ind + " {", ind + "  OFFSET 0 0 0", ind + " }"]
        stack.append((j, d, True))
        stack.extend((k, d + 1, False) for k in reversed(kids[j]))
    T = len(frames)
    lines += ["MOTION", f"Frames: {T}", "Frame Time: 0.033333"]
    for f in frames:
        lines.append(" ".join(["0 100 0"] + [f"{f[j, 0]:.4f} {f[j, 1]:.4f} {f[j, 2]:.4f}" for j in order]))
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.mark.parametrize("shape", ["chain-256", "tree-1000"])
def test_a_deep_chain_and_a_large_tree_load_compile_fk_fast_and_need_roles_only_to_respond(tmp_path, shape, rng):
    """Issue 20's bounded work and issue 18's loading without roles: a 256-deep chain and a
    1,000-joint random tree (no humanoid in either) load with a RigWarning, compile FK in under
    10 s and 30 s, match bvhio's FK to 1e-5 m (it works in float32), put the COM where uniform bones by length put it
    (computed here from bvhio's positions), and write back what they read; ``respond`` refuses
    with a RigError naming the roles, before any work."""
    import time

    J = 256 if shape == "chain-256" else 1000
    parents = [-1] + ([j - 1 for j in range(1, J)] if J == 256 else [int(rng.integers(max(0, j - 40), j)) for j in range(1, J)])
    offsets = rng.uniform(-4.0, 4.0, (J, 3))
    offsets[0] = 0.0
    frames = rng.uniform(-8.0, 8.0, (3, J, 3))
    path = _tree_bvh(tmp_path / f"{shape}.bvh", parents, offsets, frames)
    with pytest.warns(ax.RigWarning, match="no roles resolved, loaded without them"):
        character, motion = ax.load_bvh(path, scale=0.01)
    assert character.rig.family == "none" and character.num_joints == J
    t0 = time.perf_counter()
    p = np.asarray(ax.fk(character, motion))
    took = time.perf_counter() - t0
    assert took < (10.0 if J == 256 else 30.0), took
    names, ref = bvhio_world_positions(path, range(3))
    idx = [character.skeleton.names.index(n) for n in names]
    np.testing.assert_allclose(p[:, idx], ref * 0.01, atol=1e-5)  # bvhio works in float32
    # COM: every bone a uniform rod, mass in proportion to its length, from bvhio's positions
    ref_m = np.zeros_like(p)
    ref_m[:, idx] = ref * 0.01
    par = np.asarray(character.skeleton.parents)
    a, b = ref_m[:, par[1:]], ref_m[:, 1:]
    rest = np.asarray(character.skeleton.rest_positions_np())
    L = np.linalg.norm(rest[1:] - rest[par[1:]], axis=-1)
    expected = np.einsum("b,tbk->tk", L, 0.5 * (a + b)) / L.sum()
    np.testing.assert_allclose(np.asarray(ax.com(character, motion)), expected, atol=1e-5)
    assert abs(character.body.total_mass_kg - 70.0) < 1e-9
    ax.save_bvh(tmp_path / "again.bvh", character, motion)
    with pytest.warns(ax.RigWarning):
        c2, m2 = ax.load_bvh(tmp_path / "again.bvh", scale=0.01)
    np.testing.assert_allclose(np.asarray(ax.fk(c2, m2)), p, atol=1e-5)
    threat = ax.Threat([1.0, 1.0, 0.0], [-5.0, 0.0, 0.0], 0.1, 0.5, 0.0)
    with pytest.raises(ax.RigError, match=r"respond needs the character's roles \(pelvis, spine.*has none: .*chain|tree"):
        ax.respond(character, motion, threat)
    with pytest.raises(ax.RigError, match="support_polygon needs the character's roles"):
        ax.support_polygon(character, motion)
    if J == 256:  # the command line shows what it can and writes a rig file to fill in
        r = run("rig", path, "--write", tmp_path / "rig.json", "--png", tmp_path / "rig.png", cwd=tmp_path)
        assert r.returncode == 0 and "roles not resolved" in r.stdout, r.stderr
        assert r.stderr.startswith("anticipax rig: warning: ") and len(r.stderr.strip().splitlines()) == 1, r.stderr
        assert json.loads((tmp_path / "rig.json").read_text())["left_hand"] is None
        r = run("info", path, cwd=tmp_path)
        assert r.returncode == 0 and "COM height" in r.stdout, r.stderr
        r = run("respond", "--motion", path, "--out", tmp_path / "out", cwd=tmp_path)
        assert r.returncode == 2 and "respond needs the character's roles" in r.stderr.strip().splitlines()[-1], r.stderr


def test_an_endless_look_ahead_still_sees_the_threat(default_character):
    """``lookahead_s = 1e9`` (a dataset's ``[params]`` once made one where no threat was active):
    the hit test solves each interval's closest approach, so a threat aimed at the head is still a
    hit and one 5 m to the side a miss. The contact time is the closest approach within the
    interval the threat crosses, against the body as it stands at the interval's start, so with
    samples 1.5e7 s apart it comes 0.08 s after the default look-ahead's (bounded here by 0.1 s)."""
    character, clip = default_character
    th = ax.aimed_threat(character, clip, "front", "head", speed_mps=8.0, radius_m=0.1, appear_time_s=0.3,
                         flight_s=0.5)
    wide = eqx.tree_at(lambda t: t.position_m, th, th.position_m + jnp.asarray([0.0, 0.0, 5.0], th.position_m.dtype))
    features = jax.jit(ax.threat_features)
    base = features(character, clip, th, ax.RuleParams())
    endless = features(character, clip, th, ax.RuleParams(lookahead_s=1e9))
    assert bool(base.will_hit) and bool(endless.will_hit)
    assert 0.0 <= float(endless.contact_time_s) - float(base.contact_time_s) <= 0.1
    assert not bool(features(character, clip, wide, ax.RuleParams(lookahead_s=1e9)).will_hit)


def _deflated_zeros(path, name, n_bytes, others=()):
    """An ``.npz`` whose member ``name`` is a float64 array of ``n_bytes`` zeros, deflated (a
    thousandfold: a "zip bomb"), written in chunks so that the test never holds it."""
    with zipfile.ZipFile(path, "w", allowZip64=True) as zf:
        for k, v in others:
            zf.writestr(f"{k}.npy", _npy(np.asarray(v)))
        info = zipfile.ZipInfo(f"{name}.npy")
        info.compress_type = zipfile.ZIP_DEFLATED
        header = io.BytesIO()
        np.lib.format.write_array_header_1_0(header, {"descr": "<f8", "fortran_order": False,
                                                      "shape": (n_bytes // 8,)})
        with zf.open(info, "w", force_zip64=True) as f:
            f.write(header.getvalue())
            chunk = bytes(1 << 24)
            for start in range(0, n_bytes, len(chunk)):
                f.write(chunk[:min(len(chunk), n_bytes - start)])
    return path


def _npy(a) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, a, allow_pickle=False)
    return buf.getvalue()


def test_an_archive_that_expands_or_holds_the_wrong_shapes_is_refused_before_it_costs(tmp_path, default_character):
    """A member deflated a thousandfold (here 320 MiB in 0.3 MiB; the issue's was 4 GiB in
    4.4 MB, which took 46 s and 4.4 GB) is refused from the archive's directory, before a byte of
    it is inflated, by the API and in one line by ``view`` and ``plot`` within seconds. A Motion
    whose arrays do not have a motion's shapes, and a skeleton whose parents do not come first, are
    refused by the classes' own checks (a crafted archive is rebuilt without running constructors)."""
    character, clip = default_character
    meta = encode_tree(clip, "response")["__tree__"]
    bomb = _deflated_zeros(tmp_path / "bomb.npz", "root_positions", MAX_EXPANSION_BYTES + 64 * 2 ** 20,
                           [("__tree__", meta)])
    assert bomb.stat().st_size < 2 ** 20
    with pytest.raises(ax.ArchiveError, match=r"bomb.npz: its members expand 320 MiB beyond .*\(at most 256 MiB"):
        load_tree(bomb, "response")
    for command in ("view", "plot"):
        t0 = time.perf_counter()
        r = run(command, bomb, *(("--html", tmp_path / "v.html") if command == "view" else ()), cwd=tmp_path)
        assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "expand 320 MiB" in r.stderr, r.stderr
        assert time.perf_counter() - t0 < 10.0
    arrays = encode_tree(clip, "clip")
    for name, shape in (("rotations", (1000,)), ("root_positions", (3, 3)), ("rotations", (7, 15, 3))):
        bad = dict(arrays, **{name: np.zeros(shape)})
        write_npz(tmp_path / "shape.npz", bad)
        with pytest.raises(ax.ArchiveError, match=r"shape.npz: its Motion is not one \(Motion: rotations must be "
                                                  r"\(T, J, 4\)"):
            load_tree(tmp_path / "shape.npz", "clip")
    doc = json.loads(str(encode_tree(character, "character")["__tree__"]))
    skeleton = doc["tree"]["fields"]["skeleton"]
    skeleton["static"]["parents"] = [-1, 2] + list(skeleton["static"]["parents"][2:])
    crafted = dict(encode_tree(character, "character"), __tree__=np.asarray(json.dumps(doc)))
    write_npz(tmp_path / "parents.npz", crafted)
    with pytest.raises(ax.ArchiveError, match=r"parents.npz: its Skeleton is not one .*joint 1 .* has parent 2"):
        load_tree(tmp_path / "parents.npz", "character")


def _tiny_dataset(folder, *, header=None, manifest=None, shard=None):
    """A dataset folder the reader accepts, of two samples with one per-sample array ``x (3,)``,
    with ``header``, ``manifest`` (a function of the lines) and ``shard`` (the arrays) changed."""
    folder.mkdir()
    h = {"format": "anticipax-dataset/1", "n": 2, "num_shards": 1, "shard_size": 2,
         "arrays": {"x": {"shape": [3], "dtype": "float32"}, "index": {"shape": [], "dtype": "int32"}}}
    h.update(header or {})
    (folder / "dataset.json").write_text(json.dumps(h))
    lines = [{"shard": 0, "file": "shard-00000.npz", "sha256": "0" * 64, "samples": [0, 2]},
             {"index": 0, "shard": 0, "metrics": {"m": 1.0}}, {"index": 1, "shard": 0, "metrics": {"m": 2.0}}]
    lines = (manifest or (lambda x: x))(lines)
    (folder / "manifest.jsonl").write_text("".join((x if isinstance(x, str) else json.dumps(x)) + "\n" for x in lines))
    arrays = {"x": np.arange(6, dtype=np.float32).reshape(2, 3), "index": np.arange(2, dtype=np.int32)}
    write_npz(folder / "shard-00000.npz", shard(arrays) if shard else arrays)
    return folder


def test_a_malformed_dataset_folder_is_named_line_and_field(tmp_path):
    """Header fields that cannot describe a dataset, manifest lines that name no sample of it or
    another shard, shards whose arrays are missing, of another shape or a zip bomb: each a
    DatasetError or ArchiveError naming the file (and the line), never a KeyError, an IndexError
    or a petabyte allocation; ``plot`` says it in one line."""
    good = ax.load_dataset(_tiny_dataset(tmp_path / "good"))
    np.testing.assert_array_equal(good.arrays("x"), np.arange(6).reshape(2, 3))
    assert good.columns["metrics/m"].tolist() == [1.0, 2.0]
    swap = lambda k, v: (lambda L: [L[0], {**L[1], k: v}, L[2]])
    cases = [
        (dict(header={"shard_size": -1}), r"dataset.json: n \(2\), shard_size \(-1\) and num_shards \(1\) do not"),
        (dict(header={"num_shards": 5}), r"dataset.json: .*num_shards = ceil\(n / shard_size\)"),
        (dict(header={"arrays": {"x": {"shape": [2 ** 40, 2 ** 20], "dtype": "float64"}}}),
         r"dataset.json: arrays.x of shape .* is more than 1 GiB a sample"),
        (dict(header={"arrays": {"x": {"shape": [3], "dtype": "object"}}}), r"arrays.x must be .*numeric dtype"),
        (dict(header={"arrays": {"x": {"shape": ["3"], "dtype": "float32"}}}), r"arrays.x must be"),
        (dict(manifest=swap("index", "x")), r"manifest.jsonl: line 2: index and shard must be whole numbers"),
        (dict(manifest=swap("index", 7)), r"manifest.jsonl: line 2: .*index in 0..1; got index 7"),
        (dict(manifest=swap("index", 1)), r"manifest.jsonl: a sample is listed twice"),
        (dict(manifest=swap("metrics", {"other": 1.0})), r"manifest.jsonl: line 3: its columns differ"),
        (dict(manifest=lambda L: [{**L[0], "samples": [0, 9]}] + L[1:]), r"shard 0's samples are \[0, 9\]"),
    ]
    for k, (kw, words) in enumerate(cases):
        with pytest.raises(ax.DatasetError, match=words):
            ax.load_dataset(_tiny_dataset(tmp_path / f"d{k}", **kw))
    for k, (shard, words) in enumerate((
            (lambda a: {"index": a["index"]}, r"shard-00000.npz: no array 'x', which the header lists"),
            (lambda a: dict(a, x=np.zeros((2, 4), np.float32)),
             r"array 'x' has shape \(2, 4\); the header says \(2, 3\)"))):
        d = ax.load_dataset(_tiny_dataset(tmp_path / f"s{k}", shard=shard))
        with pytest.raises(ax.DatasetError, match=words):
            d.arrays("x")
    bombed = _tiny_dataset(tmp_path / "bombed")
    _deflated_zeros(bombed / "shard-00000.npz", "x", 300 * 2 ** 20, [("index", np.arange(2, dtype=np.int32))])
    with pytest.raises(ax.ArchiveError, match="shard-00000.npz: its members expand"):
        ax.load_dataset(bombed).sample(0)
    r = run("plot", tmp_path / "d0", "--out", tmp_path / "pics", cwd=tmp_path)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "shard_size (-1)" in r.stderr, r.stderr


def test_generate_into_a_folder_holding_something_else_stops_before_compiling(tmp_path):
    """A folder whose dataset.json is not a header (nested 100,000 deep) is refused in one line
    naming the file, before the program is traced (it was found after 15 s of tracing)."""
    (tmp_path / "d").mkdir()
    (tmp_path / "d" / "dataset.json").write_text("[" * 100_000 + "]" * 100_000)
    t0 = time.perf_counter()
    r = run("generate", "--n", 4, "--out", tmp_path / "d", cwd=tmp_path)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "dataset.json: nested too deeply to be a dataset header" in r.stderr
    assert time.perf_counter() - t0 < 10.0


def test_rule_parameters_outside_their_physical_bounds_are_refused_where_they_are_written(tmp_path):
    """A negative time or gain, a fraction past 1 or a NaN: refused by RuleParams (concrete values;
    traced ones are the program's), by a parameter file and by a dataset's [params] table, each
    naming the file and the field."""
    for kw, words in ((dict(hold_s=-0.1), "hold_s: expected a finite number >= 0; got -0.1"),
                      (dict(head_follow=1.5), r"head_follow: expected a finite number in \[0, 1\]; got 1.5"),
                      (dict(lookahead_s=float("nan")), "lookahead_s: expected a finite number")):
        with pytest.raises(ValueError, match=words):
            ax.RuleParams(**kw)
    assert float(jax.jit(lambda x: ax.RuleParams(hold_s=x).hold_s)(-1.0)) == -1.0
    (tmp_path / "p.json").write_text('{"return_s": -1}')
    with pytest.raises(ValueError, match=r"p.json params: RuleParams return_s: expected a finite number >= 0"):
        ax.load_params(tmp_path / "p.json")
    (tmp_path / "g.toml").write_text("[params]\nhead_follow = [0.5, 2.0]\n")
    with pytest.raises(ValueError, match=r"g.toml \[params\] head_follow: .*<= 1"):
        read_generate_config(tmp_path / "g.toml")


def test_an_unusable_threat_under_jit_is_a_miss_with_every_output_finite(default_character):
    """Under jit, where Threat cannot check its fields: a NaN position, an infinite velocity, a
    NaN appearance, an appearance past the clip, a negative radius, a speed past MAX_SPEED_MPS, a
    NaN mass. Each is a miss: the motion is the clip's, and every output but the threat given back
    is finite (an infinite velocity gave 465 non-finite leaves when the issue was filed, still 15
    before the threat was replaced by an inert one). Concrete threats that fast are refused."""
    character, clip = default_character
    clip = ax.cycle(clip, 3.0)
    th = ax.aimed_threat(character, clip, "front", "head")
    f = jax.jit(lambda t: ax.respond(character, clip, t))
    dtype = th.position_m.dtype
    cases = (("position nan", lambda t: t.position_m, lambda t: t.position_m.at[0].set(jnp.nan)),
             ("velocity inf", lambda t: t.velocity_mps, lambda t: t.velocity_mps.at[0].set(jnp.inf)),
             ("appear nan", lambda t: t.appear_time_s, lambda t: jnp.asarray(jnp.nan, dtype)),
             ("appear past the clip", lambda t: t.appear_time_s, lambda t: jnp.asarray(9.0, dtype)),
             ("radius < 0", lambda t: t.radius_m, lambda t: jnp.asarray(-0.1, dtype)),
             ("too fast", lambda t: t.velocity_mps, lambda t: t.velocity_mps * 2e4),
             ("mass nan", lambda t: t.mass_kg, lambda t: jnp.asarray(jnp.nan, dtype)))
    assert bool(f(th).timeline.active)
    for name, field, value in cases:
        r = f(eqx.tree_at(field, th, value(th)))
        assert not bool(r.timeline.active) and not bool(r.anticipation.features.will_hit), name
        np.testing.assert_array_equal(np.asarray(r.motion.rotations), np.asarray(clip.rotations), err_msg=name)
        leaves = jax.tree_util.tree_flatten_with_path(eqx.tree_at(lambda x: x.threat, r, None))[0]
        bad = [jax.tree_util.keystr(p) for p, x in leaves
               if jnp.issubdtype(jnp.result_type(x), jnp.floating) and not np.all(np.isfinite(np.asarray(x)))]
        assert not bad, (name, bad)
    with pytest.raises(ValueError, match=f"faster than anticipax responds to \\({MAX_SPEED_MPS:.0f} m/s\\)"):
        ax.Threat([0.0, 1.0, 5.0], [0.0, 0.0, -2e4], 0.1, 0.5, 0.3)


def test_ctrl_c_inside_a_garbage_collection_is_one_line_and_exit_130():
    """Ctrl-C that lands while Python runs a garbage collector's callback (jax has one) raises
    KeyboardInterrupt where it is lost: Python would print "Exception ignored in ..." and a
    traceback, and the command would go on until the watch stops it. The command's handler stops it
    at once with its one line (measured: in CI the generate test above caught this case)."""
    script = (
        "import gc, os, signal, sys, threading, time\n"
        "from anticipax._src import cli\n"
        "cli._on_ctrl_c('anticipax test: interrupted', threading.Event())\n"
        "def callback(phase, info):\n"
        "    if phase == 'start':\n"
        "        os.kill(os.getpid(), signal.SIGINT)\n"
        "        for _ in range(10**6): pass  # the handler runs here, inside the callback\n"
        "gc.callbacks.append(callback)\n"
        "gc.collect()\n"
        "time.sleep(30)\n"
        "print('not stopped', file=sys.stderr)\n")
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert p.returncode == 130 and p.stderr == "anticipax test: interrupted\n", (p.returncode, p.stderr)
    assert time.perf_counter() - t0 < 20  # at once, not after the 30 s sleep (the start-up is a few s)


def test_ctrl_c_during_generate_is_one_line_and_exit_130(tmp_path):
    """Ctrl-C while a dataset is being made: exit status 130 and one line saying how to resume
    (after the notice of the default configuration), no traceback, nothing but the dataset's files.
    Where the interrupt is lost (inside a compile) or waits (a computation under way), the CLI's
    watch stops the command 5 s after it."""
    env = dict(os.environ, ANTICIPAX_CACHE=str(_CACHE))
    # 100,000 responses: the run is still at work a second after its notice, whether it compiles or
    # finds its program in the cache (then 8 responses took 1 s and ended before the signal). The
    # signal is handled when the computation of the chunk under way returns: chunks of 64 (seconds)
    p = subprocess.Popen([sys.executable, "-m", "anticipax", "generate", "--n", "100000", "--chunk-size", "64",
                          "--out", str(tmp_path / "d")],
                         cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    first = p.stderr.readline()  # the notice: the command is past its start-up and checks, at work
    assert first.startswith("anticipax generate: no --config"), first
    time.sleep(1.0)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=60)  # a lost interrupt still stops the command within 5 s
    err = first + err
    lines = err.strip().splitlines()
    assert p.returncode == 130 and "Traceback" not in err, err
    assert lines[-1] == "anticipax generate: interrupted (run the same command again to resume: finished shards are kept)"
    assert all(line.startswith("anticipax generate: ") for line in lines), err
    left = {x.name for x in (tmp_path / "d").iterdir()}
    # whole files only, and a stopped write's temporary file (a resumed run removes it)
    assert {n for n in left if not re.fullmatch(r"shard-\d{5}\.(npz|sha256)|\..*\.tmp", n)} <= \
        {"dataset.json", "context.npz"}, left
