"""BVH reader and writer: real CMU files against bvhio, round trips, dialects and every error class."""

import textwrap

import bvhio
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import anticipax as ax
from anticipax._src.io.bvh import read_bvh_data

from conftest import CMU_FRAMES, shared_path
from helpers import bvhio_world_positions

ORDERS = ("XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX")


def scipy_fk_from_bvhio_parse(path):
    """A second, float64 FK: bvhio parses the hierarchy, numpy reads the frames, scipy composes
    the rotations. Position channels replace OFFSET components (bvhio's reading)."""
    from scipy.spatial.transform import Rotation

    bvh = bvhio.readAsBvh(str(path), loadKeyFrames=False)
    lines = open(path).read().splitlines()
    start = next(i for i, l in enumerate(lines) if l.strip().startswith("Frame Time")) + 1
    values = np.array([[float(v) for v in l.split()] for l in lines[start:] if l.strip()], np.float64)
    names, out = [], np.zeros((values.shape[0], 0, 3))
    # offsets re-read at full precision from the file text (bvhio stores them as float32)
    offsets = [tuple(float(x) for x in l.split()[1:4]) for l in lines[:start] if l.strip().startswith("OFFSET")]
    col = [0]
    off_i = [0]
    cols = []

    def walk(j, parent_R, parent_p):
        nonlocal out
        off = np.array(offsets[off_i[0]])
        off_i[0] += 1
        T = values.shape[0]
        pos = np.broadcast_to(off, (T, 3)).copy()
        order, angles = "", []
        for c in j.Channels:
            if c.endswith("position"):
                pos[:, "XYZ".index(c[0])] = values[:, col[0]]
            else:
                order += c[0]
                angles.append(values[:, col[0]])
            col[0] += 1
        R_local = Rotation.from_euler(order, np.stack(angles, 1), degrees=True) if order else Rotation.identity(T)
        p = pos if parent_R is None else parent_p + parent_R.apply(pos)
        R = R_local if parent_R is None else parent_R * R_local
        names.append(j.Name)
        cols.append(p)
        for k in j.Children:
            walk(k, R, p)
        if not j.Children:
            off_i[0] += 1  # End Site OFFSET

    walk(bvh.Root, None, None)
    return names, np.stack(cols, axis=1)


@pytest.mark.parametrize("name", sorted(CMU_FRAMES))
def test_cmu_fk_matches_independent_fk_every_frame(name):
    """FK of every frame of the CMU trials (float64) against a float64 scipy FK over bvhio's parse
    to 1e-6 m, and against bvhio's own float32 world positions to 2e-6 m (bvhio computes with
    PyGLM float32 vectors: 1.4e-6 m is its own rounding on these files)."""
    path = shared_path("cmu-iclone", name)
    character, motion = ax.load_bvh(path, scale=0.01, up="y", position_channels="replace")
    assert motion.num_frames == CMU_FRAMES[name]
    assert motion.rotations.dtype == np.float64
    ours = np.asarray(ax.fk(character, motion))
    names, ref64 = scipy_fk_from_bvhio_parse(path)
    assert names == list(character.joint_names)
    err = np.abs(ours - ref64 * 0.01)
    assert err.max() < 1e-6, f"max FK difference {err.max():.3g} m at frame/joint {np.unravel_index(err.argmax(), err.shape)[:2]}"
    names32, ref32 = bvhio_world_positions(path, range(motion.num_frames))
    assert names32 == names
    assert np.abs(ours - ref32 * 0.01).max() < 2e-6


def test_cmu_files_are_recognised(cmu):
    name, _, character, motion = cmu
    assert character.rig.family == "character-creator"
    assert character.file_scale_m == 0.01 and character.file_up == "y"
    assert motion.num_frames == CMU_FRAMES[name]
    assert abs(motion.fps - 60.0) < 0.01
    # a standing adult: stature 1.5-2.0 m; COM above the soles at 52-62 % of stature (humans: ~56 %)
    assert 1.5 < character.body.stature_m < 2.0
    c = np.asarray(ax.com(character, motion.pose(0)))
    soles = np.asarray(ax.foot_contact_points(character, motion.pose(0)))
    assert 0.52 < (c[1] - soles[..., 1].min()) / character.body.stature_m < 0.62
    # each sole flat where the foot stands in the clip (frame 0 is a T-pose, whose feet are not
    # posed as they stand): over the frames where a foot joint is within 2 cm of its lowest and
    # slower than 0.25 m/s, heel and toe within 1.5 cm of one height (median)
    soles = np.asarray(ax.foot_contact_points(character, motion))  # (T, 2, P, 3)
    feet = np.asarray(ax.fk(character, motion))[:, list(character.rig.feet)]  # (T, 2, 3)
    speed = np.linalg.norm(np.diff(feet, axis=0), axis=-1) * motion.fps
    stands = (speed < 0.25) & (feet[:-1, :, 1] <= feet[:, :, 1].min(axis=0) + 0.02)
    for s in range(2):
        spread = np.ptp(soles[:-1, s, :, 1], axis=-1)[stands[:, s]]
        assert len(spread) > 10 and np.median(spread) < 0.015, (name, s, len(spread), np.median(spread))


def test_root_relative_position_channels_are_detected():
    """002_04's root writes its motion relative to its OFFSET; ``auto`` reads it so the feet are on
    the floor, where ``replace`` (bvhio's reading) puts the hips 5 cm above it."""
    path = shared_path("cmu-iclone", "002_04.bvh")
    c_auto, m_auto = ax.load_bvh(path)
    c_rep, m_rep = ax.load_bvh(path, position_channels="replace")
    assert c_auto.file_positions_add and not c_rep.file_positions_add
    foot = lambda c, m: np.asarray(ax.fk(c, m))[:, c.rig.feet, 1].min()
    assert abs(foot(c_auto, m_auto) - 0.1) < 0.06
    assert foot(c_rep, m_rep) < -0.8


@pytest.mark.parametrize("name", sorted(CMU_FRAMES))
def test_round_trip_reproduces_channels(tmp_path, name):
    path = shared_path("cmu-iclone", name)
    character, motion = ax.load_bvh(path)
    out = tmp_path / name
    ax.save_bvh(out, character, motion)
    a, b = read_bvh_data(path), read_bvh_data(out)
    assert a.names == b.names and a.parents == b.parents and a.channels == b.channels
    assert a.end_site_parents == b.end_site_parents
    np.testing.assert_allclose(b.offsets, a.offsets, atol=1e-6)
    np.testing.assert_allclose(b.end_offsets, a.end_offsets, atol=1e-6)
    assert b.frame_time == a.frame_time
    # printed with 6 decimals: at most one unit of the last digit apart
    assert np.max(np.abs(b.values - a.values)) <= 1.0001e-6
    c2, m2 = ax.load_bvh(out)
    np.testing.assert_allclose(np.asarray(ax.fk(c2, m2)), np.asarray(ax.fk(character, motion)), atol=2e-6)


def test_default_clip_round_trips_through_bvh(tmp_path, default_character):
    character, motion = default_character
    out = tmp_path / "walk.bvh"
    ax.save_bvh(out, character, motion)
    c2, m2 = ax.load_bvh(out)
    # BVH lists joints depth first; DeepMimic's order is not, so compare joint by joint name
    assert sorted(c2.joint_names) == sorted(character.joint_names)
    perm = [c2.joint_names.index(n) for n in character.joint_names]
    np.testing.assert_allclose(np.asarray(ax.fk(c2, m2))[:, perm], np.asarray(ax.fk(character, motion)), atol=2e-6)
    assert c2.rig.family == "deepmimic"


def test_z_up_file_in_metres_is_converted(tmp_path, cmu_walk):
    """The same motion written Z-up in metres reads back (auto scale and up) to the same FK."""
    character, motion = cmu_walk
    out = tmp_path / "zup.bvh"
    ax.save_bvh(out, character, motion, scale_m=1.0, up="z", precision=8)
    c2, m2 = ax.load_bvh(out)
    assert c2.file_up == "z" and c2.file_scale_m == 1.0
    np.testing.assert_allclose(np.asarray(ax.fk(c2, m2)), np.asarray(ax.fk(character, motion)), atol=1e-6)
    # and writes back Z-up by default, channel for channel
    out2 = tmp_path / "zup2.bvh"
    ax.save_bvh(out2, c2, m2, precision=8)
    assert np.max(np.abs(read_bvh_data(out2).values - read_bvh_data(out).values)) <= 1.0001e-8


# -------------------------------------------------------------------------------------------------
# Dialects: what files from the wild look like
# -------------------------------------------------------------------------------------------------

def _humanoid_hierarchy(pos_below_root=False, orders=None, sep="\t", comment=False):
    """A small humanoid (CMU BVH naming) in centimetres, Y up; every joint its own channel order."""
    joints = [  # name, parent, offset
        ("Hips", -1, (0, 95, 0)), ("LowerBack", 0, (0, 8, 0)), ("Spine", 1, (0, 15, 0)), ("Neck", 2, (0, 25, 0)),
        ("Head", 3, (0, 10, 0)),
        ("LeftShoulder", 2, (3, 22, 0)), ("LeftArm", 5, (15, 0, 0)), ("LeftForeArm", 6, (28, 0, 0)), ("LeftHand", 7, (25, 0, 0)),
        ("RightShoulder", 2, (-3, 22, 0)), ("RightArm", 9, (-15, 0, 0)), ("RightForeArm", 10, (-28, 0, 0)), ("RightHand", 11, (-25, 0, 0)),
        ("LeftUpLeg", 0, (9, -5, 0)), ("LeftLeg", 13, (0, -42, 0)), ("LeftFoot", 14, (0, -40, 0)), ("LeftToeBase", 15, (0, -7, 13)),
        ("RightUpLeg", 0, (-9, -5, 0)), ("RightLeg", 17, (0, -42, 0)), ("RightFoot", 18, (0, -40, 0)), ("RightToeBase", 19, (0, -7, 13)),
    ]
    return joints


def _write_hierarchy(joints, orders, pos_joints=(), sep="\t", eol="\n", comment=False, root_pos=True):
    kids = {i: [k for k, j in enumerate(joints) if j[1] == i] for i in range(len(joints))}
    lines = ["HIERARCHY"]
    counts = []

    def rec(i, d):
        name, parent, off = joints[i]
        ind = sep * d
        lines.append(f"{ind}{'ROOT' if parent < 0 else 'JOINT'} {name}" + ("  # a comment" if comment and d == 1 else ""))
        lines.append(f"{ind}{{")
        lines.append(f"{ind}{sep}OFFSET {off[0]:.4f} {off[1]:.4f} {off[2]:.4f}")
        ch = []
        if (parent < 0 and root_pos) or i in pos_joints:
            ch += ["Xposition", "Yposition", "Zposition"]
        ch += [f"{a}rotation" for a in orders[i]]
        counts.append(len(ch))
        lines.append(f"{ind}{sep}CHANNELS {len(ch)} {' '.join(ch)}")
        for k in kids[i]:
            rec(k, d + 1)
        if not kids[i]:
            lines.extend([f"{ind}{sep}End Site", f"{ind}{sep}{{", f"{ind}{sep}{sep}OFFSET 0.0 0.0 0.0", f"{ind}{sep}}}"])
        lines.append(f"{ind}}}")

    rec(0, 0)
    return lines, sum(counts)


def test_dialects_tabs_crlf_comments_position_channels(tmp_path, rng):
    joints = _humanoid_hierarchy()
    orders = [ORDERS[i % 6] for i in range(len(joints))]
    lines, C = _write_hierarchy(joints, orders, pos_joints=(3, 14), sep="  ", comment=True)
    T = 7
    vals = rng.uniform(-40, 40, (T, C))
    vals[:, 1] += 95
    text = lines + ["", "MOTION", "Frames:\t7", "Frame Time: 0.0083333333333"]
    text += [" ".join(f"{v:.5f}" for v in row) for row in vals] + ["", "   ", ""]
    p = tmp_path / "dialect.bvh"
    p.write_bytes(("\r\n".join(text)).encode())
    character, motion = ax.load_bvh(p, scale=0.01, up="y", position_channels="replace")
    assert motion.translations is not None  # position channels on Neck and LeftLeg
    assert abs(motion.frame_time_s - 0.0083333333333) < 1e-15
    names, ref = bvhio_world_positions(p, range(T))
    np.testing.assert_allclose(np.asarray(ax.fk(character, motion)), ref * 0.01, atol=1e-6)
    out = tmp_path / "out.bvh"
    ax.save_bvh(out, character, motion, precision=5)
    np.testing.assert_allclose(read_bvh_data(out).values, vals, atol=1.0001e-5)


def test_reduced_channels_are_extended_with_a_warning_or_dropped_as_told(tmp_path, rng):
    """A rig with no root position channels and one-channel knees and elbows: a motion that moves
    the root and turns those joints about other axes is written with the channels it needs (read
    back within 0.1 mm), with a warning naming each joint; ``"drop"`` keeps the rig's channels and
    says so; ``"error"`` refuses; a motion the channels can carry is written as the rig is."""
    import warnings

    joints = _humanoid_hierarchy()
    hinges = (7, 11, 14, 18)  # forearms and shins
    orders = ["X" if i in hinges else "ZXY" for i in range(len(joints))]
    lines, C = _write_hierarchy(joints, orders, root_pos=False)
    T = 5
    vals = rng.uniform(-30, 30, (T, C))
    p = tmp_path / "reduced.bvh"
    p.write_text("\n".join(lines + ["MOTION", f"Frames: {T}", "Frame Time: 0.033333"] +
                           [" ".join(f"{v:.5f}" for v in row) for row in vals]) + "\n")
    character, clip = ax.load_bvh(p, scale=0.01, up="y")
    assert [len(c) for c in character.skeleton.channels] == [3 if i not in hinges else 1 for i in range(len(joints))]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # what the channels carry is written without a word
        ax.save_bvh(tmp_path / "same.bvh", character, clip)
    assert read_bvh_data(tmp_path / "same.bvh").channels == read_bvh_data(p).channels
    turn = ax.quaternion.from_rotvec(np.asarray(rng.uniform(-0.6, 0.6, (T, len(joints), 3))))
    rot = ax.quaternion.multiply(np.asarray(clip.rotations), turn)
    moved = ax.Motion(np.asarray(clip.root_positions) + np.array([0.3, 0.0, -0.2]), rot, clip.frame_time_s)
    out = tmp_path / "moved.bvh"
    with pytest.warns(ax.io.ChannelLossWarning) as record:
        ax.save_bvh(out, character, moved)
    text = str(record[0].message)
    for name in ("Hips needs Xposition Yposition Zposition", "LeftForeArm needs", "RightLeg needs"):
        assert name in text, text
    assert "wrote the extra channels" in text
    c2, m2 = ax.load_bvh(out, scale=0.01, up="y")
    assert [len(c) for c in c2.skeleton.channels] == [6] + [3] * (len(joints) - 1)
    np.testing.assert_allclose(np.asarray(ax.fk(c2, m2)), np.asarray(ax.fk(character, moved)), atol=1e-4)
    with pytest.warns(ax.io.ChannelLossWarning, match="dropped what they cannot carry"):
        ax.save_bvh(tmp_path / "dropped.bvh", character, moved, reduced_channels="drop")
    assert read_bvh_data(tmp_path / "dropped.bvh").channels == read_bvh_data(p).channels
    with pytest.raises(ValueError, match="cannot carry this motion: Hips needs"):
        ax.save_bvh(tmp_path / "refused.bvh", character, moved, reduced_channels="error")
    assert not (tmp_path / "refused.bvh").exists()
    with pytest.raises(ValueError, match="reduced_channels must be one of"):
        ax.save_bvh(tmp_path / "refused.bvh", character, moved, reduced_channels="keep")


@st.composite
def random_bvh(draw):
    J = draw(st.integers(1, 10))
    parents = [-1] + [draw(st.integers(0, j - 1)) for j in range(1, J)]
    offsets = [draw(st.tuples(*[st.sampled_from([0.0, 0.0, 0.3, -0.25, 0.1, 0.07])] * 3)) for _ in range(J)]
    orders = [draw(st.sampled_from(ORDERS)) for _ in range(J)]
    pos = [j for j in range(1, J) if draw(st.booleans()) and draw(st.booleans())]
    T = draw(st.integers(1, 5))
    seed = draw(st.integers(0, 2**31 - 1))
    return parents, offsets, orders, pos, T, seed


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(random_bvh())
def test_property_write_read_fk_unchanged(tmp_path_factory, spec):
    """Random hierarchies, channel orders, position channels below the root, zero-length bones and
    motions: write -> read -> FK is unchanged to 1e-5 m (6 printed decimals)."""
    parents, offsets, orders, pos, T, seed = spec
    rng = np.random.default_rng(seed)
    J = len(parents)
    names = [f"j{i}" for i in range(J)]
    chans = [(("Xposition", "Yposition", "Zposition") if (j == 0 or j in pos) else ()) + tuple(f"{a}rotation" for a in orders[j])
             for j in range(J)]
    skel = ax.make_skeleton(names, parents, offsets, chans, ["free"] + ["ball"] * (J - 1),
                            end_site_parents=[j for j in range(J) if j not in parents], end_offsets_m=[(0, 0.1, 0)] * sum(j not in parents for j in range(J)))
    q = rng.normal(size=(T, J, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    root = rng.uniform(-1, 1, (T, 3))
    trans = np.broadcast_to(np.asarray(skel.offsets_m), (T, J, 3)).copy()
    for j in pos:
        trans[:, j] = rng.uniform(-0.5, 0.5, (T, 3))
    motion = ax.Motion(root, q, 1 / 30, trans if pos else None)
    # a skeleton without roles: build the character from its parts with a custom 'everything' rig
    rig = ax.Rig(0, (0,), 0, 0, (-1, -1), (0, 0), (0, 0), (0, 0), (0, 0), (0, 0), (0, 0), (-1, -1))
    body = ax.Body(np.ones(J), np.zeros((J, 3)), np.zeros((J, 3, 3)), np.zeros((2, 4, 3)), np.zeros(3), np.zeros((2, 3)), 1.0, 0.1, "test")
    lim = ax.JointLimits(np.full((J, 3), -np.pi), np.full((J, 3), np.pi), np.full(J, np.nan), "test")
    character = ax.Character(skel, rig, body, lim)
    text = ax.io.bvh_text(character, motion)
    p = tmp_path_factory.mktemp("prop") / "r.bvh"
    p.write_text(text)
    data = read_bvh_data(p)
    # BVH lists joints depth first: compare through joint names
    perm = [data.names.index(n) for n in names]
    assert sorted(data.names) == sorted(names)
    assert [data.names[data.parents[perm[j]]] if j else None for j in range(J)] == [names[p] if p >= 0 else None for p in parents]
    assert [tuple(data.channels[perm[j]]) for j in range(J)] == chans
    # rebuild with the same scale (metres) and up (Y) the file was written in
    from anticipax._src.io.bvh import _channel_arrays

    root2, trans2, rot2, _ = _channel_arrays(data, 1.0)
    m2 = ax.Motion(root2, rot2, data.frame_time, trans2)
    skel2 = ax.make_skeleton(data.names, data.parents, data.offsets, data.channels)
    np.testing.assert_allclose(np.asarray(ax.fk(skel2, m2))[:, perm], np.asarray(ax.fk(skel, motion)), atol=1e-5)


# -------------------------------------------------------------------------------------------------
# Errors: one per class, each naming the line
# -------------------------------------------------------------------------------------------------

GOOD = textwrap.dedent("""\
    HIERARCHY
    ROOT Hips
    {
    \tOFFSET 0 0 0
    \tCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
    \tJOINT Spine
    \t{
    \t\tOFFSET 0 10 0
    \t\tCHANNELS 3 Zrotation Xrotation Yrotation
    \t\tEnd Site
    \t\t{
    \t\t\tOFFSET 0 10 0
    \t\t}
    \t}
    }
    MOTION
    Frames: 2
    Frame Time: 0.033333
    0 90 0 0 0 0 1 2 3
    0 90 0 0 0 0 4 5 6
    """)


def _bad(tmp_path, text, **kw):
    p = tmp_path / "bad.bvh"
    p.write_text(text)
    with pytest.raises(ax.BVHError) as e:
        read_bvh_data(p, **kw)
    assert str(p) in str(e.value)
    return e.value


def test_good_file_parses(tmp_path):
    p = tmp_path / "good.bvh"
    p.write_text(GOOD)
    d = read_bvh_data(p)
    assert d.names == ["Hips", "Spine"] and d.values.shape == (2, 9)


@pytest.mark.parametrize(
    "edit, line, words",
    [
        (lambda s: s[: s.index("\tJOINT")], 5, "unexpected end of file"),  # truncated hierarchy
        (lambda s: s.replace("0 90 0 0 0 0 4 5 6", "0 90 0 0 0 0 4 5"), 20, "has 8 values; the hierarchy declares 9"),
        (lambda s: s.replace("Frames: 2", "Frames: 3"), 20, "file ends after 2 frames"),
        (lambda s: s.replace("Frames: 2", "Frames: 1"), 20, "more frames than 'Frames: 1'"),
        (lambda s: s.replace("4 5 6", "4 x5 6"), 20, "value 8 ('x5') is not a number"),
        (lambda s: s.replace("4 5 6", "4 nan 6"), 20, "value 8 ('nan') is not finite"),
        (lambda s: s.replace("JOINT Spine", "JOINT Hips"), 6, "duplicate joint name 'Hips' (first defined on line 2)"),
        (lambda s: s.replace("Zrotation Xrotation Yrotation\n\t\tEnd", "Zrotation Wrotation Yrotation\n\t\tEnd"), 9, "unknown channel 'Wrotation'"),
        (lambda s: s.replace("\t}\n}\nMOTION", "\t}\nMOTION"), 15, "unbalanced braces"),
        (lambda s: s.replace("\t}\n}\nMOTION", "\t}\n}\n}\nMOTION"), 16, "'}' without a matching '{'"),
        (lambda s: s.replace("OFFSET 0 10 0\n\t\tCHANNELS", "OFFSET 0 inf 0\n\t\tCHANNELS"), 8, "expected a finite number"),
        (lambda s: s.replace("Frame Time: 0.033333", "Frame Time: -1"), 18, "expected a positive number of seconds"),
        (lambda s: s.replace("CHANNELS 3 Z", "CHANNELS three Z"), 9, "must be a whole number"),
    ],
)
def test_errors_name_the_line(tmp_path, edit, line, words):
    err = _bad(tmp_path, edit(GOOD))
    assert err.line == line, str(err)
    assert f"line {line}" in str(err) and words in str(err)


def test_limits_stop_hostile_files(tmp_path):
    deep = "HIERARCHY\nROOT r\n{\nOFFSET 0 0 0\nCHANNELS 3 Xrotation Yrotation Zrotation\n"
    for i in range(300):
        deep += f"JOINT j{i}\n{{\nOFFSET 0 1 0\nCHANNELS 3 Xrotation Yrotation Zrotation\n"
    err = _bad(tmp_path, deep, max_depth=256)
    assert "max_depth=256" in str(err) and err.line is not None
    err = _bad(tmp_path, deep, max_joints=50, max_depth=1000)
    assert "max_joints=50" in str(err)
    err = _bad(tmp_path, GOOD.replace("Frames: 2", "Frames: 999999999999"))
    assert "max_frames" in str(err) and err.line == 17


def test_load_errors_are_clear(tmp_path):
    with pytest.raises(ax.BVHError, match="cannot open"):
        ax.load_bvh(tmp_path / "missing.bvh")
    p = tmp_path / "good.bvh"
    p.write_text(GOOD)
    with pytest.warns(ax.RigWarning, match="missing .*neck.*Pass rig="):  # loads, without roles
        character, motion = ax.load_bvh(p)
    with pytest.raises(ax.RigError, match="anticipate needs the character's roles.*Pass rig="):
        ax.anticipate(character, motion, ax.Threat([1.0, 1.0, 0.0], [-5.0, 0.0, 0.0], 0.1, 0.5, 0.0))
    with pytest.raises(ValueError, match="up must be one of"):
        ax.load_bvh(p, up="w")
    with pytest.raises(ValueError, match="scale must be a positive number"):
        ax.load_bvh(p, scale=-1.0)


def test_units_are_guessed_from_the_rest_pose(tmp_path, rng):
    """The same 1.8 m humanoid written in metres, centimetres and millimetres loads with
    ``scale="auto"`` as 1.0, 0.01 and 0.001 metres per unit, to the same world positions (bvhio's,
    scaled, within 1e-6 m)."""
    joints = _humanoid_hierarchy()
    orders = ["ZXY"] * len(joints)
    angles = rng.uniform(-20, 20, (4, 3 * len(joints)))
    fk_m = None
    for unit, per_cm in ((1.0, 0.01), (0.01, 1.0), (0.001, 10.0)):
        scaled = [(n, par, tuple(per_cm * o for o in off)) for n, par, off in joints]
        lines, C = _write_hierarchy(scaled, orders)
        vals = np.concatenate([np.broadcast_to(per_cm * np.array([0.0, 95.0, 0.0]), (4, 3)), angles], 1)
        assert vals.shape[1] == C
        p = tmp_path / f"unit_{unit}.bvh"
        p.write_text("\n".join(lines + ["MOTION", "Frames: 4", "Frame Time: 0.033333"]
                               + [" ".join(f"{v:.6f}" for v in row) for row in vals]) + "\n")
        character, motion = ax.load_bvh(p)
        assert character.file_scale_m == unit, (unit, character.file_scale_m)
        names, ref = bvhio_world_positions(p, range(4))
        ours = np.asarray(ax.fk(character, motion))
        np.testing.assert_allclose(ours, ref * unit, atol=1e-6)
        if fk_m is None:
            fk_m = ours
        np.testing.assert_allclose(ours, fk_m, atol=1e-6)


def test_limits_about_the_reference_bound_the_rotation_from_it_even_near_a_half_turn():
    """The anatomical limits bound the rotation from the reference pose's local rotation to the
    joint's: on the iClone rig, whose thighs turn 3.07 rad at rest (near the half-turn shell, where
    a rotation vector bends out of shape), a thigh turned from its reference by ``a`` rad about
    each axis of its reference frame (scipy) lies past its 120 degrees by ``|a| - 120 deg`` on
    that component and nowhere else (to 1e-9), the clamp brings it back to the box's face, and the
    reference itself is the box's centre. Read on the local rotation's own rotation vector, as
    before, a hip flexed 96 degrees (within the 120) was 0.18 rad past it (CMU 002_04)."""
    import jax.numpy as jnp
    from scipy.spatial.transform import Rotation

    from anticipax._src.limits import ANATOMICAL_LIMITS_DEG, enforce_limits, limit_excess, read_rotvec

    character, motion = ax.load_bvh(shared_path("cmu-iclone", "002_04.bvh"))
    thigh = character.rig.thighs[0]
    centre = np.asarray(character.limits.centre)
    assert np.linalg.norm(centre[thigh]) > 2.9  # near a half turn at rest
    rest = Rotation.from_rotvec(centre).as_quat()[:, [3, 0, 1, 2]]  # the reference pose's local rotations
    np.testing.assert_allclose(np.asarray(read_rotvec(character, jnp.asarray(rest))), 0.0, atol=1e-12)
    half = np.deg2rad(ANATOMICAL_LIMITS_DEG["thigh"])
    for axis in range(3):
        for a in (-2.4, -1.9, -0.8, 0.6, 1.7, 2.2):
            turn = np.zeros(3)
            turn[axis] = a
            pose = rest.copy()
            pose[thigh] = (Rotation.from_rotvec(centre[thigh]) * Rotation.from_rotvec(turn)).as_quat()[[3, 0, 1, 2]]
            excess = np.asarray(limit_excess(character, jnp.asarray(rest), jnp.asarray(pose)))
            want = np.zeros_like(excess)
            want[thigh, axis] = max(abs(a) - half, 0.0)
            np.testing.assert_allclose(excess, want, rtol=0, atol=1e-9, err_msg=f"axis {axis}, {a} rad")
            held = np.asarray(enforce_limits(character, jnp.asarray(rest), jnp.asarray(pose)))[thigh]
            got = (Rotation.from_rotvec(centre[thigh]).inv() * Rotation.from_quat(held[[1, 2, 3, 0]])).as_rotvec()
            np.testing.assert_allclose(got, np.clip(turn, -half, half), rtol=0, atol=1e-9)


def test_reference_frame_sets_what_the_body_is_measured_in():
    """``reference_frame=k``: the anatomical limits are measured about that frame's pose (their
    centre is its rotations' rotation vectors, from scipy, to 1e-12) and the body's stature is
    that frame's; ``"rest"`` is the hierarchy's own pose (limits about the identity); a frame
    outside the clip is refused by name."""
    from scipy.spatial.transform import Rotation

    path = shared_path("cmu-iclone", "002_01.bvh")
    statures = []
    for rf in (0, 40, -1):
        character, motion = ax.load_bvh(path, reference_frame=rf)
        q = np.asarray(motion.rotations)[rf]
        want = Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_rotvec()
        np.testing.assert_allclose(np.asarray(character.limits.centre), want, atol=1e-12)
        statures.append(float(character.body.stature_m))
    assert np.ptp(statures) > 1e-3, statures  # each frame's own
    rest, _ = ax.load_bvh(path, reference_frame="rest")
    assert rest.limits.centre is None
    with pytest.raises(ValueError, match="reference_frame must be 'rest' or a frame index below"):
        ax.load_bvh(path, reference_frame=10_000)


@pytest.mark.parametrize("path", [("cmu-iclone", "002_01.bvh"), ("bandai", "dataset-2_walk_normal_001.bvh"),
                                  ("bandai", "dataset-2_walk-turn-left_feminine_001.bvh")])
def test_stature_and_head_follow_the_body_not_a_zero_length_end_site(tmp_path, path):
    """The stature and the head's size fit human proportions on every rig family: stature over leg
    length (hip to ankle) 1.7-2.0 (Drillis-Contini give 1 / (0.530 - 0.039) = 2.04 to the ankle
    joint; these rigs' legs, measured to theirs, give 1.78-1.87) and head radius 4-7 % of the
    stature. The Bandai takes close the head with a zero-length End Site, which had been taken for
    the vertex (stature 1.36 m, head radius 2.4 cm: every threat three times too big for it).
    Given a head End Site a real distance up, the vertex is that End Site, to 1e-9 m."""
    from scipy.spatial.transform import Rotation

    from anticipax._src.body import Reference
    from anticipax._src.kinematics import fk_transforms
    from anticipax._src.motion import sample

    character, motion = ax.load_bvh(shared_path(*path))
    rig, skel = character.rig, character.skeleton
    ref = Reference(skel)
    leg = np.mean([np.linalg.norm(ref.p[rig.thighs[s]] - ref.p[rig.shins[s]])
                   + np.linalg.norm(ref.p[rig.shins[s]] - ref.p[rig.feet[s]]) for s in range(2)])
    H = float(character.body.stature_m)
    assert 1.7 <= H / leg <= 2.0, (H, leg)
    assert 0.04 <= float(character.body.head_radius_m) / H <= 0.07, (float(character.body.head_radius_m), H)
    if path[0] != "bandai":
        return
    # the same file with the head's End Site 20 cm straight above the joint in the frame the body
    # is measured in (frame 0): that End Site is the vertex
    q0, _ = fk_transforms(character, sample(motion, 0.0))
    up = Rotation.from_quat(np.asarray(q0[rig.head])[[1, 2, 3, 0]]).inv().apply([0.0, 0.2, 0.0])  # head's frame
    lines = open(shared_path(*path)).read().splitlines()
    k = next(i for i, s in enumerate(lines) if s.strip() == f"JOINT {skel.names[rig.head]}")
    e = next(i for i in range(k, len(lines)) if lines[i].strip() == "End Site") + 2
    assert lines[e].strip() == "OFFSET 0.0 0.0 0.0"
    lines[e] = "\t" + "OFFSET " + " ".join(f"{100.0 * x:.9f}" for x in up)  # the file is in centimetres
    (tmp_path / "top.bvh").write_text("\n".join(lines) + "\n")
    topped, _ = ax.load_bvh(tmp_path / "top.bvh")
    np.testing.assert_allclose(np.asarray(topped.body.head_top_local_m), up, atol=1e-9)
