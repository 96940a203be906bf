"""Rig detection across naming families, custom mappings and the missing-roles error; the de Leva
body against the table it comes from."""

import numpy as np
import pytest

import anticipax as ax
from anticipax._src.body import DE_LEVA_MALE


def _chain_skeleton(spec):
    """Skeleton from (name, parent name, offset) triples; rest pose: standing, Y up, facing +Z."""
    names = [n for n, _, _ in spec]
    parents = [names.index(p) if p else -1 for _, p, _ in spec]
    return ax.make_skeleton(names, parents, [o for _, _, o in spec])


def _humanoid(fmt):
    """A standing humanoid in metres named by ``fmt`` (a dict role-stem -> name template)."""
    spec = [(fmt["pelvis"], None, (0, 1.0, 0))]
    prev = fmt["pelvis"]
    for i, s in enumerate(fmt["spine"]):
        spec.append((s, prev, (0, 0.12, 0)))
        prev = s
    spec.append((fmt["neck"], prev, (0, 0.15, 0)))
    spec.append((fmt["head"], fmt["neck"], (0, 0.1, 0)))
    for side, sign in (("left", 1), ("right", -1)):
        g = lambda k: fmt[k].format(side=side, Side=side.capitalize(), s=side[0], S=side[0].upper())
        spec += [
            (g("clavicle"), prev, (sign * 0.03, 0.1, 0)), (g("upper_arm"), g("clavicle"), (sign * 0.15, 0, 0)),
            (g("forearm"), g("upper_arm"), (sign * 0.28, 0, 0)), (g("hand"), g("forearm"), (sign * 0.25, 0, 0)),
            (g("thigh"), fmt["pelvis"], (sign * 0.09, -0.05, 0)), (g("shin"), g("thigh"), (0, -0.42, 0)),
            (g("foot"), g("shin"), (0, -0.42, 0)), (g("toe"), g("foot"), (0, -0.07, 0.13)),
        ]
    return _chain_skeleton(spec)


FAMILIES = {
    "cmu-bvh": dict(pelvis="Hips", spine=["LowerBack", "Spine", "Spine1"], neck="Neck", head="Head",
                    clavicle="{Side}Shoulder", upper_arm="{Side}Arm", forearm="{Side}ForeArm", hand="{Side}Hand",
                    thigh="{Side}UpLeg", shin="{Side}Leg", foot="{Side}Foot", toe="{Side}ToeBase"),
    "mixamo": dict(pelvis="mixamorig:Hips", spine=["mixamorig:Spine", "mixamorig:Spine1", "mixamorig:Spine2"],
                   neck="mixamorig:Neck", head="mixamorig:Head", clavicle="mixamorig:{Side}Shoulder",
                   upper_arm="mixamorig:{Side}Arm", forearm="mixamorig:{Side}ForeArm", hand="mixamorig:{Side}Hand",
                   thigh="mixamorig:{Side}UpLeg", shin="mixamorig:{Side}Leg", foot="mixamorig:{Side}Foot",
                   toe="mixamorig:{Side}ToeBase"),
    "cmu-amc": dict(pelvis="root", spine=["lowerback", "upperback", "thorax"], neck="lowerneck", head="head",
                    clavicle="{s}clavicle", upper_arm="{s}humerus", forearm="{s}radius", hand="{s}wrist",
                    thigh="{s}femur", shin="{s}tibia", foot="{s}foot", toe="{s}toes"),
    "character-creator": dict(pelvis="CC_Base_Hip", spine=["CC_Base_Waist", "CC_Base_Spine01", "CC_Base_Spine02"],
                              neck="CC_Base_NeckTwist01", head="CC_Base_Head", clavicle="CC_Base_{S}_Clavicle",
                              upper_arm="CC_Base_{S}_Upperarm", forearm="CC_Base_{S}_Forearm", hand="CC_Base_{S}_Hand",
                              thigh="CC_Base_{S}_Thigh", shin="CC_Base_{S}_Calf", foot="CC_Base_{S}_Foot",
                              toe="CC_Base_{S}_ToeBase"),
}


@pytest.mark.parametrize("family", sorted(FAMILIES))
def test_families_are_detected(family):
    fmt = FAMILIES[family]
    skel = _humanoid(fmt)
    rig = ax.detect_rig(skel.names, skel.parents)
    assert rig.family == ("cmu-bvh" if family == "mixamo" else family)
    roles = rig.as_dict(skel.names)
    assert roles["pelvis"] == fmt["pelvis"] and roles["spine"] == tuple(fmt["spine"])
    assert roles["left_hand"] == fmt["hand"].format(Side="Left", s="l", S="L")
    assert roles["right_foot"] == fmt["foot"].format(Side="Right", s="r", S="R")
    assert roles["left_toe"] == fmt["toe"].format(Side="Left", s="l", S="L")


def test_deepmimic_roles(default_character):
    character, _ = default_character
    roles = character.rig.as_dict(character.joint_names)
    assert roles["head"] == roles["neck"] == "neck"
    assert roles["left_clavicle"] is None and roles["right_shin"] == "right_knee"


def test_custom_mapping_and_missing_roles():
    skel = _humanoid(dict(FAMILIES["cmu-bvh"], pelvis="bone_pelvis", neck="bone_neck"))
    with pytest.raises(ax.RigError) as e:
        ax.detect_rig(skel.names, skel.parents)
    assert "pelvis" in str(e.value) and "neck" in str(e.value) and "rig=" in str(e.value)
    mapping = {"pelvis": "bone_pelvis", "spine": ["LowerBack", "Spine", "Spine1"], "neck": "bone_neck", "head": "Head"}
    for side in ("Left", "Right"):
        s = side.lower()
        mapping.update({f"{s}_upper_arm": f"{side}Arm", f"{s}_forearm": f"{side}ForeArm", f"{s}_hand": f"{side}Hand",
                        f"{s}_thigh": f"{side}UpLeg", f"{s}_shin": f"{side}Leg", f"{s}_foot": f"{side}Foot"})
    rig = ax.detect_rig(skel.names, skel.parents, mapping=mapping)
    assert rig.family == "custom" and skel.names[rig.pelvis] == "bone_pelvis" and rig.clavicles == (-1, -1)
    with pytest.raises(ax.RigError, match="missing required roles: left_hand"):
        ax.detect_rig(skel.names, skel.parents, mapping={k: v for k, v in mapping.items() if k != "left_hand"})
    with pytest.raises(ax.RigError, match="names joint 'Nope'"):
        ax.detect_rig(skel.names, skel.parents, mapping=dict(mapping, head="Nope"))
    with pytest.raises(ax.RigError, match="not an ancestor"):
        ax.detect_rig(skel.names, skel.parents, mapping=dict(mapping, left_hand="RightHand"))


def test_de_leva_body_follows_the_table():
    skel = _humanoid(FAMILIES["cmu-bvh"])
    character = ax.make_character(skel, body_mass_kg=80.0)
    b = character.body
    assert abs(b.total_mass_kg - 80.0) < 1e-9  # the table sums to 100 %
    idx = {n: i for i, n in enumerate(skel.names)}
    for role, name, key in (("thigh", "LeftUpLeg", "thigh"), ("forearm", "RightForeArm", "forearm"), ("shin", "LeftLeg", "shank")):
        j = idx[name]
        assert abs(float(b.masses_kg[j]) - 0.8 * DE_LEVA_MALE[key][0]) < 1e-9
        child = skel.children(j)[0]
        seg = np.asarray(skel.offsets_m)[child]
        np.testing.assert_allclose(np.asarray(b.com_local_m)[j], DE_LEVA_MALE[key][1] / 100 * seg, atol=1e-12)
        L = np.linalg.norm(seg)
        r_long = DE_LEVA_MALE[key][4] / 100 * L
        u = seg / L
        assert abs(u @ np.asarray(b.inertia_local)[j] @ u - float(b.masses_kg[j]) * r_long**2) < 1e-12
    assert float(b.masses_kg[idx["LeftToeBase"]]) == 0.0 and float(b.masses_kg[idx["LeftShoulder"]]) == 0.0
    # standing straight, 1.0 m hips: COM above the hips' level minus a bit, between the feet
    c = np.asarray(ax.com(character, ax.Pose(np.asarray(skel.offsets_m)[0], np.tile([1.0, 0, 0, 0], (skel.num_joints, 1)))))
    assert abs(c[0]) < 1e-9 and 0.9 < c[1] < 1.2
    assert 1.7 < b.stature_m < 1.95
    with pytest.raises(ValueError, match="body_mass_kg must be a positive number"):
        ax.make_character(skel, body_mass_kg=-3)
