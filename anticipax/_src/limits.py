"""Joint limits: what a joint may do, where they come from (the character file, or anatomical
defaults about the reference pose), and the checks and clamps every stage applies.

Limits are on the local rotation vector (radians, the joint's frame), per component, ``lo, hi
(J, 3)``: of the local rotation itself, or, where the limits have a ``centre`` (the reference
pose's, for anatomical limits about it), of the rotation from the centre to it (``c^-1 q``), so
that a box about the reference pose is the same box whatever rotation the rig's bones carry at
rest; hinges use the component along their axis. A clip's own pose never counts as
past a limit: the limits are widened to include the clip's range of motion
(:func:`with_clip_range`) and each frame's own pose (:func:`widened_limits`).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import quaternion as quat
from .maths import highest, lowest, take_rows
from .rig import Rig
from .skeleton import Skeleton

__all__ = ["JointLimits", "ANATOMICAL_LIMITS_DEG", "anatomical_limits", "widened_limits", "limit_excess",
           "limit_violation", "enforce_limits", "rotvec_offsets", "blend_within_limits", "max_limit_excess",
           "read_rotvec", "from_centre", "to_local", "with_clip_range"]


class JointLimits(eqx.Module):
    """Per-joint limits on the local rotation vector (radians, joint frame), ``lo, hi (J, 3)``.

    Hinges use the component along their axis. ``torque_nm (J,)`` is NaN where unknown.
    ``source`` says where they came from.
    """

    lo: Float[Array, "J 3"]
    hi: Float[Array, "J 3"]
    torque_nm: Float[Array, " J"]
    source: str = eqx.field(static=True)
    #: the rotation vectors ``(J, 3)`` of the rotations the limits are measured about (the
    #: reference pose's local rotations, for limits about it): ``lo, hi`` bound the rotation
    #: vector of ``c^-1 q``, the rotation from the centre's ``c`` to a local rotation ``q``; None
    #: is the identity (the limits bound ``q``'s own). Measured from the reference, a joint whose
    #: bone turns near a half turn at rest (an iClone thigh, 3.07 rad) keeps the box its role's
    #: range gives; read on the local rotation's own vector, near the half-turn shell, the same
    #: box bent a hip flexed 96 degrees, within the thigh's 120, 0.18 rad past it
    centre: Float[Array, "J 3"] | None = None


#: Documented anatomical defaults (degrees, symmetric about the rest pose, per rotation-vector
#: component) for rigs whose files carry no limits. They bound the rule offsets added on top of
#: the clip pose, and are deliberately generous: the ranges of motion reported by the American
#: Academy of Orthopaedic Surgeons (Greene and Heckman 1994) rounded up.
ANATOMICAL_LIMITS_DEG = {
    "spine": 45.0, "neck": 70.0, "head": 70.0, "clavicle": 30.0, "upper_arm": 180.0, "forearm": 150.0,
    "hand": 80.0, "thigh": 120.0, "shin": 150.0, "foot": 50.0, "toe": 45.0, "pelvis": 180.0, "other": 180.0,
}


def anatomical_limits(skeleton: Skeleton, rig: Rig, reference_rotations=None) -> JointLimits:
    """:data:`ANATOMICAL_LIMITS_DEG` per role, about ``reference_rotations (J, 4)`` (the local
    rotations of the reference pose the character stands in; default the identity)."""
    J = skeleton.num_joints
    deg = np.full(J, ANATOMICAL_LIMITS_DEG["other"])
    for j in rig.spine:
        deg[j] = ANATOMICAL_LIMITS_DEG["spine"]
    for key in ("pelvis", "neck", "head"):
        if getattr(rig, key) >= 0:  # a rig without roles has none
            deg[getattr(rig, key)] = ANATOMICAL_LIMITS_DEG[key]
    for key, pair in (("clavicle", rig.clavicles), ("upper_arm", rig.upper_arms), ("forearm", rig.forearms),
                      ("hand", rig.hands), ("thigh", rig.thighs), ("shin", rig.shins), ("foot", rig.feet),
                      ("toe", rig.toes)):
        for j in pair:
            if j >= 0:
                deg[j] = ANATOMICAL_LIMITS_DEG[key]
    rad = np.deg2rad(deg)[:, None] * np.ones((1, 3))
    if reference_rotations is None:
        return JointLimits(-rad, rad, np.full(J, np.nan), "anatomical defaults (anticipax.character.ANATOMICAL_LIMITS_DEG)")
    centre = quat.to_rotvec_np(reference_rotations)
    return JointLimits(-rad, rad, np.full(J, np.nan),
                       "anatomical defaults (anticipax.character.ANATOMICAL_LIMITS_DEG) about the reference pose", centre)


def _centre_rotations(character, shape, dtype, joints=None):
    """The limits' centre as local rotations broadcast to ``shape (..., J or n, 4)``, or None."""
    c = character.limits.centre
    if c is None:
        return None
    c = jnp.asarray(c, dtype)
    c = c if joints is None else take_rows(c, joints)
    return jnp.broadcast_to(quat.from_rotvec(c), shape)


def from_centre(character, q_local, joints=None):
    """The rotations ``c^-1 q`` from the limits' centre to local rotations ``q_local (..., J or
    n, 4)`` (of ``joints``, static, when given): what the limits bound. ``q_local`` itself where
    the limits have no centre."""
    c = _centre_rotations(character, q_local.shape, q_local.dtype, joints)
    return q_local if c is None else quat.multiply(quat.conjugate(c), q_local)


def to_local(character, q_rel, joints=None):
    """The local rotations ``c q`` of rotations ``q_rel`` from the limits' centre: the inverse of
    :func:`from_centre`."""
    c = _centre_rotations(character, q_rel.shape, q_rel.dtype, joints)
    return q_rel if c is None else quat.normalize(quat.multiply(c, q_rel))


def read_rotvec(character, q_local, joints=None):
    """The rotation vectors of local rotations ``q_local (..., J or n, 4)`` as the limits read
    them (of ``joints``, static, when given): of the rotation from the limits' centre
    (:func:`from_centre`), the shortest."""
    q = from_centre(character, q_local, joints)
    return quat.to_rotvec_near(q, jnp.zeros(q.shape[:-1] + (3,), q.dtype))


def with_clip_range(character, clip_rotations):
    """The character with its limits widened by the clip's own range of motion: per joint and
    rotation-vector component, the smallest and largest the clip's local rotations
    ``clip_rotations (T, J, 4)`` take (read about the limits' centre). A response is then held to
    what the character's limits allow or the clip itself does."""
    import dataclasses

    rv = read_rotvec(character, clip_rotations)
    lim = character.limits
    lo = jnp.minimum(jnp.asarray(lim.lo, rv.dtype), lowest(rv, 0))
    hi = jnp.maximum(jnp.asarray(lim.hi, rv.dtype), highest(rv, 0))
    return dataclasses.replace(character, limits=dataclasses.replace(lim, lo=lo, hi=hi))


def limit_violation(character, joints, q_local):
    """How far (rad, summed over components) local rotations ``q_local (..., n, 4)`` of
    ``joints`` (static) lie outside their limits."""
    rv = read_rotvec(character, q_local, joints)
    lo = take_rows(jnp.asarray(character.limits.lo, rv.dtype), joints)
    hi = take_rows(jnp.asarray(character.limits.hi, rv.dtype), joints)
    return jnp.sum(jax.nn.relu(lo - rv) + jax.nn.relu(rv - hi), -1)


def widened_limits(character, reference_rotations, rotations):
    """``(rv, lo, hi)``: the rotation vectors of ``rotations`` and the character's limits widened
    to include ``reference_rotations``, all ``(..., J, 3)``. A rotation has two rotation vectors
    (``v`` and the same rotation one turn back, ``v - 2 pi v/|v|``); ``rv`` is the one nearest the
    reference's (so a joint near a half turn does not wrap), unless only the other lies within the
    limits: an arm raised overhead through the half turn is within its limits on one branch, and
    the nearest branch would read it as a turn past them (and a clamp would move it there)."""
    rv_ref = read_rotvec(character, reference_rotations)
    lo, hi = _widened(character, rv_ref)
    rv = quat.to_rotvec_near(from_centre(character, rotations), rv_ref)
    other, has = quat.other_rotvec(rv)
    outside = lambda v: jnp.sum(jax.nn.relu(lo - v) + jax.nn.relu(v - hi), -1, keepdims=True)
    return jnp.where((outside(other) < outside(rv)) & has, other, rv), lo, hi


def _widened(character, rv_ref):
    """The character's limits ``(lo, hi)`` widened to include the rotation vectors ``rv_ref``."""
    lo = jnp.minimum(jnp.asarray(character.limits.lo, rv_ref.dtype), rv_ref)
    hi = jnp.maximum(jnp.asarray(character.limits.hi, rv_ref.dtype), rv_ref)
    return lo, hi


def limit_excess(character, reference_rotations, rotations):
    """How far (rad) each rotation-vector component of ``rotations (J, 4)`` lies past the
    character's limits widened to include ``reference_rotations``: ``(J, 3)``, zero inside."""
    rv, lo, hi = widened_limits(character, reference_rotations, rotations)
    return jax.nn.relu(lo - rv) + jax.nn.relu(rv - hi)


def _within(character, rv, lo, hi, clip_rotations, free_rotations):
    """Rotation vectors ``rv`` clamped into ``lo, hi`` as local rotations: hinges keep only their
    axis, fixed joints the clip's value, the root (free) ``free_rotations``."""
    skel = character.skeleton
    axes = jnp.asarray(skel.hinge_axes, rv.dtype)
    is_hinge = jnp.asarray([t == "hinge" for t in skel.joint_types])[:, None]
    rv = jnp.where(is_hinge, jnp.sum(rv * axes, -1, keepdims=True) * axes, rv)
    out = to_local(character, quat.from_rotvec(jnp.clip(rv, lo, hi)))
    free = jnp.asarray([t == "free" for t in skel.joint_types])[:, None]
    fixed = jnp.asarray([t == "fixed" for t in skel.joint_types])[:, None]
    return jnp.where(free, free_rotations, jnp.where(fixed, clip_rotations, out))


def enforce_limits(character, clip_rotations, rotations):
    """Clamp local rotations into the character's limits (widened to include the clip's own pose,
    which a rule never has to undo); hinges keep only their axis, fixed joints the clip's value,
    the root (free) whatever the rules gave it."""
    rv, lo, hi = widened_limits(character, clip_rotations, rotations)
    return _within(character, rv, lo, hi, clip_rotations, rotations)


def rotvec_offsets(character, rotations, clip_rotations):
    """How far local rotations ``rotations (..., J, 4)`` (a key pose) lie from
    ``clip_rotations`` (the clip's pose it was made from) in the limits' rotation-vector space:
    ``(..., J, 3)``, both read about the limits' centre (see :func:`blend_within_limits`)."""
    return read_rotvec(character, rotations) - read_rotvec(character, clip_rotations)


def blend_within_limits(character, clip_rotations, offsets_rv, free_rotations):
    """Local rotations ``(J, 4)``: the clip's ``clip_rotations (J, 4)`` moved by ``offsets_rv (J,
    3)`` in the limits' rotation-vector space (:func:`rotvec_offsets`), clamped into the limits
    widened to include the clip's pose; the root (free) takes ``free_rotations``.

    A blend of key poses made this way follows a straight line in the space the limits are a box
    in, so a path between two poses inside the limits stays inside and the clamp never bites
    (a quaternion slerp between them can leave the box through the half-turn shell, where the
    clamp of a rotation vector jumps between opposite faces)."""
    rv_ref = read_rotvec(character, clip_rotations)
    return _within(character, rv_ref + offsets_rv, *_widened(character, rv_ref), clip_rotations, free_rotations)


def max_limit_excess(character, rotations, reference_rotations):
    """Largest excursion (rad) of any limited joint past its limits widened by the reference."""
    limited = jnp.asarray([t in ("ball", "hinge") for t in character.skeleton.joint_types])[:, None]
    return jnp.max(jnp.where(limited, limit_excess(character, reference_rotations, rotations), 0.0))
