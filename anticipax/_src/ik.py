"""Analytic inverse kinematics and the plumbing that turns world-space rotations into joint offsets.

Offsets are local: a rule returns, per joint, a quaternion ``o`` that multiplies the clip's local
rotation on the left (``q_new = o * q_clip``), i.e. a rotation in the parent's frame, so the
joint's subtree turns about the joint. :func:`world_to_offset` converts a rotation wanted in the
world into that form.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from . import quaternion as quat
from .maths import put_rows, safe_normalize, smoothstep, take_rows

__all__ = ["world_to_offset", "apply_offsets", "aim_rotation", "two_bone_ik", "TwoBoneResult", "identity_offsets",
           "parents_world", "compose_world", "bend_axes", "offset_pose", "soft_reach", "continued_bend_planes"]


def world_to_offset(q_parent_world, delta_world):
    """Local offset (parent frame) that turns a joint's subtree by ``delta_world`` about the joint."""
    return quat.multiply(quat.conjugate(q_parent_world), quat.multiply(delta_world, q_parent_world))


def apply_offsets(rotations, offsets):
    """``o * q`` for every joint: ``rotations, offsets (..., J, 4)``."""
    return quat.normalize(quat.multiply(offsets, rotations))


def aim_rotation(a, b):
    """Shortest rotation taking direction ``a`` onto direction ``b`` (``(..., 3)``, any length).

    Finite everywhere: parallel inputs give identity, antiparallel ones a half turn about an axis
    perpendicular to ``a``.
    """
    a = safe_normalize(a)
    b = safe_normalize(b)
    d = jnp.sum(a * b, -1, keepdims=True)
    axis = jnp.cross(a, b)
    # antiparallel: any axis perpendicular to a
    alt = jnp.cross(a, jnp.broadcast_to(jnp.asarray([1.0, 0.0, 0.0], a.dtype), a.shape))
    alt = jnp.where(jnp.sum(alt * alt, -1, keepdims=True) < 1e-6,
                    jnp.cross(a, jnp.broadcast_to(jnp.asarray([0.0, 1.0, 0.0], a.dtype), a.shape)), alt)
    near_anti = d < -1.0 + 1e-6
    q = jnp.concatenate([1.0 + d, axis], axis=-1)
    q = jnp.where(near_anti, jnp.concatenate([jnp.zeros_like(d), safe_normalize(alt)], -1), q)
    return quat.normalize(q)


#: of an arm's length: where soft IK starts to hold a reaching arm back from straight. A hand
#: target moving out of reach then straightens the elbow gradually, never snapping it straight in
#: the frame it passes the arm's length; a target beyond ``1 - ARM_SOFT_REACH`` of the length is
#: missed by design (the arm points at it, held back from straight: at the arm's length, by
#: 5.5 % of it, the elbow bent 38 degrees).
ARM_SOFT_REACH = 0.15


def soft_reach(d, reach, band):
    """Soft IK: the distance a limb of ``reach`` is asked to span for a target ``d`` away,
    unchanged up to ``reach - band`` and then approaching ``reach`` exponentially (a continuous
    slope), so that the middle joint straightens at a bounded rate and comes to rest gradually as
    a target moves out of reach, instead of snapping straight and stopping dead. ``band <= 0``
    leaves ``d`` as it is."""
    band = jnp.asarray(band, jnp.result_type(d))
    safe = jnp.where(band > 0, band, 1.0)
    start = reach - band
    soft = start + band * (1.0 - jnp.exp(-jax.nn.relu(d - start) / safe))
    return jnp.where((band > 0) & (d > start), soft, d)


class TwoBoneResult(eqx.Module):
    """World rotations to apply at the root joint (``delta_root``) and the middle joint
    (``delta_mid``, about the bend axis) and whether the target was within reach."""

    delta_root: Float[Array, "*b 4"]
    delta_mid: Float[Array, "*b 4"]
    reachable: Bool[Array, "*b"]
    end_world: Float[Array, "*b 3"]  # where the end effector lands


_STRAIGHT_RAD = 0.2  # a ball joint bent less than this bends toward its pole rather than in its own plane


def _bend_plane(u, pole):
    """The normal ``n`` of the plane through the upper bone ``u`` in which a limb bends so that its
    middle joint points toward ``pole`` (the convention of ``cross(u, f)`` for a bent limb), or
    about some axis perpendicular to ``u`` where ``pole`` is along it."""
    n = jnp.cross(pole, u)
    alt = jnp.cross(jnp.broadcast_to(jnp.asarray([1.0, 0.0, 0.0], u.dtype), u.shape), u)
    alt = jnp.where(jnp.sum(alt * alt, -1, keepdims=True) < 1e-6 * jnp.sum(u * u, -1, keepdims=True),
                    jnp.cross(jnp.broadcast_to(jnp.asarray([0.0, 0.0, 1.0], u.dtype), u.shape), u), alt)
    small = jnp.sum(n * n, -1, keepdims=True) <= 1e-12 * jnp.sum(u * u, -1, keepdims=True) * jnp.sum(pole * pole, -1,
                                                                                                     keepdims=True)
    return safe_normalize(jnp.where(small, alt, n))


def _bend_to(u, f, n, bend):
    """The shortest rotation of the lower bone ``f`` onto the direction at angle ``bend`` from
    the upper bone ``u``, turned from it about ``n`` (perpendicular to ``u``): it keeps the
    joint's twist, and is the rotation about ``n`` when ``n`` is the plane of ``u`` and ``f``."""
    u_hat = safe_normalize(u)
    want = jnp.cos(bend)[..., None] * u_hat + jnp.sin(bend)[..., None] * jnp.cross(n, u_hat)
    return aim_rotation(f, want)


def two_bone_ik(root, mid, end, target, pole, hinge_axis=None, reach_margin=1e-4, swivel=True,
                bend_pole=None, fade_half_turn=False, soft=0.0, plane=None) -> TwoBoneResult:
    """Analytic two-bone IK (shoulder-elbow-wrist, hip-knee-ankle) in world space.

    ``root, mid, end, target (..., 3)`` positions; ``pole (..., 3)`` the direction the middle joint
    should point to (elbows out and down, knees forward); ``hinge_axis`` the middle joint's bend axis
    in the world if it is a hinge (then the bend is about that axis only; positive angles bend; a
    zero axis means a ball joint, so limbs of both kinds run through one batched call).
    Unreachable targets get the limb stretched toward them (``reachable`` False). The chain bends
    by the law of cosines, the root aims the end at the target, then swivels about the root-target
    axis to put the middle joint toward ``pole``. With ``swivel=False`` it does not swivel: the
    limb moves by the smallest rotation that reaches (``pole`` is ignored), which changes a pose
    least and stays continuous along a path of targets. A ball joint bends in the plane it is
    bent in; within ``_STRAIGHT_RAD`` of straight, where that plane is noise, the plane turns
    smoothly to the one toward ``bend_pole`` (default ``pole``), so a limb passing through
    straight does not flip its bend. With ``fade_half_turn`` the swivel ``psi`` toward the pole
    is taken as ``psi (1 + cos psi) / 2``: whole near zero, none at a half turn, where a middle
    joint pointing away from its pole could swivel either way (a jump of a half turn between
    neighbouring frames), continuous in between. ``swivel`` and ``fade_half_turn`` may also be
    boolean arrays (per limb of a batch: limbs of both kinds in one call). ``soft`` (a fraction
    of the limb's length, per limb if an array) softens the reach (:func:`soft_reach`): a target
    in the last ``soft`` of the reach or beyond it is approached by a limb that straightens
    gradually, and is missed by at most ``0.37 soft`` of the length at full reach. ``plane``
    ``(..., 3)``, where given and not along the upper bone, is a ball joint's bend-plane normal
    (the convention of ``cross(upper, lower)``) in place of its own: a plane carried over the
    frames of a motion (:func:`continued_bend_planes`), which keeps the side a limb bends to
    where the pose's own plane turns over as the limb passes through straight.
    """
    u = mid - root
    f = end - mid
    a = jnp.linalg.norm(u, axis=-1)
    b = jnp.linalg.norm(f, axis=-1)
    to_t = target - root
    dist = quat.safe_norm(to_t, axis=-1)
    lo = jnp.abs(a - b) + reach_margin
    hi = a + b - reach_margin
    reachable = (dist <= hi) & (dist >= lo)
    d = jnp.clip(soft_reach(dist, hi, soft * (a + b)), lo, hi)
    # current and wanted bend angle (0 = straight)
    # arccos has an infinite slope at +-1: keep clear of it by a few ulps of the working precision
    # (1 - 1e-12 is 1 in float32)
    edge = 1.0 - max(1e-12, 16.0 * float(jnp.finfo(jnp.result_type(u)).eps))
    cos_cur = jnp.sum(safe_normalize(u) * safe_normalize(f), -1)
    bend_cur = jnp.arccos(jnp.clip(cos_cur, -edge, edge))
    cos_int = (a * a + b * b - d * d) / jnp.maximum(2 * a * b, 1e-12)
    bend_des = jnp.pi - jnp.arccos(jnp.clip(cos_int, -edge, edge))
    n_plane = jnp.cross(u, f)
    # a ball joint bends in its own plane; near straight that plane is noise, so the bend plane
    # turns smoothly to the one through the pole (bend_pole) as the limb straightens
    toward = _bend_plane(u, pole if bend_pole is None else bend_pole)
    w_own = smoothstep(bend_cur / _STRAIGHT_RAD)[..., None]
    n_ball = safe_normalize(w_own * safe_normalize(n_plane) + (1.0 - w_own) * toward)
    if plane is not None:
        u_hat = safe_normalize(u)
        given = plane - u_hat * jnp.sum(plane * u_hat, -1, keepdims=True)
        ok = jnp.sum(given * given, -1, keepdims=True) > 1e-12
        n_ball = jnp.where(ok, safe_normalize(given), n_ball)
    delta_mid = _bend_to(u, f, n_ball, bend_des)
    if hinge_axis is not None:
        # a zero axis marks a ball joint, so limbs of both kinds share one batched call
        n_hinge = safe_normalize(hinge_axis)
        is_hinge = jnp.sum(hinge_axis * hinge_axis, -1) > 0
        # with a hinge the bend is signed: positive rotation about the axis bends
        s = jnp.sign(jnp.sum(n_plane * n_hinge, -1))
        bend_signed = jnp.where(s < 0, -bend_cur, bend_cur)
        delta_mid = jnp.where(is_hinge[..., None], quat.from_axis_angle(n_hinge, bend_des - bend_signed), delta_mid)
    end_bent = mid + quat.rotate(delta_mid, f)
    aim = aim_rotation(end_bent - root, to_t)
    mid_aimed = root + quat.rotate(aim, u)
    axis = safe_normalize(to_t)
    e_perp = (mid_aimed - root) - axis * jnp.sum((mid_aimed - root) * axis, -1, keepdims=True)
    p_perp = pole - axis * jnp.sum(pole * axis, -1, keepdims=True)
    if swivel is not False:
        ok = (jnp.sum(e_perp * e_perp, -1) > 1e-12) & (jnp.sum(p_perp * p_perp, -1) > 1e-12)
        # arctan2's gradient at (0, 0) is NaN: feed it a safe pair where the swivel is undefined
        sin_p = jnp.where(ok, jnp.sum(axis * jnp.cross(e_perp, p_perp), -1), 0.0)
        cos_p = jnp.where(ok, jnp.sum(e_perp * p_perp, -1), 1.0)
        psi = jnp.where(ok, jnp.arctan2(sin_p, cos_p), 0.0)
        if fade_half_turn is not False:
            psi = jnp.where(fade_half_turn, psi * 0.5 * (1.0 + jnp.cos(psi)), psi)
        if swivel is not True:
            psi = jnp.where(swivel, psi, 0.0)
        delta_root = quat.multiply(quat.from_axis_angle(axis, psi), aim)
    else:
        delta_root = aim
    end_world = root + quat.rotate(delta_root, end_bent - root)
    return TwoBoneResult(delta_root, delta_mid, reachable, end_world)


def continued_bend_planes(upper, lower, fallback, drive):
    """Bend-plane normals ``(T, n, 3)`` of ``n`` limbs over ``T`` frames of a motion (upper and
    lower bone vectors ``upper, lower (T, n, 3)``), continuous in time, for limbs driven by IK
    with weight ``drive (T, n)`` (0: the limb keeps its pose). The carried plane is each frame's
    own plane ``cross(upper, lower)`` turned to the side of the previous frame's (a ball joint
    passing through straight turns its own plane over, and a limb bent by IK in that plane would
    swing to the other side in one frame), and where the limb is within ``_STRAIGHT_RAD`` of
    straight (its plane is noise) the previous frame's, carried on (a scan over frames); it
    starts again from the frame's own (``fallback (T, n, 3)`` as the limb nears straight) where
    the limb is not driven. The plane returned is the carried one turned about the upper bone
    toward the frame's own by ``1 - drive`` of the angle between them: the carried plane where
    the limb is driven wholly, its own where it is not, and between them as the drive comes in
    and goes (a limb handed back to its pose turns back to its own side over the hand-over)."""
    cos_b = jnp.sum(safe_normalize(upper) * safe_normalize(lower), -1)
    w = smoothstep(jnp.arccos(jnp.clip(cos_b, -1.0, 1.0)) / _STRAIGHT_RAD)[..., None]
    own = safe_normalize(jnp.cross(upper, lower))
    start = safe_normalize(w * own + (1.0 - w) * fallback)  # (T, n, 3)
    u_hat = safe_normalize(upper)

    def step(prev, x):
        n, wt, u, st, free = x
        n = jnp.where(jnp.sum(n * prev, -1, keepdims=True) < 0, -n, n)
        carried = safe_normalize(prev - u * jnp.sum(prev * u, -1, keepdims=True))
        out = safe_normalize(wt * n + (1.0 - wt) * carried)
        out = jnp.where(jnp.sum(out * out, -1, keepdims=True) > 0.5, out, st)
        out = jnp.where(free[..., None], st, out)
        return out, out

    _, carried = jax.lax.scan(step, start[0], (own, w, u_hat, start, drive <= 0.0))
    # turned toward the frame's own plane (start) about the upper bone by (1 - drive) of the gap
    sin_g = jnp.sum(u_hat * jnp.cross(carried, start), -1)
    cos_g = jnp.sum(carried * start, -1)
    ok = (sin_g * sin_g + cos_g * cos_g) > 1e-12
    # unwrapped over the frames: a gap near half a turn keeps the way it turns (its sign is noise)
    gap = jnp.unwrap(jnp.arctan2(jnp.where(ok, sin_g, 0.0), jnp.where(ok, cos_g, 1.0)), axis=0)
    turn = (1.0 - jnp.clip(drive, 0.0, 1.0)) * gap
    return quat.rotate(quat.from_axis_angle(u_hat, turn), carried)


def identity_offsets(num_joints: int, dtype):
    """Offsets that change nothing: identity rotations ``(J, 4)``."""
    return quat.identity((num_joints,), dtype)


def parents_world(character, q_world, joints):
    """World rotations ``(n, 4)`` of the parents of ``joints`` (static; identity above the root)."""
    parents = [character.skeleton.parents[j] for j in joints]
    ident = quat.identity((), q_world.dtype)
    return jnp.stack([q_world[p] if p >= 0 else ident for p in parents])


def compose_world(offsets, character, q_world, joints, deltas_world):
    """Compose world-space rotations ``deltas_world (n, 4)`` about distinct ``joints`` (static), at
    the pose of world rotations ``q_world``, into the local ``offsets`` (each turns its joint's
    subtree about the joint), in one batched update."""
    o = world_to_offset(parents_world(character, q_world, joints), deltas_world)
    return put_rows(offsets, joints, quat.multiply(o, take_rows(offsets, joints)))


def bend_axes(character, q_world, joints):
    """World bend axes ``(n, 3)`` of ``joints`` (static): a hinge's axis, signed so that a
    positive rotation about it bends the joint, or zero for a ball joint (see :func:`two_bone_ik`)."""
    skel = character.skeleton
    is_hinge = np.asarray([skel.joint_types[j] == "hinge" for j in joints])
    if not is_hinge.any():
        return jnp.zeros((len(joints), 3), q_world.dtype)
    a_local = take_rows(jnp.asarray(skel.hinge_axes, q_world.dtype), joints)
    # the side of zero the joint's range lies on (humanoid3d's knees bend negatively): the middle
    # of the range, not the sign of one end, which a clip that overextends its knee a little
    # (the limits widened to its range, with_clip_range) moves past zero
    lim = character.limits
    mid = jnp.sum(take_rows(jnp.asarray(lim.hi, q_world.dtype) + jnp.asarray(lim.lo, q_world.dtype), joints)
                  * jnp.abs(a_local), -1)
    sign = jnp.where(mid < 0, -1.0, 1.0)
    axes = sign[:, None] * quat.rotate(take_rows(q_world, joints), a_local)
    return jnp.where(is_hinge[:, None], axes, 0.0)


def offset_pose(pose, offsets):
    """``pose`` with its local rotations turned by ``offsets (J, 4)`` (:func:`apply_offsets`)."""
    return type(pose)(pose.root_position, apply_offsets(pose.rotations, offsets), pose.translations)
