"""DeepMimic humanoid3d: pybullet's URDF against the character file, every clip, and COM against an
independent scipy FK and mass-weighted sum."""

import json
import os

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import anticipax as ax
from anticipax._src.data import pybullet_data_path

from conftest import shared_path


def test_every_clip_in_pybullet_data_loads(default_character):
    character, _ = default_character
    clips = ax.default_clips()
    assert {"walk", "run", "punch", "kick", "jump", "backflip"} <= set(clips)
    for clip in clips:
        c, m = ax.load_default(clip)
        assert m.num_frames > 10 and 15 <= m.fps <= 121
        q = np.asarray(m.rotations)
        np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-12)
        p = np.asarray(ax.fk(c, m))
        assert np.all(np.isfinite(p))


def test_urdf_matches_character_file():
    """pybullet's URDF (x0.25) and DeepMimic's humanoid3d.txt describe the same character."""
    urdf, _ = ax.load_default()
    txt = ax.load_deepmimic_character(shared_path("deepmimic", "humanoid3d.txt"))
    assert urdf.joint_names == txt.joint_names
    assert urdf.skeleton.parents == txt.skeleton.parents
    assert urdf.skeleton.joint_types == txt.skeleton.joint_types
    np.testing.assert_allclose(np.asarray(urdf.skeleton.offsets_m), np.asarray(txt.skeleton.offsets_m), atol=1e-6)
    np.testing.assert_allclose(np.asarray(urdf.body.masses_kg), np.asarray(txt.body.masses_kg), atol=1e-12)
    np.testing.assert_allclose(np.asarray(urdf.body.com_local_m), np.asarray(txt.body.com_local_m), atol=1e-6)
    np.testing.assert_allclose(np.asarray(urdf.body.inertia_local), np.asarray(txt.body.inertia_local), atol=1e-9)
    # the embedded limit table is the character file's, figure for figure
    np.testing.assert_array_equal(np.asarray(urdf.limits.lo), np.asarray(txt.limits.lo))
    np.testing.assert_array_equal(np.asarray(urdf.limits.hi), np.asarray(txt.limits.hi))
    np.testing.assert_array_equal(np.asarray(urdf.limits.torque_nm), np.asarray(txt.limits.torque_nm))
    assert abs(urdf.body.total_mass_kg - 45.0) < 1e-9
    assert abs(urdf.body.stature_m - txt.body.stature_m) < 1e-6
    assert 1.55 < urdf.body.stature_m < 1.7


def _scipy_fk(doc_joints, frame):
    """Independent humanoid3d FK straight from the character JSON and one clip frame."""
    rot = {}
    pos = {}
    col = 8
    root_q = frame[4:8]
    for jd in doc_joints:
        n, p = jd["Name"], jd["Parent"]
        if p < 0:
            R = Rotation.from_quat(root_q, scalar_first=True)
            rot[n], pos[n] = R, np.array(frame[1:4])
            continue
        t = jd["Type"]
        if t == "spherical":
            R_local = Rotation.from_quat(frame[col : col + 4], scalar_first=True)
            col += 4
        elif t == "revolute":
            R_local = Rotation.from_rotvec([0, 0, frame[col]])
            col += 1
        else:
            R_local = Rotation.identity()
        parent = doc_joints[p]["Name"]
        pos[n] = pos[parent] + rot[parent].apply([jd["AttachX"], jd["AttachY"], jd["AttachZ"]])
        rot[n] = rot[parent] * R_local
    return rot, pos


@pytest.mark.parametrize("clip", ["walk", "punch", "backflip"])
def test_fk_and_com_match_independent_computation(clip):
    character, motion = ax.load_default(clip)
    with open(shared_path("deepmimic", "humanoid3d.txt")) as f:
        doc = json.load(f)
    with open(os.path.join(pybullet_data_path(), "data", "motions", f"humanoid3d_{clip}.txt")) as f:
        frames = json.load(f)["Frames"]
    bodies = {b["Name"]: b for b in doc["BodyDefs"]}
    ours_p = np.asarray(ax.fk(character, motion))
    ours_c = np.asarray(ax.com(character, motion))
    names = character.joint_names
    for i in range(0, len(frames), 5):
        rot, pos = _scipy_fk(doc["Skeleton"]["Joints"], frames[i])
        np.testing.assert_allclose(ours_p[i], np.array([pos[n] for n in names]), atol=1e-9)
        m = np.array([bodies[n]["Mass"] for n in names])
        c = np.array([pos[n] + rot[n].apply([bodies[n]["AttachX"], bodies[n]["AttachY"], bodies[n]["AttachZ"]]) for n in names])
        np.testing.assert_allclose(ours_c[i], (m[:, None] * c).sum(0) / m.sum(), atol=1e-9)


def test_uneven_keys_are_resampled(tmp_path, default_character):
    """humanoid3d_roll has one key lasting two frames: it is resampled to the median rate, and a
    clip with every other key dropped resamples back onto the original within slerp's error."""
    c, roll = ax.load_default("roll")
    assert abs(roll.frame_time_s - 0.016666) < 1e-9 and roll.num_frames == 122
    character, walk = default_character
    good = json.load(open(os.path.join(pybullet_data_path(), "data", "motions", "humanoid3d_walk.txt")))
    frames = [list(f) for f in good["Frames"]]
    frames[10][0] *= 2
    del frames[11]
    p = tmp_path / "dropped.txt"
    p.write_text(json.dumps(dict(good, Frames=frames)))
    m = ax.load_deepmimic_motion(p, character)
    assert m.num_frames == walk.num_frames
    np.testing.assert_allclose(np.asarray(m.rotations)[[5, 20]], np.asarray(walk.rotations)[[5, 20]], atol=1e-12)
    gap = np.asarray(ax.fk(character, m))[11] - np.asarray(ax.fk(character, walk))[11]
    assert np.abs(gap).max() < 0.03  # the interpolated frame stays within 3 cm of the dropped one


def test_clip_errors_name_the_frame(tmp_path, default_character):
    character, _ = default_character
    good = json.load(open(os.path.join(pybullet_data_path(), "data", "motions", "humanoid3d_walk.txt")))
    bad = dict(good, Frames=[list(f) for f in good["Frames"]])
    bad["Frames"][3] = bad["Frames"][3][:-1]
    p = tmp_path / "short.txt"
    p.write_text(json.dumps(bad))
    with pytest.raises(ax.DeepMimicError, match="frame 3 has 43 numbers; expected 44"):
        ax.load_deepmimic_motion(p, character)
    bad = dict(good, Frames=[list(f) for f in good["Frames"]])
    bad["Frames"][5][10] = float("nan")
    p.write_text(json.dumps(bad).replace("NaN", "NaN"))
    with pytest.raises(ax.DeepMimicError, match="frame 5, number 10 is not finite"):
        ax.load_deepmimic_motion(p, character)
    bad = dict(good, Frames=[list(f) for f in good["Frames"]])
    bad["Frames"][7][0] = -0.05
    p.write_text(json.dumps(bad))
    with pytest.raises(ax.DeepMimicError, match="frame 7 lasts -0.05 s"):
        ax.load_deepmimic_motion(p, character)
    p.write_text("{not json")
    with pytest.raises(ax.DeepMimicError, match="line 1: not valid JSON"):
        ax.load_deepmimic_motion(p, character)
    with pytest.raises(ValueError, match="no humanoid3d clip named 'moonwalk'"):
        ax.load_default("moonwalk")
