"""DeepMimic characters and clips: ``humanoid3d`` as its JSON character file or pybullet's URDF,
and the 44-number-per-frame motion files.

DeepMimic's frame (Peng et al. 2018): Y up, metres, the character faces +X with its right side to
+Z. Clip frames are ``[duration, root position (3), root rotation wxyz (4), then per joint in
skeleton order a wxyz quaternion (4) for spherical joints or one angle (radians) for revolute
ones]``; fixed joints (the wrists) have no entry.

pybullet ships the same character as ``pybullet_data/humanoid/humanoid.urdf`` drawn four times
larger (pybullet's DeepMimic environment loads it with ``globalScaling=0.25``); this loader applies
that factor. The URDF has masses and collision shapes but no spherical-joint limits; those are the
figures of ``humanoid3d.txt`` (xbpeng/DeepMimic, MIT licence), kept in :data:`HUMANOID3D_LIMITS`.
"""

from __future__ import annotations

import json
import os
import xml.etree.ElementTree as ET

import numpy as np

from ..body import Body, make_shapes, rest_frame, shape_inertia
from ..quaternion import slerp_np
from ..character import Character, make_character
from ..limits import JointLimits
from ..motion import Motion
from ..rig import detect_rig
from ..skeleton import make_skeleton

__all__ = ["load_deepmimic_character", "load_humanoid_urdf", "load_deepmimic_motion", "HUMANOID3D_LIMITS",
           "DeepMimicError"]

#: humanoid3d.txt joint limits (LimLow0..2, LimHigh0..2, radians, per local axis) and TorqueLim (N m).
HUMANOID3D_LIMITS = {
    "chest": ((-1.2, -1.2, -1.2), (1.2, 1.2, 1.2), 200.0),
    "neck": ((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0), 50.0),
    "right_hip": ((-1.2, -1.0, -1.57), (1.2, 1.0, 2.57), 200.0),
    "right_knee": ((-3.14,), (0.0,), 150.0),
    "right_ankle": ((-1.0, -1.0, -1.57), (1.0, 1.0, 1.57), 90.0),
    "right_shoulder": ((-3.14, -1.5, -0.7), (0.5, 1.5, 3.14), 100.0),
    "right_elbow": ((0.0,), (3.14,), 60.0),
    "left_hip": ((-1.2, -1.0, -1.57), (1.2, 1.0, 2.57), 200.0),
    "left_knee": ((-3.14,), (0.0,), 150.0),
    "left_ankle": ((-1.0, -1.0, -1.57), (1.0, 1.0, 1.57), 90.0),
    "left_shoulder": ((-0.5, -1.5, -0.7), (3.14, 1.5, 3.14), 100.0),
    "left_elbow": ((0.0,), (3.14,), 60.0),
}

URDF_SCALE = 0.25
_ROT3 = ("Zrotation", "Yrotation", "Xrotation")
_ROOT6 = ("Xposition", "Yposition", "Zposition") + _ROT3


class DeepMimicError(ValueError):
    """A DeepMimic character, URDF or clip that cannot be read (names the file and the field)."""


def _limits_from_table(names, joint_types, hinge_axes, table, source) -> JointLimits:
    J = len(names)
    lo, hi = np.full((J, 3), -np.pi), np.full((J, 3), np.pi)
    torque = np.full(J, np.nan)
    for j, n in enumerate(names):
        if joint_types[j] == "fixed":
            lo[j] = hi[j] = 0.0
        if n not in table:
            continue
        l, h, t = table[n]
        torque[j] = t
        if joint_types[j] == "hinge":
            ax = int(np.argmax(np.abs(hinge_axes[j])))
            lo[j], hi[j] = -np.pi, np.pi
            lo[j, ax], hi[j, ax] = l[0], h[0]
        else:
            lo[j], hi[j] = l, h
    return JointLimits(lo, hi, torque, source)


def _end_sites(names, body_shapes):
    """End Sites for BVH export: head top above the neck, hand and toe tips from the shapes."""
    parents, offs = [], []
    for j, n in enumerate(names):
        shape, size, c = body_shapes.get(n, (None, None, None))
        if n == "neck" and shape == "sphere":
            parents.append(j)
            offs.append((0.0, c[1] + size[0], 0.0))
        elif n.endswith("wrist") and shape == "sphere":
            parents.append(j)
            offs.append((0.0, -size[0], 0.0))
        elif n.endswith("ankle") and shape == "box":
            parents.append(j)
            offs.append((c[0] + size[0] / 2, c[1] - size[1] / 2, 0.0))
    return parents, offs


def _body(names, masses, coms, shapes, source) -> tuple[Body, list, list]:
    J = len(names)
    inertia = np.zeros((J, 3, 3))
    for j, n in enumerate(names):
        shape, size, _ = shapes.get(n, (None, None, None))
        if shape is not None and masses[j] > 0:
            inertia[j] = shape_inertia(shape, masses[j], size)
    contacts = []
    for side in ("left", "right"):
        shape, size, c = shapes[f"{side}_ankle"]
        if shape != "box":
            raise DeepMimicError(f"{source}: the {side}_ankle body must be a box to give sole points, got {shape}")
        hx, hy, hz = np.asarray(size) / 2
        contacts.append([(c[0] + a * hx, c[1] - hy, c[2] + b * hz) for a in (-1, 1) for b in (-1, 1)])
    contacts = np.array(contacts)
    neck_shape, neck_size, neck_c = shapes["neck"]
    head_r = float(neck_size[0]) if neck_shape == "sphere" else 0.1
    ep, eo = _end_sites(names, shapes)
    tip = {names[p]: np.asarray(o, float) for p, o in zip(ep, eo)}
    table = make_shapes([(names.index(n), k, c, sz, None) for n, (k, sz, c) in shapes.items() if k is not None], source)
    body = Body(np.asarray(masses, float), np.asarray(coms, float), inertia, contacts, tip["neck"],
                np.array([tip["left_wrist"], tip["right_wrist"]]), np.asarray(0.0), np.asarray(head_r, np.float64), source, table)
    return body, ep, eo


def _finish(names, parents, offsets, joint_types, hinge_axes, body, end_parents, end_offsets, limits, name):
    channels = [(_ROOT6 if j == 0 else _ROT3) for j in range(len(names))]
    skel = make_skeleton(names, parents, offsets, channels, joint_types, end_parents, end_offsets, hinge_axes)
    rig = detect_rig(skel.names, skel.parents)
    # stature: the rest pose stands; head sphere top to the soles
    pos = skel.rest_positions_np()
    up, _, _ = rest_frame(pos, rig)
    sole = min(float(((pos[rig.feet[s]] + body.foot_contacts_local_m[s]) @ up).min()) for s in range(2))
    top = max(pos[e_p] @ up + np.asarray(e_o) @ up for e_p, e_o in zip(end_parents, end_offsets))
    body = Body(body.masses_kg, body.com_local_m, body.inertia_local, body.foot_contacts_local_m,
                body.head_top_local_m, body.hand_tips_local_m, np.asarray(top - sole, np.float64), body.head_radius_m, body.source,
                body.shapes)
    return make_character(skel, rig=rig, body=body, limits=limits, name=name)


def _read_json(path: str):
    try:
        with open(path) as f:
            return json.load(f)
    except OSError as e:
        raise DeepMimicError(f"{path}: cannot open: {e.strerror or e}") from None
    except json.JSONDecodeError as e:
        raise DeepMimicError(f"{path}, line {e.lineno}: not valid JSON: {e.msg}") from None


def load_deepmimic_character(path: str | os.PathLike) -> Character:
    """A DeepMimic character file (JSON with ``Skeleton.Joints`` and ``BodyDefs``), e.g.
    ``humanoid3d.txt``: offsets, joint types, limits, torque limits, masses and shapes.

    Arguments:
        path: the character file.

    Returns:
        The :class:`~anticipax.Character`.
    """
    path = os.fspath(path)
    doc = _read_json(path)
    try:
        joints = doc["Skeleton"]["Joints"]
        bodies = {b["Name"]: b for b in doc["BodyDefs"]}
    except (KeyError, TypeError) as e:
        raise DeepMimicError(f"{path}: missing field {e}; expected Skeleton.Joints and BodyDefs") from None
    names, parents, offsets, types, axes, masses, coms = [], [], [], [], [], [], []
    shapes: dict[str, tuple] = {}
    table = {}
    for k, jd in enumerate(joints):
        try:
            n = jd["Name"]
            t = {"none": "free", "spherical": "ball", "revolute": "hinge", "fixed": "fixed"}[jd["Type"]]
            names.append(n)
            parents.append(int(jd["Parent"]))
            offsets.append((jd["AttachX"], jd["AttachY"], jd["AttachZ"]))
            types.append(t)
            axes.append((0.0, 0.0, 1.0) if t == "hinge" else (0.0, 0.0, 0.0))
            if t == "ball":
                table[n] = ((jd["LimLow0"], jd["LimLow1"], jd["LimLow2"]), (jd["LimHigh0"], jd["LimHigh1"], jd["LimHigh2"]), float(jd["TorqueLim"]))
            elif t == "hinge":
                table[n] = ((jd["LimLow0"],), (jd["LimHigh0"],), float(jd["TorqueLim"]))
            b = bodies[n]
            masses.append(float(b["Mass"]))
            c = (b["AttachX"], b["AttachY"], b["AttachZ"])
            coms.append(c)
            p = (b["Param0"], b["Param1"], b["Param2"])
            shape = b["Shape"]
            size = {"sphere": (p[0] / 2,), "capsule": (p[0] / 2, p[1]), "box": p}.get(shape)
            shapes[n] = (shape, size, c)
        except KeyError as e:
            raise DeepMimicError(f"{path}: joint {k} ({jd.get('Name', '?')!r}): missing or unknown field {e}") from None
    body, ep, eo = _body(names, masses, coms, shapes, f"DeepMimic character file {os.path.basename(path)}")
    limits = _limits_from_table(names, types, np.array(axes), table, f"DeepMimic character file {os.path.basename(path)}")
    return _finish(names, parents, np.array(offsets), types, np.array(axes), body, ep, eo, limits,
                   os.path.splitext(os.path.basename(path))[0])


def _floats(text: str | None, n: int, where: str) -> tuple[float, ...]:
    try:
        v = tuple(float(x) for x in (text or "").split())
    except ValueError:
        v = ()
    if len(v) != n or not all(np.isfinite(v)):
        raise DeepMimicError(f"{where}: expected {n} finite numbers, got {text!r}")
    return v


def load_humanoid_urdf(path: str | os.PathLike, scale: float = URDF_SCALE) -> Character:
    """pybullet's DeepMimic humanoid URDF, scaled by ``scale`` (0.25, as pybullet loads it).

    Masses and COM offsets come from ``<inertial>``; inertias from the ``<collision>`` shapes as
    uniform solids (the file's own ``ixx = 0.1`` entries are placeholders, 0.1 kg m^2 for every
    link whatever its size); limits from :data:`HUMANOID3D_LIMITS`.

    Arguments:
        path: the URDF file.
        scale: the factor its lengths are multiplied by.

    Returns:
        The :class:`~anticipax.Character`.
    """
    path = os.fspath(path)
    try:
        with open(path, "rb") as f:
            raw = f.read()
        # pybullet's file ends in a NUL byte, which XML parsers reject
        root = ET.fromstring(raw.rstrip(b"\x00\r\n "))
    except OSError as e:
        raise DeepMimicError(f"{path}: cannot open: {e.strerror or e}") from None
    except ET.ParseError as e:
        raise DeepMimicError(f"{path}: not valid XML: {e}") from None
    links = {l.get("name"): l for l in root.findall("link")}
    joints = root.findall("joint")
    kids: dict[str, list] = {}
    for jn in joints:
        kids.setdefault(jn.find("parent").get("link"), []).append(jn)
    # the skeleton root is the link the fixed "root" joint attaches to the massless "base"
    child_links = {jn.find("child").get("link") for jn in joints}
    base = next(n for n in links if n not in child_links)
    names, parents, offsets, types, axes, masses, coms = [], [], [], [], [], [], []
    shapes: dict[str, tuple] = {}

    def add_link(link_name, parent_idx, offset, jtype, axis):
        link = links[link_name]
        where = f"{path}: link {link_name!r}"
        j = len(names)
        names.append(link_name)
        parents.append(parent_idx)
        offsets.append(offset)
        types.append(jtype)
        axes.append(axis)
        inertial = link.find("inertial")
        if inertial is None:
            masses.append(0.0)
            coms.append((0.0, 0.0, 0.0))
        else:
            masses.append(_floats(inertial.find("mass").get("value"), 1, where + " mass")[0])
            coms.append(tuple(np.array(_floats(inertial.find("origin").get("xyz"), 3, where + " inertial origin")) * scale))
        col = link.find("collision")
        if col is not None:
            c = tuple(np.array(_floats(col.find("origin").get("xyz"), 3, where + " collision origin")) * scale)
            g = col.find("geometry")[0]
            if g.tag == "sphere":
                shapes[link_name] = ("sphere", (float(g.get("radius")) * scale,), c)
            elif g.tag == "capsule":  # URDF capsules lie along z; humanoid3d rotates them onto y
                shapes[link_name] = ("capsule", (float(g.get("radius")) * scale, float(g.get("length")) * scale), c)
            elif g.tag == "box":
                shapes[link_name] = ("box", tuple(np.array(_floats(g.get("size"), 3, where + " box size")) * scale), c)
        return j

    # base --fixed--> root: the root link is the floating body. Joints are taken in file order,
    # which for humanoid3d is DeepMimic's joint order (the order of a clip's numbers).
    root_joint = kids[base][0]
    index = {root_joint.find("child").get("link"): add_link(root_joint.find("child").get("link"), -1,
                                                            (0.0, 0.0, 0.0), "free", (0.0, 0.0, 0.0))}
    for jn in joints:
        if jn is root_joint:
            continue
        parent, child = jn.find("parent").get("link"), jn.find("child").get("link")
        if parent not in index:
            raise DeepMimicError(f"{path}: joint {jn.get('name')!r} comes before its parent link {parent!r}")
        t = jn.get("type")
        jt = {"spherical": "ball", "revolute": "hinge", "continuous": "hinge", "fixed": "fixed"}.get(t)
        if jt is None:
            raise DeepMimicError(f"{path}: joint {jn.get('name')!r} has type {t!r}; expected spherical, revolute or fixed")
        org = jn.find("origin")
        off = tuple(np.array(_floats(org.get("xyz"), 3, f"{path}: joint {jn.get('name')!r} origin")) * scale)
        if any(abs(x) > 1e-9 for x in _floats(org.get("rpy") or "0 0 0", 3, f"{path}: joint rpy")):
            raise DeepMimicError(f"{path}: joint {jn.get('name')!r} has a rotated origin; not supported")
        ax_el = jn.find("axis")
        ax = _floats(ax_el.get("xyz"), 3, f"{path}: joint axis") if (jt == "hinge" and ax_el is not None) else (0.0, 0.0, 0.0)
        index[child] = add_link(child, index[parent], off, jt, ax)

    body, ep, eo = _body(names, masses, coms, shapes, f"pybullet_data {os.path.basename(path)} (x{scale:g})")
    limits = _limits_from_table(names, types, np.array(axes), HUMANOID3D_LIMITS,
                                "DeepMimic humanoid3d.txt limits (anticipax.io.deepmimic.HUMANOID3D_LIMITS)")
    return _finish(names, parents, np.array(offsets), types, np.array(axes), body, ep, eo, limits, "humanoid3d")


def load_deepmimic_motion(path: str | os.PathLike, character: Character) -> Motion:
    """A DeepMimic clip (``{"Loop": ..., "Frames": [[duration, root pos, root rot, joints...]]}``)
    for ``character``'s joint layout. The frame time is the median duration (the last frame's,
    often 0, does not count); clips with uneven keys are resampled to it.

    Arguments:
        path: the clip file.
        character: the character whose joint layout the clip uses.

    Returns:
        The :class:`~anticipax.Motion`.
    """
    path = os.fspath(path)
    doc = _read_json(path)
    frames = doc.get("Frames") if isinstance(doc, dict) else None
    if not isinstance(frames, list) or not frames:
        raise DeepMimicError(f"{path}: expected a JSON object with a non-empty 'Frames' list")
    skel = character.skeleton
    sizes = [{"free": 0, "ball": 4, "hinge": 1, "fixed": 0}[t] for t in skel.joint_types]
    width = 1 + 3 + 4 + sum(sizes)
    try:
        arr = np.array(frames, dtype=np.float64)
    except (ValueError, TypeError):
        bad = next(i for i, fr in enumerate(frames) if not isinstance(fr, list) or len(fr) != width)
        raise DeepMimicError(f"{path}: frame {bad} has {len(frames[bad]) if isinstance(frames[bad], list) else 'no'} numbers; "
                             f"expected {width} for {character.name!r}") from None
    if arr.ndim != 2 or arr.shape[1] != width:
        raise DeepMimicError(f"{path}: frames have {arr.shape[-1]} numbers; expected {width} for {character.name!r}")
    if not np.all(np.isfinite(arr)):
        i, k = np.argwhere(~np.isfinite(arr))[0]
        raise DeepMimicError(f"{path}: frame {i}, number {k} is not finite")
    dur = arr[:-1, 0] if len(arr) > 1 else arr[:, 0]
    if np.any(dur <= 0):
        i = int(np.argmax(dur <= 0))
        raise DeepMimicError(f"{path}: frame {i} lasts {dur[i]} s; every frame but the last must last a positive time")
    dt = float(np.median(dur))
    T, J = arr.shape[0], skel.num_joints
    rot = np.zeros((T, J, 4))
    rot[..., 0] = 1.0
    rot[:, 0] = arr[:, 4:8]
    col = 8
    axes = np.asarray(skel.hinge_axes)
    for j in range(1, J):
        t = skel.joint_types[j]
        if t == "ball":
            rot[:, j] = arr[:, col : col + 4]
            col += 4
        elif t == "hinge":
            a = arr[:, col]
            rot[:, j, 0] = np.cos(a / 2)
            rot[:, j, 1:] = np.sin(a / 2)[:, None] * axes[j]
            col += 1
    # real clips carry quaternions off unit norm (backflip 0.956, kick 0.642); DeepMimic
    # normalises them, and so do we, refusing only zero ones, which mean no rotation at all
    norms = np.linalg.norm(rot, axis=-1)
    if np.any(norms < 1e-6):
        i, j = np.argwhere(norms < 1e-6)[0]
        raise DeepMimicError(f"{path}: frame {i}, joint {skel.names[j]!r}: quaternion norm {norms[i, j]:.3f}, expected 1")
    rot /= norms[..., None]
    root = arr[:, 1:4].copy()
    if np.any(np.abs(dur - dt) > 1e-6 * dt + 1e-9):
        # uneven keys (humanoid3d_roll has a frame lasting two): resample at the median duration
        root, rot = _resample(np.concatenate([[0.0], np.cumsum(dur)]), root, rot, dt)
    return Motion(root, rot, dt)


def _resample(times: np.ndarray, root: np.ndarray, rot: np.ndarray, dt: float):
    """Uniform frames every ``dt`` from keys at ``times``: lerp positions, slerp rotations."""
    t = np.arange(0.0, times[-1] + 0.5 * dt, dt)
    k = np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(times) - 2)
    u = np.clip((t - times[k]) / (times[k + 1] - times[k]), 0.0, 1.0)
    root_u = root[k] + u[:, None] * (root[k + 1] - root[k])
    return root_u, slerp_np(rot[k], rot[k + 1], u)
