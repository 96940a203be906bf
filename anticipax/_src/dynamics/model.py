"""The articulated model the integrator steps: a character's joints as degrees of freedom, its
segments' masses, its collision shapes and the contact points they give the ground.

Coordinates follow MuJoCo's, so a state can be handed to MuJoCo as it is (see
:mod:`anticipax.dynamics.mjcf`): the root's ``q`` is its position and wxyz quaternion and its
velocity the world linear velocity then the angular velocity in its own frame; a ball joint's ``q``
is its local quaternion and its velocity the angular velocity in the child's frame; a hinge's is its
angle. Joints whose whole subtree is massless (fingers, toe tips, helper bones) are welded to their
parent, since they carry no inertia to move; so are the joints that hang the pelvis below a
massless root (:func:`~anticipax.placement_chain`), so that the root's free joint moves the
pelvis's body. Motions are given to the model with the placement on the root
(:func:`~anticipax.fold_to_root`).
"""

from __future__ import annotations

import functools

import equinox as eqx
import numpy as np
from jaxtyping import Array, Float

from ..body import Shapes, body_capsules, make_shapes
from ..motion import placement_chain
from ..quaternion import quat_to_matrix_np
from ..skeleton import Skeleton

__all__ = ["Model", "make_model", "collision_shapes", "SHAPE_SOURCE_SKELETON"]

SHAPE_SOURCE_SKELETON = "capsules sized from the skeleton (anticipax.threat.body_capsules), boxes under the soles"

_NQ = {"free": 7, "ball": 4, "hinge": 1, "fixed": 0}
_NV = {"free": 6, "ball": 3, "hinge": 1, "fixed": 0}


class Model(eqx.Module):
    """A character ready to simulate (see the module docstring for the coordinates).

    Static: ``joint_types (J,)`` after welding; ``q_start``/``v_start (J,)`` each joint's first
    entry in ``q``/``qd``; ``nq``, ``nv``; ``dof_joint (nv,)`` the joint of each degree of freedom;
    ``point_joint (P,)`` the joint carrying each ground-contact point. Arrays: the ``skeleton`` (for
    forward kinematics), ``masses_kg (J,)``, ``com_local_m (J, 3)``, ``inertia_local (J, 3, 3)``,
    ``armature (nv,)`` (rotor inertia added to the mass matrix's diagonal, kg m^2), ``damping (nv,)``
    (N m s/rad), ``dof_inertia (nv,)`` (the rest-pose inertia of the subtree below a joint about the
    joint, kg m^2), ``gain_inertia (nv,)`` (the inertia that scales a joint's PD gains: the subtree's,
    and for the legs, which carry the body, the rest of the body's), ``torque_limit (nv,)`` (N m, ``inf`` unlimited),
    ``limit_lo``/``limit_hi (J, 3)`` (rotation-vector limits, as :class:`~anticipax.JointLimits`:
    of the rotation from ``limit_centre``'s where there is one),
    ``shapes``, and the contact points ``point_local_m (P, 3)`` with radii ``point_radius_m (P,)``.
    """

    skeleton: Skeleton
    masses_kg: Float[Array, " J"]
    com_local_m: Float[Array, "J 3"]
    inertia_local: Float[Array, "J 3 3"]
    armature: Float[Array, " V"]
    damping: Float[Array, " V"]
    dof_inertia: Float[Array, " V"]
    gain_inertia: Float[Array, " V"]
    torque_limit: Float[Array, " V"]
    limit_lo: Float[Array, "J 3"]
    limit_hi: Float[Array, "J 3"]
    shapes: Shapes
    point_local_m: Float[Array, "P 3"]
    point_radius_m: Float[Array, " P"]
    joint_types: tuple[str, ...] = eqx.field(static=True)
    q_start: tuple[int, ...] = eqx.field(static=True)
    v_start: tuple[int, ...] = eqx.field(static=True)
    nq: int = eqx.field(static=True)
    nv: int = eqx.field(static=True)
    dof_joint: tuple[int, ...] = eqx.field(static=True)
    point_joint: tuple[int, ...] = eqx.field(static=True)
    name: str = eqx.field(static=True, default="model")
    #: the rotation vectors of the rotations the limits are measured from
    #: (:attr:`~anticipax.JointLimits.centre`), or None
    limit_centre: Float[Array, "J 3"] | None = None

    @property
    def num_joints(self) -> int:
        return len(self.joint_types)

    @property
    def parents(self) -> tuple[int, ...]:
        return self.skeleton.parents

    @property
    def names(self) -> tuple[str, ...]:
        return self.skeleton.names

    @property
    def total_mass_kg(self) -> float:
        return float(np.sum(np.asarray(self.masses_kg)))

    @property
    def hinge_axes(self):
        return self.skeleton.hinge_axes

    # static index tables (numpy, constants of the compiled program)
    @property
    def tables(self) -> "Tables":
        return _tables(self.parents, self.joint_types, self.dof_joint)


class Tables:
    """Static numpy index tables of a model's tree."""

    def __init__(self, parents, joint_types, dof_joint):
        J, V = len(parents), len(dof_joint)
        anc = np.zeros((J, J), bool)  # anc[b, a]: a is b or one of its ancestors
        for b in range(J):
            a = b
            while a >= 0:
                anc[b, a] = True
                a = parents[a]
        dj = np.asarray(dof_joint, int)
        self.ancestor = anc
        self.body_dof = anc[:, dj] if V else np.zeros((J, 0), bool)  # (J, V): DOF k moves body b
        self.dof_dof = anc[dj][:, dj] if V else np.zeros((0, 0), bool)  # (V, V): joint(l) is joint(k) or above
        self.same = dj[:, None] == dj[None, :]
        self.descendant = anc.T  # (J, J): descendant[a, b]: b is a or below it
        # the velocity a DOF's axis moves with: its joint's parent body (-1 for the world), and
        # the root's rotation, which rides on the root's translation (-2)
        par = np.array([parents[j] for j in dj], int)
        for k, j in enumerate(dj):
            if joint_types[j] == "free":
                par[k] = -1 if k - _first(dof_joint, j) < 3 else -2
        self.dof_parent = par
        self.dof_kind = np.array([0 if (joint_types[j] == "free" and k - _first(dof_joint, j) < 3) else 1
                                  for k, j in enumerate(dj)], int)  # 0 translation, 1 rotation
        self.dof_local = np.array([k - _first(dof_joint, j) for k, j in enumerate(dj)], int)
        # the DOF tree: each DOF's parent DOF (the previous DOF of its joint, else the last DOF of
        # the nearest ancestor joint that has any; -1 at the root) and its chain of ancestors
        last, lam = {}, []
        for k, j in enumerate(dof_joint):
            if k > 0 and dof_joint[k - 1] == j:
                lam.append(k - 1)
            else:
                a = parents[j]
                while a >= 0 and a not in last:
                    a = parents[a]
                lam.append(last[a] if a >= 0 else -1)
            last[j] = k
        self.dof_tree_parent = tuple(lam)
        chains = []
        for k in range(V):
            chain, i = [], lam[k]
            while i != -1:
                chain.append(i)
                i = lam[i]
            chains.append(tuple(chain))
        self.dof_ancestors = tuple(chains)


def _first(dof_joint, j):
    return dof_joint.index(j)


@functools.lru_cache(maxsize=64)
def _tables(parents, joint_types, dof_joint) -> Tables:
    return Tables(parents, joint_types, dof_joint)


def collision_shapes(character) -> Shapes:
    """The character file's collision shapes (``character.body.shapes``), or, for a character
    without any, capsules along its segments (the radii of :func:`anticipax.threat.body_capsules`)
    and a box under each sole (its four sole points, 2 cm thick).

    Arguments:
        character: the character.

    Returns:
        The :class:`Shapes`: spheres and capsules per joint.
    """
    if character.body.shapes is not None:
        return character.body.shapes
    skel, body = character.skeleton, character.body
    offsets = np.asarray(skel.offsets_m, float)
    ends, radii, _ = body_capsules(character)
    radii = np.asarray(radii, float)
    _, rest, _ = skel.world_np()
    entries = []
    for ((ja, oa), (jb, ob)), r in zip(ends, radii):
        pa = np.zeros(3) if oa is None else np.asarray(oa, float)
        if jb == ja:
            pb = np.asarray(ob, float) if ob is not None else np.zeros(3)
        elif skel.parents[jb] == ja and ob is None:
            pb = offsets[jb]
        else:  # a chain through helper joints: at rest (every rotation the identity) the far
            pb = rest[jb] - rest[ja]  # joint's offset in the world is its offset in ja's frame
        axis = pb - pa
        L = float(np.linalg.norm(axis))
        if L < 1e-6:
            entries.append((ja, "sphere", pa, (r,), None))
        else:
            entries.append((ja, "capsule", 0.5 * (pa + pb), (r, L), axis / L))
    feet = character.rig.feet
    for s in range(2):
        sole = np.asarray(body.foot_contacts_local_m[s], float)
        lo, hi = sole.min(0), sole.max(0)
        lo[1] = sole[:, 1].min()
        hi[1] = lo[1] + 0.02
        entries.append((feet[s], "box", 0.5 * (lo + hi), np.maximum(hi - lo, 1e-3), None))
    return make_shapes(entries, SHAPE_SOURCE_SKELETON)


def _contact_points(shapes: Shapes):
    """Ground-contact spheres of each shape: a sphere itself, a capsule's two end spheres, a box's
    eight corners (radius 0)."""
    joint, local, radius = [], [], []
    c = np.asarray(shapes.center_local_m, float)
    a = np.asarray(shapes.axis_local, float)
    sz = np.asarray(shapes.size_m, float)
    for i, (j, k) in enumerate(zip(shapes.joint, shapes.kind)):
        if k == "sphere":
            pts, r = [c[i]], sz[i, 0]
        elif k == "capsule":
            pts, r = [c[i] - a[i] * sz[i, 1], c[i] + a[i] * sz[i, 1]], sz[i, 0]
        else:
            pts = [c[i] + sz[i] * np.array([x, y, z]) for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]
            r = 0.0
        for p in pts:
            joint.append(j)
            local.append(p)
            radius.append(r)
    return tuple(joint), np.asarray(local).reshape(-1, 3), np.asarray(radius)


def make_model(character, *, shapes: Shapes | None = None, armature_kgm2: float = 0.005,
               damping_per_s: float = 1.0, fixed_base: bool = False, rigid: bool = False) -> Model:
    """The model of ``character``: its joints (hinges where the file says so), masses, inertias,
    torque limits (``character.limits.torque_nm``; unknown ones unlimited), joint limits, and
    ``shapes`` (default :func:`collision_shapes`). ``armature_kgm2`` is added to every joint's
    diagonal; ``damping_per_s`` times a joint's :attr:`Model.gain_inertia` is its viscous damping.
    ``fixed_base`` welds the root to the world (a hanging chain); ``rigid`` welds every other joint
    (the character as one rigid body).

    Arguments:
        character: the character.
        shapes: the collision shapes (default :func:`collision_shapes`).
        armature_kgm2: rotor inertia added to every joint's DOFs.
        damping_per_s: joint damping.
        fixed_base: weld the root to the world.
        rigid: weld every joint.

    Returns:
        The :class:`Model`.
    """
    skel = character.skeleton
    body = character.body
    J = skel.num_joints
    if not (np.isfinite(armature_kgm2) and armature_kgm2 >= 0):
        raise ValueError(f"make_model: armature_kgm2 must be a number >= 0; got {armature_kgm2!r}")
    if not (np.isfinite(damping_per_s) and damping_per_s >= 0):
        raise ValueError(f"make_model: damping_per_s must be a number >= 0; got {damping_per_s!r}")
    m = np.asarray(body.masses_kg, float)
    desc_mass = np.zeros(J)
    for j in reversed(range(J)):
        desc_mass[j] += m[j]
        if skel.parents[j] >= 0:
            desc_mass[skel.parents[j]] += desc_mass[j]
    # a massless root above the pelvis (a ground-level helper) is welded to the pelvis: the free
    # joint then moves the pelvis's body, and no joint turns a massless body against the rest
    chain = placement_chain(character)
    placing = set(chain) if chain and desc_mass[0] - desc_mass[chain[-1]] <= 1e-12 * desc_mass[0] else set()
    types = []
    for j, t in enumerate(skel.joint_types):
        if j == 0:
            t = "fixed" if fixed_base else "free"
        elif desc_mass[j] <= 0 or rigid or j in placing:
            t = "fixed"
        types.append(t)
    q_start, v_start, dof_joint = [], [], []
    nq = nv = 0
    for j, t in enumerate(types):
        q_start.append(nq)
        v_start.append(nv)
        nq += _NQ[t]
        nv += _NV[t]
        dof_joint += [j] * _NV[t]
    # rest-pose inertia of each joint's subtree about the joint
    q_w, p_w, _ = skel.world_np()
    R = np.array([quat_to_matrix_np(q) for q in q_w])
    com_w = p_w + np.einsum("jab,jb->ja", R, np.asarray(body.com_local_m, float))
    I_w = np.einsum("jab,jbc,jdc->jad", R, np.asarray(body.inertia_local, float), R)

    def inertia_about(a, bodies):
        tot = np.zeros((3, 3))
        for b in bodies:
            d = com_w[b] - p_w[a]
            tot += I_w[b] + m[b] * (d @ d * np.eye(3) - np.outer(d, d))
        return np.trace(tot) / 3.0

    rig = character.rig
    legs = {j for pair in (rig.thighs, rig.shins, rig.feet) for j in pair if j >= 0}
    sub_inertia, gain = np.zeros(J), np.zeros(J)
    for a in range(J):
        below = [a] + skel.descendants(a)
        sub_inertia[a] = inertia_about(a, below)
        gain[a] = inertia_about(a, [b for b in range(J) if b not in below]) if a in legs else sub_inertia[a]
    dj = np.asarray(dof_joint, int)
    dof_inertia, gain_inertia = sub_inertia[dj], gain[dj]
    if types[0] == "free":
        gain_inertia[:6] = 0.0  # the root is not actuated
    torque = np.asarray(character.limits.torque_nm, float)[dj]
    torque = np.where(np.isfinite(torque) & (torque > 0), torque, np.inf)
    armature = np.full(nv, float(armature_kgm2))
    damping = damping_per_s * dof_inertia
    if types[0] == "free":
        damping[:6] = 0.0
    if types[0] == "free":
        armature[:6] = 0.0
    shapes = collision_shapes(character) if shapes is None else shapes
    pj, pl, pr = _contact_points(shapes)
    return Model(skel, m, np.asarray(body.com_local_m, float), np.asarray(body.inertia_local, float), armature,
                 damping, dof_inertia, gain_inertia, torque, np.asarray(character.limits.lo, float),
                 np.asarray(character.limits.hi, float), shapes, pl, pr, tuple(types), tuple(q_start),
                 tuple(v_start), nq, nv, tuple(dof_joint), pj, getattr(character, "name", "model"),
                 None if character.limits.centre is None else np.asarray(character.limits.centre, float))
