"""Joint limits: what a joint may do, where they come from (the character file, or anatomical
defaults about the reference pose), and the checks and clamps every stage applies.

Limits are on the local rotation vector (radians, the joint's frame), per component, ``lo, hi
(J, 3)``; hinges use the component along their axis. A clip's own pose never counts as past a
limit: the limits are widened to include it (:func:`widened_limits`).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import quaternion as quat
from .maths import take_rows
from .rig import Rig
from .skeleton import Skeleton

__all__ = ["JointLimits", "ANATOMICAL_LIMITS_DEG", "anatomical_limits", "widened_limits", "limit_excess",
           "limit_violation", "enforce_limits", "max_limit_excess"]


class JointLimits(eqx.Module):
    """Per-joint limits on the local rotation vector (radians, joint frame), ``lo, hi (J, 3)``.

    Hinges use the component along their axis. ``torque_nm (J,)`` is NaN where unknown.
    ``source`` says where they came from.
    """

    lo: Float[Array, "J 3"]
    hi: Float[Array, "J 3"]
    torque_nm: Float[Array, " J"]
    source: str = eqx.field(static=True)


#: Documented anatomical defaults (degrees, symmetric about the rest pose, per rotation-vector
#: component) for rigs whose files carry no limits. They bound the rule offsets added on top of
#: the clip pose, and are deliberately generous: the ranges of motion reported by the American
#: Academy of Orthopaedic Surgeons (Greene and Heckman 1994) rounded up.
ANATOMICAL_LIMITS_DEG = {
    "spine": 45.0, "neck": 70.0, "head": 70.0, "clavicle": 30.0, "upper_arm": 180.0, "forearm": 150.0,
    "hand": 80.0, "thigh": 120.0, "shin": 150.0, "foot": 50.0, "toe": 45.0, "pelvis": 180.0, "other": 180.0,
}


def anatomical_limits(skeleton: Skeleton, rig: Rig) -> JointLimits:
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
    return JointLimits(-rad, rad, np.full(J, np.nan), "anatomical defaults (anticipax.character.ANATOMICAL_LIMITS_DEG)")


def limit_violation(character, joints, q_local):
    """How far (rad, summed over components) local rotations ``q_local (..., n, 4)`` of
    ``joints`` (static) lie outside their limits."""
    rv = quat.to_rotvec(q_local)
    lo = take_rows(jnp.asarray(character.limits.lo, rv.dtype), joints)
    hi = take_rows(jnp.asarray(character.limits.hi, rv.dtype), joints)
    return jnp.sum(jax.nn.relu(lo - rv) + jax.nn.relu(rv - hi), -1)


def widened_limits(character, reference_rotations, rotations):
    """``(rv, lo, hi)``: the rotation vectors of ``rotations`` (on the branch nearest the
    reference's, so a joint near a half turn does not wrap) and the character's limits widened to
    include ``reference_rotations``, all ``(..., J, 3)``."""
    rv_ref = quat.to_rotvec(reference_rotations)
    rv = quat.to_rotvec_near(rotations, rv_ref)
    lo = jnp.minimum(jnp.asarray(character.limits.lo, rv.dtype), rv_ref)
    hi = jnp.maximum(jnp.asarray(character.limits.hi, rv.dtype), rv_ref)
    return rv, lo, hi


def limit_excess(character, reference_rotations, rotations):
    """How far (rad) each rotation-vector component of ``rotations (J, 4)`` lies past the
    character's limits widened to include ``reference_rotations``: ``(J, 3)``, zero inside."""
    rv, lo, hi = widened_limits(character, reference_rotations, rotations)
    return jax.nn.relu(lo - rv) + jax.nn.relu(rv - hi)


def enforce_limits(character, clip_rotations, rotations):
    """Clamp local rotations into the character's limits (widened to include the clip's own pose,
    which a rule never has to undo); hinges keep only their axis, fixed joints the clip's value,
    the root (free) whatever the rules gave it."""
    skel = character.skeleton
    rv, lo, hi = widened_limits(character, clip_rotations, rotations)
    axes = jnp.asarray(skel.hinge_axes, rv.dtype)
    is_hinge = jnp.asarray([t == "hinge" for t in skel.joint_types])[:, None]
    rv = jnp.where(is_hinge, jnp.sum(rv * axes, -1, keepdims=True) * axes, rv)
    rv = jnp.clip(rv, lo, hi)
    out = quat.from_rotvec(rv)
    free = jnp.asarray([t == "free" for t in skel.joint_types])[:, None]
    fixed = jnp.asarray([t == "fixed" for t in skel.joint_types])[:, None]
    return jnp.where(free, rotations, jnp.where(fixed, clip_rotations, out))


def max_limit_excess(character, rotations, reference_rotations):
    """Largest excursion (rad) of any limited joint past its limits widened by the reference."""
    limited = jnp.asarray([t in ("ball", "hinge") for t in character.skeleton.joint_types])[:, None]
    return jnp.max(jnp.where(limited, limit_excess(character, reference_rotations, rotations), 0.0))
