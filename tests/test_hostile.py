"""Careless and hostile input: damaged archives, crafted dataset folders, deeply nested JSON, a
string where a boolean belongs, absurd durations, a NaN threat under jit. Each is refused with a
message naming the file and what is wrong (one line and exit status 2 on the command line), and
nothing outside the dataset's folder is read."""

import json
import re

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import anticipax as ax
from anticipax._src.io.archive import FORMAT as ARCHIVE
from anticipax._src.threat import GRAVITY_MPS2, threat_from_spec

from conftest import run_cli as run, shared_path
from helpers import bvhio_world_positions


def test_damaged_archives_are_named(tmp_path):
    (tmp_path / "empty.npz").write_bytes(b"")
    (tmp_path / "cut.npz").write_bytes(b"PK\x03\x04 the rest is missing")
    np.savez(tmp_path / "list.npz", __tree__=np.array("[1, 2]"))
    np.savez(tmp_path / "class.npz", __tree__=np.array(json.dumps(
        {"format": ARCHIVE, "kind": "response", "tree": {"class": "os:system", "fields": {}, "static": {}}})))
    np.savez(tmp_path / "key.npz", __tree__=np.array(json.dumps({"format": ARCHIVE, "kind": "response",
                                                                 "tree": {"array": "nothing"}})))
    for name, words in (("empty", "not a numpy archive"), ("cut", "not a numpy archive"),
                        ("list", "not a JSON object"), ("class", "refusing to rebuild class"),
                        ("key", "array 'nothing' is missing")):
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
    for args in (("respond", "--threat", tmp_path / "threat.json", "--out", tmp_path / "o"),
                 ("generate", "--config", tmp_path / "gen.json", "--n", "4", "--out", tmp_path / "d")):
        r = run(*args, cwd=tmp_path)
        assert r.returncode == 2 and "nested too deeply" in r.stderr and "Traceback" not in r.stderr, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1


def test_a_string_is_not_a_boolean_and_durations_have_limits(default_character):
    character, clip = default_character
    with pytest.raises(ValueError, match="t.json: thrown must be true or false; got 'no'"):
        threat_from_spec({"direction": "front", "thrown": "no"}, "t.json", character, ax.cycle(clip, 3.0))
    with pytest.raises(ValueError, match="cycle: duration_s 1e\\+07 s"):
        ax.cycle(clip, 1e7)


def test_a_nan_threat_under_jit_is_a_miss_and_leaves_the_clip(default_character):
    character, clip = default_character
    clip = ax.cycle(clip, 3.0)
    th = ax.aimed_threat(character, clip, "front", "head")
    bad = eqx.tree_at(lambda t: t.position_m, th, jnp.asarray([jnp.nan, 1.0, 2.0], th.position_m.dtype))
    r = jax.jit(lambda t: ax.respond(character, clip, t))(bad)
    assert not bool(r.timeline.active)
    np.testing.assert_array_equal(np.asarray(r.motion.rotations), np.asarray(clip.rotations))
    assert np.all(np.isfinite(np.asarray(r.motion.root_positions)))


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
    import os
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
