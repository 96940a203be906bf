"""Body: segment masses, centres of mass, inertias, sole contact points, stature.

Two sources. A character file with masses (DeepMimic ``humanoid3d``, its URDF) gives masses, COM
offsets and collision shapes, from which inertias follow for uniform solids. Any other skeleton gets
de Leva (1996) segment parameters, scaled to a body-mass argument, on the segments its rig names.

Every array is in the frame of the joint that carries the segment (the segment moves with it).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import quaternion as quat
from .quaternion import quat_to_matrix_np
from .rig import needs_roles

__all__ = ["Body", "Shapes", "make_shapes", "DE_LEVA_MALE", "Reference", "body_from_de_leva", "body_from_bones", "shape_inertia", "rest_frame",
           "REGIONS", "body_capsules", "capsule_segments"]


SHAPE_KINDS = ("sphere", "capsule", "box")


class Shapes(eqx.Module):
    """Collision shapes, each fixed in the frame of the joint that carries it (``S`` entries).

    Static: ``joint (S,)`` the carrying joint, ``kind (S,)`` ``"sphere"``, ``"capsule"`` or
    ``"box"``; ``source``. Arrays: ``center_local_m (S, 3)``; ``axis_local (S, 3)`` a capsule's
    unit axis (zero for others); ``size_m (S, 3)``: a sphere's ``(radius, 0, 0)``, a capsule's
    ``(radius, half length of its cylinder, 0)``, a box's half extents along the joint frame's axes.
    """

    center_local_m: Float[Array, "S 3"]
    axis_local: Float[Array, "S 3"]
    size_m: Float[Array, "S 3"]
    joint: tuple[int, ...] = eqx.field(static=True)
    kind: tuple[str, ...] = eqx.field(static=True)
    source: str = eqx.field(static=True, default="")

    @property
    def num_shapes(self) -> int:
        return len(self.joint)


def make_shapes(entries, source: str) -> Shapes:
    """Shapes from ``(joint, kind, center (3,), size, axis (3,) or None)`` tuples, with sizes as
    shape files give them: a sphere's ``(radius,)``, a capsule's ``(radius, cylinder length)``, a
    box's full extents ``(x, y, z)``."""
    joint, kind, center, axis, size = [], [], [], [], []
    for j, k, c, sz, ax in entries:
        sz = np.asarray(sz, float).ravel()
        if k not in SHAPE_KINDS:
            raise ValueError(f"{source}: unknown shape kind {k!r}; expected one of {SHAPE_KINDS}")
        need = {"sphere": 1, "capsule": 2, "box": 3}[k]
        if sz.size != need or not np.all(np.isfinite(sz)) or np.any(sz < 0) or sz[0] <= 0:
            raise ValueError(f"{source}: a {k} on joint {j} needs {need} positive size numbers; got {sz.tolist()}")
        a = np.zeros(3)
        if k == "capsule":
            a = np.asarray((0.0, 1.0, 0.0) if ax is None else ax, float)
            a = a / np.linalg.norm(a)
        joint.append(int(j))
        kind.append(k)
        center.append(np.asarray(c, float))
        axis.append(a)
        if k == "sphere":
            size.append((sz[0], 0.0, 0.0))
        elif k == "capsule":
            size.append((sz[0], 0.5 * sz[1], 0.0))
        else:
            size.append(tuple(0.5 * sz))
    return Shapes(np.asarray(center, float).reshape(-1, 3), np.asarray(axis, float).reshape(-1, 3),
                  np.asarray(size, float).reshape(-1, 3), tuple(joint), tuple(kind), source)


class Body(eqx.Module):
    """Mass properties per joint (``J`` entries; zero mass for massless joints such as fingers).

    ``masses_kg (J,)``; ``com_local_m (J, 3)`` segment COM in its joint's frame;
    ``inertia_local (J, 3, 3)`` kg m^2 about the segment COM in the joint frame;
    ``foot_contacts_local_m (2, P, 3)`` sole points of the (left, right) foot in the foot joint's
    frame (heel outer/inner, toe outer/inner); ``head_top_local_m (3,)`` the vertex in the head
    joint's frame; ``hand_tips_local_m (2, 3)`` the finger tips in the hand joints' frames;
    ``stature_m ()`` standing height; ``head_radius_m ()``; ``source`` where the numbers came from;
    ``shapes`` the collision shapes of a character file that has them (else None: the dynamics
    size them from the skeleton, :func:`anticipax.dynamics.collision_shapes`).
    """

    masses_kg: Float[Array, " J"]
    com_local_m: Float[Array, "J 3"]
    inertia_local: Float[Array, "J 3 3"]
    foot_contacts_local_m: Float[Array, "2 P 3"]
    head_top_local_m: Float[Array, " 3"]
    hand_tips_local_m: Float[Array, "2 3"]
    stature_m: Float[Array, ""]
    head_radius_m: Float[Array, ""]
    source: str = eqx.field(static=True)
    shapes: Shapes | None = None

    @property
    def total_mass_kg(self) -> float:
        return float(np.sum(np.asarray(self.masses_kg)))


#: de Leva (1996), "Adjustments to Zatsiorsky-Seluyanov's segment inertia parameters",
#: J. Biomech. 29(9):1223-1230, Table 4 (males): mass as % of body mass, longitudinal COM position
#: as % of segment length from the proximal end point, radii of gyration as % of segment length
#: (sagittal, transverse, longitudinal). Head is measured from the vertex, trunk from C7 (CERV).
DE_LEVA_MALE = {
    #            mass%   com%    r_sag  r_trans r_long
    "head":      (6.94, 50.02, 30.3, 31.5, 26.1),
    "trunk":     (43.46, 51.38, 32.8, 30.6, 16.9),
    "upper_arm": (2.71, 57.72, 28.5, 26.9, 15.8),
    "forearm":   (1.62, 45.74, 27.6, 26.5, 12.1),
    "hand":      (0.61, 79.00, 62.8, 51.3, 40.1),
    "thigh":     (14.16, 40.95, 32.9, 32.9, 14.9),
    "shank":     (4.33, 44.59, 25.5, 24.9, 10.3),
    "foot":      (1.37, 44.15, 25.7, 24.5, 12.4),
}

#: Drillis and Contini (1966) body-segment proportions as fractions of stature H (via Winter,
#: "Biomechanics and Motor Control of Human Movement", Fig. 4.1): ankle height 0.039 H,
#: foot breadth 0.055 H, foot length 0.152 H, chin to vertex 0.130 H.
ANKLE_HEIGHT_H = 0.039
FOOT_BREADTH_OVER_LENGTH = 0.055 / 0.152
HEAD_HEIGHT_H = 0.130
#: Height of a rig's head joint (skull base, C1, level with the ear canal) as a fraction of stature:
#: half the chin-to-vertex height below the vertex, plus the C1 offset, about 0.91 H.
HEAD_JOINT_H = 0.91
#: The least rise of an End Site above the head joint, as a fraction of the joint's height, for it
#: to be taken as the vertex: a third of the skull base's (1 - HEAD_JOINT_H) / HEAD_JOINT_H.
MIN_VERTEX_RISE = (1.0 - HEAD_JOINT_H) / HEAD_JOINT_H / 3.0


def _axisym_inertia(mass: float, axis: np.ndarray, r_trans: float, r_long: float) -> np.ndarray:
    """Inertia of a segment symmetric about ``axis`` with radii of gyration ``r_trans, r_long`` (m)."""
    n = np.linalg.norm(axis)
    u = axis / n if n > 0 else np.array([0.0, 1.0, 0.0])
    uu = np.outer(u, u)
    return mass * (r_trans**2 * (np.eye(3) - uu) + r_long**2 * uu)


def shape_inertia(shape: str, mass: float, size: np.ndarray) -> np.ndarray:
    """Inertia about the centre of a uniform solid, in the shape's frame (axis along local Y).

    ``sphere``: size[0] = radius; ``capsule``: (radius, cylinder length); ``box``: full extents.
    """
    size = np.asarray(size, float)
    if shape == "sphere":
        return np.eye(3) * 0.4 * mass * size[0] ** 2
    if shape == "box":
        x, y, z = size
        return np.diag([y * y + z * z, x * x + z * z, x * x + y * y]) * mass / 12.0
    if shape == "capsule":
        r, h = size[0], size[1]
        v_cyl, v_hemi = np.pi * r * r * h, 2.0 / 3.0 * np.pi * r**3
        m_cyl = mass * v_cyl / (v_cyl + 2 * v_hemi)
        m_hemi = mass * v_hemi / (v_cyl + 2 * v_hemi)
        i_long = m_cyl * r * r / 2 + 2 * m_hemi * 0.4 * r * r
        d = h / 2 + 3 * r / 8  # hemisphere COM distance from the centre
        i_hemi_own = m_hemi * (0.4 * r * r - (3 * r / 8) ** 2)
        i_trans = m_cyl * (3 * r * r + h * h) / 12 + 2 * (i_hemi_own + m_hemi * d * d)
        return np.diag([i_trans, i_long, i_trans])
    raise ValueError(f"unknown shape {shape!r}; expected sphere, capsule or box")


def rest_frame(positions: np.ndarray, rig, up: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit ``up``, ``forward`` and ``right`` of a reference pose given its joint positions.

    Up is the world's (``up``) when known, else from the feet to the head; right from the left
    thigh to the right one, made horizontal; forward = up x right, so (forward, up, right) is
    right-handed like (X, Y, Z).
    """
    pos = positions
    if up is None:
        up = pos[rig.head] - 0.5 * (pos[rig.feet[0]] + pos[rig.feet[1]])
    up = np.asarray(up, np.float64) / np.linalg.norm(up)
    right = pos[rig.thighs[1]] - pos[rig.thighs[0]]
    right = right - up * (right @ up)
    right = right / np.linalg.norm(right)
    fwd = np.cross(up, right)
    return up, fwd, right


class Reference:
    """A pose the body is measured in (standing, flat feet): world rotations ``q (J, 4)``,
    joint positions ``p (J, 3)``, End Site positions ``e (E, 3)``, numpy float64."""

    def __init__(self, skeleton, rotations=None, root_position=None, translations=None, up=None, sole_up_local=None):
        self.skeleton = skeleton
        self.up = up  # the world's up in this pose's frame, when known (else from the body)
        # each foot's sole normal in its joint's frame, where known (from the clip's stance,
        # :func:`stance_sole_normals`); else the soles are level in this pose
        self.sole_up_local = None if sole_up_local is None else np.asarray(sole_up_local, np.float64)
        #: the pose's local rotations ``(J, 4)``, or None for the rest pose (every one the identity)
        self.rotations = None if rotations is None else np.asarray(rotations, np.float64)
        self.q, self.p, self.e = skeleton.world_np(rotations, root_position, translations)

    def to_local(self, j: int, world_vec: np.ndarray) -> np.ndarray:
        """A world vector expressed in joint ``j``'s frame."""
        return quat_to_matrix_np(self.q[j]).T @ world_vec

    def to_world(self, j: int, local_vec: np.ndarray) -> np.ndarray:
        """A vector in joint ``j``'s frame expressed in the world."""
        return quat_to_matrix_np(self.q[j]) @ local_vec

    def inertia_to_local(self, j: int, inertia_world: np.ndarray) -> np.ndarray:
        R = quat_to_matrix_np(self.q[j])
        return R.T @ inertia_world @ R

    def descendant_points(self, j: int) -> np.ndarray:
        """Positions of ``j``'s descendants and of their (and its) End Sites."""
        skel = self.skeleton
        desc = skel.descendants(j)
        pts = [self.p[d] for d in desc]
        owners = set(desc) | {j}
        pts += [self.e[k] for k, par in enumerate(skel.end_site_parents) if par in owners]
        return np.array(pts).reshape(-1, 3)

    def distal_point(self, j: int) -> np.ndarray | None:
        """The descendant (or End Site) farthest from ``j``: the far end of its segment."""
        pts = self.descendant_points(j)
        if len(pts) == 0:
            return None
        d = np.linalg.norm(pts - self.p[j], axis=1)
        return pts[int(np.argmax(d))] if d.max() > 1e-9 else None


_STANCE_SPEED_MPS = 0.25  # a foot joint slower than this, within _STANCE_RISE_M of its lowest, stands
_STANCE_RISE_M = 0.02
_STANCE_FRAMES = 240  # clip frames sampled for the stance


def stance_sole_normals(skeleton, rig, rotations, root_positions, translations, frame_time_s):
    """Each foot's sole normal ``(2, 3)`` in its joint's frame, from a clip (Y up) where the foot
    stands: the mean of the world up seen from the foot joint over the frames in which the joint
    is near its lowest and nearly still. None for a foot that never stands in the clip (then the
    reference pose decides). Measured on up to ``_STANCE_FRAMES`` evenly spaced runs of two
    consecutive frames."""
    rot = np.asarray(rotations, np.float64)
    T = rot.shape[0]
    if T < 2:
        return None
    starts = np.unique(np.linspace(0, T - 2, min(_STANCE_FRAMES, T - 1)).astype(int))
    feet = list(rig.feet)
    q = np.zeros((len(starts), 2, 2, 4))
    p = np.zeros((len(starts), 2, 2, 3))
    for n, i in enumerate(starts):
        for d in range(2):
            qq, pp, _ = skeleton.world_np(rot[i + d], None if root_positions is None else root_positions[i + d],
                                          None if translations is None else translations[i + d])
            q[n, d], p[n, d] = qq[feet], pp[feet]
    speed = np.linalg.norm(p[:, 1] - p[:, 0], axis=-1) / float(frame_time_s)  # (N, 2)
    height = p[:, 0, :, 1]
    stands = (speed < _STANCE_SPEED_MPS) & (height <= height.min(axis=0) + _STANCE_RISE_M)
    out = np.zeros((2, 3))
    for side in range(2):
        if not stands[:, side].any():
            return None
        ups = [quat_to_matrix_np(q[n, 0, side]).T @ np.array([0.0, 1.0, 0.0]) for n in np.flatnonzero(stands[:, side])]
        m = np.mean(ups, axis=0)
        out[side] = m / np.linalg.norm(m)
    return out


def sole_geometry(ref: Reference, rig) -> tuple[np.ndarray, float, np.ndarray]:
    """Foot contact points ``(2, 4, 3)`` in foot frames, stature (m) and the vertex (world).

    Each sole is a rectangle at the height of the lowest of the foot's joints and End Sites: from
    the heel (below the ankle, a quarter of the ankle-to-toe length behind it) to the toe tip, as
    wide as Drillis-Contini's foot breadth/length ratio. A foot with nothing below its ankle gets
    Drillis-Contini's ankle height. The sole is level in ``ref``, or, where ``ref`` knows the
    feet's sole normals (``sole_up_local``, from a clip's stance), square to each foot's own.
    """
    up, fwd, right = rest_frame(ref.p, rig, ref.up)
    pos = ref.p
    leg = np.linalg.norm(pos[rig.thighs[0]] - pos[rig.shins[0]]) + np.linalg.norm(pos[rig.shins[0]] - pos[rig.feet[0]])
    # each sole's normal: the pose's up, or the foot's own from the clip's stance
    ups = [up if ref.sole_up_local is None else ref.to_world(rig.feet[s], ref.sole_up_local[s]) for s in range(2)]
    fwds = [(fwd - u * (fwd @ u)) / np.linalg.norm(fwd - u * (fwd @ u)) for u in ups]
    soles = []
    for side in range(2):
        f, up, fwd = rig.feet[side], ups[side], fwds[side]
        pts = np.vstack([pos[f][None], ref.descendant_points(f)])
        ankle_h = float(pos[f] @ up - (pts @ up).min())
        toe_len = float(max(((pts - pos[f]) @ fwd).max(), 0.0))
        if ankle_h < 1e-3:  # leg ~ 0.530 H - ankle height (Drillis-Contini)
            ankle_h = ANKLE_HEIGHT_H * leg / (0.530 - ANKLE_HEIGHT_H)
        if toe_len < 1e-3:
            toe_len = 0.75 * 0.152 * leg / (0.530 - ANKLE_HEIGHT_H)
        soles.append((float(pos[f] @ up) - ankle_h, ankle_h, toe_len))
    contacts, lows, up_pose = [], [], rest_frame(ref.p, rig, ref.up)[0]
    for side in range(2):
        _, ankle_h, toe_len = soles[side]
        up, fwd = ups[side], fwds[side]
        width = FOOT_BREADTH_OVER_LENGTH * 1.25 * toe_len
        across = np.cross(fwd, up)
        world = [-up * ankle_h + fwd * a + across * b for a in (-0.25 * toe_len, toe_len) for b in (-0.5 * width, 0.5 * width)]
        contacts.append([ref.to_local(rig.feet[side], w) for w in world])
        lows.append(min(float((pos[rig.feet[side]] + w) @ up_pose) for w in world))
    up = up_pose
    ground_h = min(lows)
    head_h = float(pos[rig.head] @ up)
    # an End Site of the head is its vertex only if it stands clear of the joint: exporters that
    # close every chain with a zero-length End Site (the Bandai Namco takes) would otherwise put
    # the vertex at the skull base
    rise = lambda x: float(x @ up) - head_h
    tops = [float(ref.e[k] @ up) for k, par in enumerate(ref.skeleton.end_site_parents)
            if par == rig.head and rise(ref.e[k]) >= MIN_VERTEX_RISE * (head_h - ground_h)]
    if tops:
        top = max(tops)
    else:
        # most rigs' head joint sits at the skull base, about HEAD_JOINT_H of the stature
        cand = [float(x @ up) for x in ref.descendant_points(rig.head)] + [head_h]
        top = max(max(cand), ground_h + (head_h - ground_h) / HEAD_JOINT_H)
    vertex = pos[rig.head] + up * (top - head_h)
    return np.array(contacts), float(top - ground_h), vertex


def body_from_de_leva(skeleton, rig, body_mass_kg: float = 70.0, reference: Reference | None = None) -> Body:
    """Segment parameters from de Leva (1996, Table 4, males) scaled to ``body_mass_kg``.

    Measured in ``reference`` (default: every rotation at identity). Segments are carried by the
    joint at their proximal end: head by ``head`` (vertex to C7, the neck joint), upper arm by
    ``upper_arm`` (to the forearm joint), forearm to the hand joint, hand to 60 % of the way to its
    farthest descendant (about the third metacarpal head), thigh to the shin joint, shank to the
    foot joint, foot from heel to toe tip on the sole. The trunk (C7 to mid-hip) is split over the
    pelvis and spine joints in proportion to the length of their pieces, each a uniform cylinder
    along the chain. Joints in no role (fingers, toes, twist and helper bones, eyes) are massless.
    """
    if not (np.isfinite(body_mass_kg) and body_mass_kg > 0):
        raise ValueError(f"body_mass_kg must be a positive number of kilograms, got {body_mass_kg!r}")
    ref = Reference(skeleton) if reference is None else reference
    J = skeleton.num_joints
    pos = ref.p
    masses = np.zeros(J)
    com_w = np.zeros((J, 3))  # world COM of each joint's segment
    inertia_w = np.zeros((J, 3, 3))
    contacts, stature, vertex = sole_geometry(ref, rig)
    up, _, _ = rest_frame(pos, rig, ref.up)

    def put(j, key, p0, p1, com_from=None):
        mass_pct, com_pct, r_sag, r_tr, r_long = DE_LEVA_MALE[key]
        L = np.linalg.norm(p1 - p0)
        start, end = (p0, p1) if com_from is None else (com_from, p0)
        m = body_mass_kg * mass_pct / 100.0
        masses[j] = m
        com_w[j] = start + (com_pct / 100.0) * (end - start)
        inertia_w[j] = _axisym_inertia(m, p1 - p0, 0.5 * (r_sag + r_tr) / 100.0 * L, r_long / 100.0 * L)

    c7 = pos[rig.neck]
    put(rig.head, "head", c7, vertex, com_from=vertex)
    for s in range(2):
        sh, el, wr = rig.upper_arms[s], rig.forearms[s], rig.hands[s]
        put(sh, "upper_arm", pos[sh], pos[el])
        put(el, "forearm", pos[el], pos[wr])
        tip = ref.distal_point(wr)
        if tip is None:
            tip = pos[wr] + (pos[wr] - pos[el]) * 0.35
        put(wr, "hand", pos[wr], pos[wr] + (tip - pos[wr]) * 0.6)
        hip, kn, an = rig.thighs[s], rig.shins[s], rig.feet[s]
        put(hip, "thigh", pos[hip], pos[kn])
        put(kn, "shank", pos[kn], pos[an])
        sole = np.array([pos[an] + ref.to_world(an, c) for c in contacts[s]])
        put(an, "foot", 0.5 * (sole[0] + sole[1]), 0.5 * (sole[2] + sole[3]))
    mid_hip = 0.5 * (pos[rig.thighs[0]] + pos[rig.thighs[1]])
    chain = [rig.pelvis, *rig.spine]
    pts = [mid_hip] + [pos[j] for j in rig.spine] + [c7]
    lens = np.array([np.linalg.norm(b - a) for a, b in zip(pts, pts[1:])])
    total = lens.sum()
    trunk_mass = body_mass_kg * DE_LEVA_MALE["trunk"][0] / 100.0
    radius = 0.239 * total  # cylinder with de Leva's longitudinal radius of gyration, 16.9 % of length
    for j, a, b, l in zip(chain, pts, pts[1:], lens):
        m = trunk_mass * (l / total if total > 0 else 1.0 / len(chain))
        c = 0.5 * (a + b)
        u = (b - a) / l if l > 0 else up
        I = m * (((3 * radius**2 + l * l) / 12.0) * (np.eye(3) - np.outer(u, u)) + 0.5 * radius**2 * np.outer(u, u))
        if masses[j] > 0:  # combine with what the joint carries already (parallel axes)
            m0, c0 = masses[j], com_w[j]
            cc = (m0 * c0 + m * c) / (m0 + m)
            inertia_w[j] = _shift(inertia_w[j], m0, c0 - cc) + _shift(I, m, c - cc)
            com_w[j], masses[j] = cc, m0 + m
        else:
            com_w[j], masses[j], inertia_w[j] = c, m, I
    tips = []
    for s in range(2):
        wr, el = rig.hands[s], rig.forearms[s]
        tip = ref.distal_point(wr)
        tips.append(ref.to_local(wr, (tip if tip is not None else pos[wr] + (pos[wr] - pos[el]) * 0.35) - pos[wr]))
    com_local = np.array([ref.to_local(j, com_w[j] - pos[j]) for j in range(J)])
    inertia_local = np.array([ref.inertia_to_local(j, inertia_w[j]) for j in range(J)])
    return Body(
        masses_kg=masses,
        com_local_m=com_local,
        inertia_local=inertia_local,
        foot_contacts_local_m=contacts,
        head_top_local_m=ref.to_local(rig.head, vertex - pos[rig.head]),
        hand_tips_local_m=np.array(tips),
        stature_m=np.asarray(stature, np.float64),
        head_radius_m=np.asarray(0.5 * 0.75 * np.linalg.norm(vertex - c7), np.float64),
        source=f"de Leva (1996) Table 4 (male), scaled to {body_mass_kg:g} kg",
    )


def body_from_bones(skeleton, body_mass_kg: float = 70.0, reference: Reference | None = None) -> Body:
    """Mass properties for a skeleton without roles (no segment tables apply): ``body_mass_kg``
    spread over the bones in proportion to their length, each a uniform rod (a cylinder of radius
    5 % of its length) from its joint to the joint's children and End Sites. Feet, head and hands
    are absent: their points are zero, stature is the reference pose's vertical extent."""
    if not (np.isfinite(body_mass_kg) and body_mass_kg > 0):
        raise ValueError(f"body_mass_kg must be a positive number of kilograms, got {body_mass_kg!r}")
    ref = Reference(skeleton) if reference is None else reference
    J = skeleton.num_joints
    pos, ends = ref.p, np.asarray(ref.e, np.float64).reshape(-1, 3)
    bones = [(int(p), pos[j]) for j, p in enumerate(skeleton.parents) if p >= 0]
    bones += [(int(p), ends[e]) for e, p in enumerate(skeleton.end_site_parents)]
    lengths = np.array([np.linalg.norm(b - pos[j]) for j, b in bones])
    total = float(lengths.sum())
    if not total > 0:
        raise ValueError("body_from_bones: every bone of the skeleton has zero length; a body needs its bone lengths")
    masses, com_w, inertia_w = np.zeros(J), np.zeros((J, 3)), np.zeros((J, 3, 3))
    for (j, b), L in zip(bones, lengths):
        if L <= 0:
            continue
        m, c, u, r = body_mass_kg * L / total, 0.5 * (pos[j] + b), (b - pos[j]) / L, 0.05 * L
        I = m * (((3 * r * r + L * L) / 12.0) * (np.eye(3) - np.outer(u, u)) + 0.5 * r * r * np.outer(u, u))
        if masses[j] > 0:  # several bones from one joint: combine (parallel axes)
            cc = (masses[j] * com_w[j] + m * c) / (masses[j] + m)
            inertia_w[j] = _shift(inertia_w[j], masses[j], com_w[j] - cc) + _shift(I, m, c - cc)
            com_w[j], masses[j] = cc, masses[j] + m
        else:
            com_w[j], masses[j], inertia_w[j] = c, m, I
    pts = np.concatenate([pos, ends])
    stature = float(np.ptp(pts @ np.asarray([0.0, 1.0, 0.0] if ref.up is None else ref.up, np.float64)))
    return Body(
        masses_kg=masses,
        com_local_m=np.array([ref.to_local(j, com_w[j] - pos[j]) for j in range(J)]),
        inertia_local=np.array([ref.inertia_to_local(j, inertia_w[j]) for j in range(J)]),
        foot_contacts_local_m=np.zeros((2, 4, 3)),
        head_top_local_m=np.zeros(3),
        hand_tips_local_m=np.zeros((2, 3)),
        stature_m=np.asarray(stature, np.float64),
        head_radius_m=np.asarray(0.0),
        source=f"uniform rods by bone length (no roles), {body_mass_kg:g} kg",
    )


def _shift(I: np.ndarray, m: float, d: np.ndarray) -> np.ndarray:
    """Parallel-axis theorem: inertia about a point displaced by ``d`` from the COM."""
    return I + m * ((d @ d) * np.eye(3) - np.outer(d, d))


# ---------------------------------------------------------------------------------------------
# The body as capsules: for contact prediction, the damage objective and the default collision shapes
# ---------------------------------------------------------------------------------------------

#: Targeted body regions, by index.
REGIONS = ("head", "torso", "arms", "legs")


@needs_roles
def body_capsules(character) -> tuple[list, np.ndarray, np.ndarray]:
    """The body as capsules for contact prediction (static description).

    Returns ``(ends, radii_m (C,), region (C,))``: ``ends`` lists for each capsule two endpoints as
    ``(joint, local offset or None)``; a None offset is the joint itself. Radii are fractions of
    stature (approximate limb girths; Drillis-Contini proportions rounded), the head's the body's;
    they are arrays of the body's numbers (traced inside a program), the rest is static.
    """
    rig, b = character.rig, character.body
    H = b.stature_m
    ends, radii, region = [], [], []

    def cap(a, bb, r, reg):
        ends.append((a, bb))
        radii.append(r)
        region.append(REGIONS.index(reg))

    head_top = jnp.asarray(b.head_top_local_m)
    cap((rig.neck, None), (rig.head, head_top * 0.7), b.head_radius_m, "head")
    chain = [rig.pelvis, *rig.spine, rig.neck]
    for a, c in zip(chain, chain[1:]):
        cap((a, None), (c, None), 0.075 * H, "torso")
    for s in range(2):
        arm = [j for j in (rig.upper_arms[s], rig.forearms[s], rig.hands[s]) if j >= 0]
        for a, c, r in zip(arm, arm[1:], (0.03 * H, 0.024 * H)):
            cap((a, None), (c, None), r, "arms")
        cap((rig.hands[s], None), (rig.hands[s], jnp.asarray(b.hand_tips_local_m)[s]), 0.02 * H, "arms")
        leg = [rig.thighs[s], rig.shins[s], rig.feet[s]]
        for a, c, r in zip(leg, leg[1:], (0.045 * H, 0.032 * H)):
            cap((a, None), (c, None), r, "legs")
        toe = jnp.asarray(b.foot_contacts_local_m)[s]
        cap((rig.feet[s], None), (rig.feet[s], 0.5 * (toe[2] + toe[3])), 0.025 * H, "legs")
    radii = jnp.stack([jnp.asarray(r) for r in radii])
    return ends, radii, np.asarray(region)


def capsule_segments(character, q_world, p_world) -> Float[Array, "... C 2 3"]:
    """World endpoints of the body capsules at a pose."""
    ends, _, _ = body_capsules(character)
    pts = []
    for e in ends:
        for j, off in e:
            if off is None:
                pts.append(p_world[..., j, :])
            else:
                pts.append(p_world[..., j, :] + quat.rotate(q_world[..., j, :], jnp.broadcast_to(off.astype(p_world.dtype), p_world[..., j, :].shape)))
    P = jnp.stack(pts, axis=-2)
    return P.reshape(*P.shape[:-2], len(ends), 2, 3)
