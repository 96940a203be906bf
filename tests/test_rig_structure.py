"""Roles from the skeleton's structure: every rig of ../shared/data, renamed into the naming
conventions users' files come in (and into opaque names), resolves to the same roles as the
original without a mapping; BVH names may hold spaces; ``anticipax rig`` shows and writes them; a
helper root that does not carry the travel (the hips do) halts and resumes as the pelvis does."""

import json
import re
import subprocess
import sys

import numpy as np
import pytest

import anticipax as ax

import reference
from conftest import shared_path

SIDE = {0: ("L", "l", "left", "Left"), 1: ("R", "r", "right", "Right")}

#: role name -> joint name in a convention; ``{S}`` is the side's letter, ``{s}`` lower case,
#: ``{side}`` the word, ``{Side}`` capitalised; ``{n}`` a spine joint's number from 1.
CONVENTIONS = {
    "unity": {"pelvis": "Hips", "spine": "Spine{n}", "neck": "Neck", "head": "Head", "clavicle": "Shoulder_{S}",
              "upper_arm": "UpperArm_{S}", "forearm": "LowerArm_{S}", "hand": "Hand_{S}", "thigh": "UpperLeg_{S}",
              "shin": "LowerLeg_{S}", "foot": "Foot_{S}", "toe": "Toes_{S}"},
    "blender": {"pelvis": "pelvis", "spine": "spine.00{n}", "neck": "neck", "head": "head", "clavicle": "shoulder.{S}",
                "upper_arm": "upper_arm.{S}", "forearm": "forearm.{S}", "hand": "hand.{S}", "thigh": "thigh.{S}",
                "shin": "shin.{S}", "foot": "foot.{S}", "toe": "toe.{S}"},
    # SMPL calls the upper arm "shoulder" and the toe "foot"
    "smpl": {"pelvis": "pelvis", "spine": "spine{n}", "neck": "neck", "head": "head", "clavicle": "{side}_collar",
             "upper_arm": "{side}_shoulder", "forearm": "{side}_elbow", "hand": "{side}_wrist", "thigh": "{side}_hip",
             "shin": "{side}_knee", "foot": "{side}_ankle", "toe": "{side}_foot"},
    # 3ds Max's Biped: names with spaces
    "3dsmax": {"pelvis": "Bip01 Pelvis", "spine": "Bip01 Spine{n}", "neck": "Bip01 Neck", "head": "Bip01 Head",
               "clavicle": "Bip01 {S} Clavicle", "upper_arm": "Bip01 {S} UpperArm", "forearm": "Bip01 {S} Forearm",
               "hand": "Bip01 {S} Hand", "thigh": "Bip01 {S} Thigh", "shin": "Bip01 {S} Calf",
               "foot": "Bip01 {S} Foot", "toe": "Bip01 {S} Toe0"},
    "unreal": {"pelvis": "pelvis", "spine": "spine_0{n}", "neck": "neck_01", "head": "head", "clavicle": "clavicle_{s}",
               "upper_arm": "upperarm_{s}", "forearm": "lowerarm_{s}", "hand": "hand_{s}", "thigh": "thigh_{s}",
               "shin": "calf_{s}", "foot": "foot_{s}", "toe": "ball_{s}"},
    "mixamo": {"pelvis": "mixamorig:Hips", "spine": "mixamorig:Spine{n}", "neck": "mixamorig:Neck",
               "head": "mixamorig:Head", "clavicle": "mixamorig:{Side}Shoulder", "upper_arm": "mixamorig:{Side}Arm",
               "forearm": "mixamorig:{Side}ForeArm", "hand": "mixamorig:{Side}Hand",
               "thigh": "mixamorig:{Side}UpLeg", "shin": "mixamorig:{Side}Leg", "foot": "mixamorig:{Side}Foot",
               "toe": "mixamorig:{Side}ToeBase"},
    "opaque": {},
}


def _new_names(character, convention: str) -> list[str]:
    """Every joint's name in ``convention``: role joints by the table, the others opaque."""
    rig, names = character.rig, list(character.skeleton.names)
    table = CONVENTIONS[convention]
    out = [f"bone{j:03d}" for j in range(len(names))]
    if not table:
        return out
    for n, j in enumerate(rig.spine, 1):
        out[j] = table["spine"].format(n=n)
    for role in ("pelvis", "neck", "head"):
        out[rig.role(role)] = table[role]
    for s in range(2):
        S, lower, word, cap = SIDE[s]
        for limb in ("clavicle", "upper_arm", "forearm", "hand", "thigh", "shin", "foot", "toe"):
            j = rig.role(f"{('left', 'right')[s]}_{limb}")
            if j >= 0:
                out[j] = table[limb].format(S=S, s=lower, side=word, Side=cap)
    if rig.neck == rig.head:  # humanoid3d: one joint is both
        out[rig.head] = table["head"]
    assert len(set(out)) == len(out)
    return out


def _renamed(path, character, convention, out):
    new = _new_names(character, convention)
    old = list(character.skeleton.names)
    lines, k = [], 0
    for line in path.read_text().splitlines():
        m = re.match(r"^(\s*)(ROOT|JOINT)\s+(.*?)\s*$", line)
        if m:
            assert m.group(3) == old[k]
            line = f"{m.group(1)}{m.group(2)} {new[k]}"
            k += 1
        lines.append(line)
    assert k == len(old)
    out.write_text("\n".join(lines) + "\n")
    return out



@pytest.fixture(scope="module", params=["cmu-iclone", "bandai", "humanoid3d"])
def original(request, tmp_path_factory):
    if request.param == "humanoid3d":
        character, clip = ax.load_default()
        path = tmp_path_factory.mktemp("h3d") / "humanoid3d.bvh"
        ax.save_bvh(path, character, clip)
    else:
        path = {"cmu-iclone": shared_path("cmu-iclone", "002_01.bvh"),
                "bandai": shared_path("bandai", "dataset-2_walk_normal_001.bvh")}[request.param]
    character, _ = ax.load_bvh(path)
    return path, character


@pytest.mark.parametrize("convention", sorted(CONVENTIONS))
def test_renamed_rigs_resolve_to_the_same_roles(original, convention, tmp_path):
    """The roles of the original (every joint index, every side) come back on the renamed copy."""
    path, character = original
    renamed = _renamed(path, character, convention, tmp_path / f"{convention}.bvh")
    copy, _ = ax.load_bvh(renamed)
    assert copy.skeleton.names == tuple(_new_names(character, convention))
    assert copy.rig.as_index_dict() == character.rig.as_index_dict(), (copy.rig.family, convention)


def test_structure_agrees_with_the_naming_families(original):
    """Where a naming family resolves the rig, the structure alone resolves it the same."""
    path, character = original
    _, clip = ax.load_bvh(path)
    q, p, e = character.skeleton.world_np(np.asarray(clip.rotations[0]), np.asarray(clip.root_positions[0]), None)
    sk = character.skeleton
    rig = ax.rig_from_structure(sk.names, sk.parents, p, sk.end_site_parents, e)
    assert rig.as_index_dict() == character.rig.as_index_dict()


def test_names_are_hints_the_pose_decides_the_sides(original, tmp_path):
    """A copy whose names say left for the right side (and whose naming no family knows) is
    sided by its pose: the roles are the original's."""
    path, character = original
    names = _new_names(character, "unreal")
    swapped = [re.sub(r"_(l|r)$", lambda m: "_r" if m.group(1) == "l" else "_l", n) for n in names]
    old = list(character.skeleton.names)
    text = path.read_text()
    lines, k = [], 0
    for line in text.splitlines():
        m = re.match(r"^(\s*)(ROOT|JOINT)\s+(.*?)\s*$", line)
        if m:
            line = f"{m.group(1)}{m.group(2)} {swapped[k]}"
            k += 1
        lines.append(line)
    out = tmp_path / "swapped.bvh"
    out.write_text("\n".join(lines) + "\n")
    copy, _ = ax.load_bvh(out)
    assert copy.rig.family == "structure"
    assert copy.rig.as_index_dict() == character.rig.as_index_dict()
    assert old  # the original names are not needed


def test_names_with_spaces_round_trip(tmp_path):
    """A 3ds Max name with spaces is read whole, written back and read again."""
    character, clip = ax.load_default()
    path = tmp_path / "h3d.bvh"
    ax.save_bvh(path, character, clip)
    spaced = _renamed(path, ax.load_bvh(path)[0], "3dsmax", tmp_path / "spaced.bvh")
    c1, m1 = ax.load_bvh(spaced)
    assert "Bip01 L UpperArm" in c1.skeleton.names
    ax.save_bvh(tmp_path / "again.bvh", c1, m1)
    c2, m2 = ax.load_bvh(tmp_path / "again.bvh")
    assert c2.skeleton.names == c1.skeleton.names
    np.testing.assert_allclose(np.asarray(ax.fk(c2, m2)), np.asarray(ax.fk(c1, m1)), atol=1e-5)


def test_rig_command_prints_draws_and_writes_a_rig_file_that_loads(tmp_path):
    bvh = shared_path("bandai", "dataset-2_walk_normal_001.bvh")
    run = subprocess.run([sys.executable, "-m", "anticipax", "rig", str(bvh), "--write", str(tmp_path / "rig.json"),
                          "--png", str(tmp_path / "rig.png")], capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr
    assert "left_upper_arm   UpperArm_L" in run.stdout
    assert (tmp_path / "rig.png").stat().st_size > 10_000
    mapping = json.loads((tmp_path / "rig.json").read_text())
    assert mapping["left_forearm"] == "LowerArm_L" and mapping["spine"] == ["Spine", "Chest"]
    c0, _ = ax.load_bvh(bvh)
    c1, _ = ax.load_bvh(bvh, rig=tmp_path / "rig.json")
    assert c1.rig.family == "custom" and c1.rig.as_index_dict() == c0.rig.as_index_dict()


def test_a_bad_rig_file_is_named(tmp_path):
    bad = tmp_path / "rig.json"
    bad.write_text('{"pelvis": 3}')
    with pytest.raises(ValueError, match=r"rig\.json: role 'pelvis' must name a joint"):
        ax.load_bvh(shared_path("bandai", "dataset-2_walk_normal_001.bvh"), rig=bad)


def test_where_the_hips_carry_the_travel_the_character_halts_and_resumes_where_it_stands():
    """The Bandai takes' root is a ground-level helper that never moves; the hips' position
    channels carry the walk. ``ax.halt`` stops the pelvis (not the motionless root), and after a
    response the clip resumes behind its clock, its hips' travel with its rotations, from where
    the character stands. Against numpy forward kinematics and sampling (tests/reference.py);
    float32, positions to 0.1 mm. Before the halt measured the travel on the root, the halted clip
    walked on (threats aimed at it led the stopping character), and the resumed clip's hips ran
    on the clip's clock while its legs were delayed: a 0.65 m ground shift made up for it."""
    character, clip = ax.load_bvh(shared_path("bandai", "dataset-2_walk_normal_001.bvh"))
    pelvis = character.rig.pelvis
    assert pelvis != 0 and np.ptp(np.asarray(clip.root_positions)) == 0.0 and clip.translations is not None
    dt, t0, over = float(clip.frame_time_s), 1.0, 0.3
    t = np.arange(clip.num_frames) * dt
    path = lambda m: reference.motion_fk(character, m)[1][:, pelvis]
    p_clip, p_halt = path(clip), path(ax.halt(character, clip, t0, over))
    stopped = t >= t0 + over
    assert np.linalg.norm(p_clip[-1, [0, 2]] - p_clip[stopped][0, [0, 2]]) > 3.0  # the clip walks on
    np.testing.assert_allclose(p_halt[t <= t0], p_clip[t <= t0], rtol=0, atol=1e-6)
    np.testing.assert_allclose(p_halt[stopped][:, [0, 2]], np.broadcast_to(p_halt[stopped][0, [0, 2]], (stopped.sum(), 2)),
                               rtol=0, atol=1e-4)
    np.testing.assert_allclose(p_halt[:, 1], p_clip[:, 1], rtol=0, atol=1e-6)  # the pelvis keeps its height

    threat = ax.aimed_threat(character, clip, direction=40.0, target="chest", speed_mps=8.0, radius_m=0.1,
                             mass_kg=1.0, appear_time_s=t0, flight_s=0.5, elevation_deg=10.0)
    r = ax.respond(character, clip, threat)
    delay, shift = float(r.resume_delay_s), np.asarray(r.root_shift_m, np.float64)
    assert bool(r.timeline.active) and delay > 0.3
    assert np.linalg.norm(shift) < 0.05, shift  # the halted clip resumes where the character stands
    back = np.flatnonzero(t >= float(r.timeline.end_s) + 1e-6)
    assert back.size > 60
    root, rot, tr = reference.sample(clip, t[back] - delay)
    want = reference.fk(character.skeleton, root + shift, rot, tr)[1]
    got = reference.motion_fk(character, r.motion, frames=back)[1]
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-4)
