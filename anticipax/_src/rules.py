"""The anticipation rules and their combination into a startle pose and a sustained pose.

From the method (../shared/reference/seed-anticipation-sketch.txt, "Anticipating a threat"):
rules gleaned from studies of defensive movement in monkeys and humans (Cooke and Graziano 2003;
King et al. 1965), parameterised by the threat's direction, relative size and relative speed,
combined into a *startle* response (about 80 ms after the threat appears) and a *sustained*
response. Each rule is a pure function of (character, pose, features, params) returning local
joint offsets (see :mod:`anticipax.ik`); they compose on top of the clip's own pose, so the clip's
style survives, and joint limits are enforced on the result.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from . import quaternion as quat
from .character import upper_body_mask
from .ik import bend_axes, compose_world, identity_offsets, offset_pose, parents_world, two_bone_ik, world_to_offset
from .kinematics import fk_transforms, foot_contact_points
from .limits import limit_violation
from .maths import deg, dist_to_line, highest, lowest, safe_normalize, smoothstep, take_rows
from .motion import Pose
from .params import RuleParams
from .threat import ThreatFeatures, body_frame

__all__ = ["lean", "turn", "recoil", "block", "startle", "BlockInfo"]


_UP = (0.0, 1.0, 0.0)


def _head_top(character, q, p):
    """Middle of the head: halfway from the head joint to the vertex."""
    h = character.rig.head
    return p[h] + quat.rotate(q[h], 0.5 * jnp.asarray(character.body.head_top_local_m, q.dtype))


def _upper_body_com(character, q, p):
    c = p + quat.rotate(q, jnp.asarray(character.body.com_local_m, q.dtype))
    m = jnp.asarray(character.body.masses_kg, q.dtype) * jnp.asarray(upper_body_mask(character), q.dtype)
    return jnp.sum(c * m[:, None], 0) / jnp.sum(m)


def _pose_world(character, pose: Pose):
    q, p = fk_transforms(character, pose)
    origin, axes = body_frame(character, q, p)
    return q, p, axes


def _chest_point(character, p, axes):
    """A point on the front of the chest: the top spine joint, pushed forward."""
    return p[character.rig.spine[-1]] + axes[0] * (0.08 * character.body.stature_m)


def _limbs_ik(character, q_world, p_world, offsets, chains, targets, poles, weights, rotations=None, swivels=12):
    """Two-bone IK of ``n`` limbs at once (one batched solve), ``chains = ((root, mid, end), ...)``
    (static; distinct joints) toward ``targets (n, 3)`` with ``poles (n, 3)``, composed into
    ``offsets`` with ``weights (n,)``. Returns ``(offsets, results)`` (a batched
    :class:`~anticipax.ik.TwoBoneResult`).

    With the pose's local ``rotations`` given, each elbow (knee) swivels about the root-target
    axis to the first of ``swivels`` poles, in order of distance from its pole, that keeps the
    root and middle joints inside their limits (or, failing that, the least violating one).
    """
    r, m, e = (tuple(int(c[k]) for c in chains) for k in range(3))
    n = len(chains)
    P = lambda x, index: take_rows(x, index)
    hinge = bend_axes(character, q_world, m)
    ik = jax.vmap(two_bone_ik)
    if rotations is not None and swivels > 1:
        axis = safe_normalize(targets - P(p_world, r))  # (n, 3)
        steps = [0.0] + [sg * k for k in range(1, swivels // 2 + 1) for sg in (1.0, -1.0)][: swivels - 1]
        ang = jnp.asarray(steps, q_world.dtype) * (jnp.pi / (swivels // 2))  # (K,)
        K = ang.shape[0]
        spin = quat.from_axis_angle(jnp.broadcast_to(axis[:, None], (n, K, 3)), jnp.broadcast_to(ang, (n, K)))
        cand_poles = quat.rotate(spin, jnp.broadcast_to(poles[:, None], (n, K, 3)))  # (n, K, 3)
        tile = lambda x: jnp.broadcast_to(x[:, None], (n, K, *x.shape[1:]))
        cands = jax.vmap(ik)(tile(P(p_world, r)), tile(P(p_world, m)), tile(P(p_world, e)), tile(targets), cand_poles,
                             tile(hinge))
        q_par_m = parents_world(character, q_world, m)
        q_par_r = parents_world(character, q_world, r)
        o_m = world_to_offset(tile(q_par_m), cands.delta_mid)
        o_r = world_to_offset(tile(q_par_r), cands.delta_root)
        q_m = quat.multiply(quat.multiply(o_m, tile(P(offsets, m))), tile(P(rotations, m)))
        q_r = quat.multiply(quat.multiply(o_r, tile(P(offsets, r))), tile(P(rotations, r)))
        viol = (jax.vmap(lambda q: limit_violation(character, r, q), in_axes=1, out_axes=1)(q_r)
                + jax.vmap(lambda q: limit_violation(character, m, q), in_axes=1, out_axes=1)(q_m))  # (n, K)
        # order of preference: the given pole first, then swivelling away from it
        k = jnp.argmax(viol <= 1e-9 + jnp.min(viol, axis=1, keepdims=True), axis=1)  # (n,)
        res = jax.tree_util.tree_map(lambda x: x[jnp.arange(n), k], cands)
    else:
        res = ik(P(p_world, r), P(p_world, m), P(p_world, e), targets, poles, hinge)
    ident = quat.identity((n,), q_world.dtype)
    d_mid = quat.slerp(ident, res.delta_mid, weights)
    d_root = quat.slerp(ident, res.delta_root, weights)
    # the middle joints first (their offsets do not depend on the roots' change: world_to_offset
    # uses the pose's parent frames)
    offsets = compose_world(offsets, character, q_world, m, d_mid)
    offsets = compose_world(offsets, character, q_world, r, d_root)
    return offsets, res


def lean(character, pose: Pose, feats: ThreatFeatures, params: RuleParams):
    """*"The first rule makes the character lean or pull away from the threat. The lean magnitude
    is dependent upon the threat size and the lean is distributed across the pelvis and the joints
    associated with the spine."*

    The trunk tilts about a horizontal axis by ``lean_max * tanh(lean_gain * size)``. Its direction
    is the one, among 16 around the compass (refined between neighbours), whose smaller gain in
    distance from the threat's path, of the head's and the upper-body COM's, anywhere on the way
    to the full ``lean_max``, is largest; where no direction gains
    anything (a path far below the shoulders) the lean fades out. The pelvis takes
    ``lean_pelvis_fraction`` (the thighs turn back so the legs keep their orientation), the spine
    joints share the rest.
    """
    rig = character.rig
    q, p, axes = _pose_world(character, pose)
    up = jnp.asarray(_UP, q.dtype)
    alpha_max = deg(params.lean_max_deg)
    pivot = p[rig.pelvis]
    pts = jnp.stack([_head_top(character, q, p), _upper_body_com(character, q, p)])  # (2, 3)
    ang = jnp.linspace(0.0, 2 * jnp.pi, 16, endpoint=False, dtype=q.dtype)
    dirs = jnp.stack([jnp.cos(ang), jnp.zeros_like(ang), jnp.sin(ang)], -1)  # (16, 3) horizontal
    ks = jnp.cross(jnp.broadcast_to(up, dirs.shape), dirs)
    # the two points moved as the lean will move them: part about the pelvis, the rest about
    # each spine joint in turn
    fp = params.lean_pelvis_fraction
    n_sp = len(rig.spine)

    def turn_about(x, centre, angle):
        Rf = quat.from_axis_angle(ks, jnp.broadcast_to(angle, ang.shape))
        Rb = jnp.broadcast_to(Rf[:, None, :], (*x.shape[:-1], 4))
        return centre + quat.rotate(Rb, x - centre)

    def moved_points(angle):
        x = jnp.broadcast_to(jnp.concatenate([pts, p[jnp.asarray(rig.spine)]])[None], (16, 2 + n_sp, 3))
        x = turn_about(x, jnp.broadcast_to(pivot, x.shape), angle * fp)
        for i in range(n_sp):
            x = turn_about(x, jnp.broadcast_to(x[:, 2 + i : 3 + i], x.shape), angle * (1.0 - fp) / n_sp)
        return x[:, :2]

    d0 = dist_to_line(pts, feats.closest_point_m, feats.path_dir_world)[None, :]
    # a direction is as good as its worst gain, over both points and over the way to the full
    # lean (a path can be crossed: far on the other side at the end, on it half way)
    gain = lowest(jnp.stack([
        lowest(dist_to_line(moved_points(alpha_max * s), feats.closest_point_m, feats.path_dir_world) - d0, axis=-1)
        for s in (0.25, 0.5, 0.75, 1.0)]), axis=0)
    # best of the 16, refined by a parabola through its neighbours (continuous within a basin;
    # a soft arg-max would average two good but opposite directions into a bad one)
    i = jnp.argmax(gain)
    g_m, g_0, g_p = gain[(i - 1) % 16], gain[i], gain[(i + 1) % 16]
    curv = g_m - 2.0 * g_0 + g_p
    step = 2 * jnp.pi / 16
    delta = jnp.clip(0.5 * (g_m - g_p) / jnp.where(curv < -1e-12, curv, -1e-12), -0.5, 0.5) * step
    phi = ang[i] + delta
    d = jnp.stack([jnp.cos(phi), jnp.zeros_like(phi), jnp.sin(phi)])
    k = safe_normalize(jnp.cross(up, d))
    # direction and fade are judged up to the largest lean, so neither depends on the threat size
    alpha = alpha_max * jnp.tanh(params.lean_gain * feats.size_rel_head) * smoothstep(highest(gain) / 0.0025)
    a_p = alpha * params.lean_pelvis_fraction
    a_s = alpha * (1.0 - params.lean_pelvis_fraction) / len(rig.spine)
    offsets = identity_offsets(character.num_joints, q.dtype)
    d_p = quat.from_axis_angle(k, a_p)
    d_s = quat.from_axis_angle(k, a_s)
    joints = (rig.pelvis, *rig.thighs, *rig.spine)
    deltas = jnp.stack([d_p, quat.conjugate(d_p), quat.conjugate(d_p)] + [d_s] * len(rig.spine))
    return compose_world(offsets, character, q, joints, deltas)


def _face_away_yaw(character, q, p, axes, feats, params):
    """Signed yaw (rad, about +Y) that turns the face away from the threat, and its size scale."""
    up = jnp.asarray(_UP, q.dtype)
    face = axes[0]
    toward = -feats.threat_dir_world
    t_h = toward - up * toward[1]
    h = jnp.minimum(quat.safe_norm(t_h), 1.0)
    t_h = safe_normalize(t_h)
    gamma = jnp.arctan2(jnp.sum(up * jnp.cross(face, t_h)), jnp.sum(face * t_h))  # face -> threat
    required = jnp.pi - jnp.abs(gamma)
    sign = -jnp.tanh(gamma / 0.15)
    amount = jnp.minimum(required, deg(params.turn_max_deg)) * jnp.tanh(params.turn_gain * feats.size_rel_head)
    return sign * amount * h


def turn(character, pose: Pose, feats: ThreatFeatures, params: RuleParams):
    """*"The second rule causes the character to turn away with the goal of orienting the face away
    from the threat. Here, we rotate the neck and possibly the spine (depending on the severity of
    the turn required) based on the threat size."*

    The yaw that would point the face straight away from the threat, capped at ``turn_max`` and
    scaled by ``tanh(turn_gain * size)``, goes to the neck up to ``turn_neck_max``; the rest is
    shared by the spine joints.
    """
    rig = character.rig
    q, p, axes = _pose_world(character, pose)
    up = jnp.asarray(_UP, q.dtype)
    psi = _face_away_yaw(character, q, p, axes, feats, params)
    n_max = deg(params.turn_neck_max_deg)
    psi_neck = jnp.clip(psi, -n_max, n_max)
    psi_spine = (psi - psi_neck) / len(rig.spine)
    offsets = identity_offsets(character.num_joints, q.dtype)
    deltas = jnp.stack([quat.from_axis_angle(up, psi_neck)] + [quat.from_axis_angle(up, psi_spine)] * len(rig.spine))
    return compose_world(offsets, character, q, (rig.neck, *rig.spine), deltas)


def _arm_pull(character, q, p, axes, fraction):
    """``(targets, poles)`` ``(2, 3)`` of the arms' IK that brings both hands ``fraction`` of the
    way to the chest (elbows out and down)."""
    chest = _chest_point(character, p, axes)
    up = jnp.asarray(_UP, q.dtype)
    hands = take_rows(p, character.rig.hands)
    targets = hands + fraction * (chest[None] - hands)
    side = jnp.asarray([-1.0, 1.0], q.dtype)[:, None]
    return targets, -up[None] + 0.6 * side * axes[2][None] - 0.3 * axes[0][None]


def _pull_arms(character, q, p, axes, offsets, fraction):
    """Bring both hands ``fraction`` of the way to the chest by IK (:func:`_arm_pull`)."""
    targets, poles = _arm_pull(character, q, p, axes, fraction)
    offsets, _ = _limbs_ik(character, q, p, offsets, character.rig.arm_chains, targets, poles, jnp.ones(2, q.dtype))
    return offsets


def _elevate_clavicles(character, q, p, offsets, angle):
    rig = character.rig
    up = jnp.asarray(_UP, q.dtype)
    for s in range(2):
        c = rig.clavicles[s]
        if c < 0:
            continue
        r = p[rig.upper_arms[s]] - p[c]
        offsets = compose_world(offsets, character, q, (c,), quat.from_axis_angle(safe_normalize(jnp.cross(r, up)), angle)[None])
    return offsets


def recoil(character, pose: Pose, feats: ThreatFeatures, params: RuleParams):
    """*"Third, a recoil rule pulls the free (non-supporting) extremities in, towards the body, and
    'buries' the head into the shoulders. Intuitively, the larger or more heavy the threat, the
    more the character recoils."*

    Amount ``recoil_max * tanh(recoil_gain * (size + recoil_mass_weight * mass))``: both hands move
    that fraction of the way to the chest and a lifted foot (sole higher than the other foot's by
    ``free_foot_height_m``) half that toward its hip, by two-bone IK; the neck flexes and the
    clavicles (where the rig has them) elevate by their angles times the amount.
    """
    rig = character.rig
    q, p, axes = _pose_world(character, pose)
    amount = params.recoil_max * jnp.tanh(params.recoil_gain * (feats.size_rel_head + params.recoil_mass_weight * feats.mass_rel))
    offsets = identity_offsets(character.num_joints, q.dtype)
    neck = quat.from_axis_angle(axes[2], -deg(params.recoil_neck_deg) * amount)
    offsets = compose_world(offsets, character, q, (rig.neck,), neck[None])
    offsets = _elevate_clavicles(character, q, p, offsets, deg(params.recoil_clavicle_deg) * amount)
    arm_targets, arm_poles = _arm_pull(character, q, p, axes, amount)
    soles = foot_contact_points(character, pose)  # (2, P, 3)
    height = lowest(soles[..., 1], axis=-1)
    height = height - lowest(height)  # above the lower foot (clips stand on floors of their own)
    free = smoothstep((height - params.free_foot_height_m) / 0.05)
    feet = take_rows(p, rig.feet)
    targets = feet + 0.5 * amount * (take_rows(p, rig.thighs) - feet)
    # the arms and the legs in one batched IK (distinct joints, the same pose's frames)
    offsets, _ = _limbs_ik(character, q, p, offsets, (*rig.arm_chains, *rig.leg_chains),
                           jnp.concatenate([arm_targets, targets]), jnp.concatenate([arm_poles, jnp.stack([axes[0], axes[0]])]),
                           jnp.concatenate([jnp.ones(2, q.dtype), free]))
    return offsets


class BlockInfo(eqx.Module):
    """Where the hands were sent: ``targets (2, 3)`` world (left, right), ``weights (2,)`` how much
    each arm blocks, ``reachable (2,)`` whether its target was within the arm's reach,
    ``ik_error_m (2,)`` hand to target after the IK, ``error_m (2,)`` in the final pose (joint
    limits enforced), ``limited (2,)`` a reachable target the joint limits kept the hand from
    (final error over 2 cm)."""

    targets: Float[Array, "2 3"]
    weights: Float[Array, " 2"]
    reachable: Bool[Array, " 2"]
    ik_error_m: Float[Array, " 2"]
    error_m: Float[Array, " 2"]
    limited: Bool[Array, " 2"]


def block_targets(character, q, p, axes, feats: ThreatFeatures, params: RuleParams):
    """Intercept points on the threat's path and which arms block (see :func:`block`)."""
    incoming = -feats.threat_dir_world
    sin_az = jnp.sum(incoming * axes[2])  # + from the right
    b = jnp.sin(deg(params.block_frontal_deg))
    eps = 0.1
    # no blocking behind the back: fade out past block_rear_deg of azimuth
    cos_az = jnp.sum(incoming * axes[0]) / jnp.maximum(jnp.linalg.norm(incoming - axes[1] * incoming[1]), 1e-9)
    front = smoothstep((cos_az - jnp.cos(deg(params.block_rear_deg))) / 0.15 + 0.5)
    w_right = smoothstep((sin_az + b) / (2 * eps) + 0.5) * front
    w_left = smoothstep((b - sin_az) / (2 * eps) + 0.5) * front
    D = params.block_reach_m + params.block_reach_per_size_m * feats.size_rel_head
    # on the threat's path, D back from where it would touch the body
    path = feats.path_dir_world
    P = feats.closest_point_m - path * D
    side = safe_normalize(axes[2] - path * jnp.sum(axes[2] * path))
    half = 0.5 * params.block_hand_spacing_m
    t_left = P - side * half * w_right
    t_right = P + side * half * w_left
    return jnp.stack([t_left, t_right]), jnp.stack([w_left, w_right])


def block(character, pose: Pose, feats: ThreatFeatures, params: RuleParams):
    """*"Last, a blocking component moves the arms to intercept the threat using inverse kinematics
    (IK). The perceived size of the threat determines how far the character reaches away from the
    body to intercept the threat."*

    The hands go to the threat's path, ``block_reach_m + block_reach_per_size_m * size`` in front
    of the body point it targets, by analytic two-bone IK with the elbows pointing down and out.
    The arm on the threat's side blocks; within ``block_frontal_deg`` of straight ahead both do,
    side by side; from behind (azimuth past ``block_rear_deg``) neither. The elbow swivels away
    from its preferred pole where that keeps the shoulder inside its limits.
    Returns ``(offsets, BlockInfo)``.
    """
    rig = character.rig
    q, p, axes = _pose_world(character, pose)
    up = jnp.asarray(_UP, q.dtype)
    targets, weights = block_targets(character, q, p, axes, feats, params)
    offsets = identity_offsets(character.num_joints, q.dtype)
    side = jnp.asarray([-1.0, 1.0], q.dtype)[:, None]
    poles = -up[None] + 0.8 * side * axes[2][None]
    offsets, res = _limbs_ik(character, q, p, offsets, rig.arm_chains, targets, poles, weights,
                             rotations=pose.rotations)
    _, p_new = fk_transforms(character, offset_pose(pose, offsets))
    ik_err = quat.safe_norm(p_new[jnp.asarray(rig.hands)] - targets, axis=-1)
    reach = res.reachable
    return offsets, BlockInfo(targets, weights, reach, ik_err, ik_err, jnp.zeros(2, bool))


def startle(character, pose: Pose, feats: ThreatFeatures, params: RuleParams):
    """The startle: *"a symmetric flinch"* reached about 80 ms after the threat appears (EMG
    startle onsets in humans are 55-83 ms): head forward and down, shoulders up, elbows flexed,
    trunk flexed, knees bent, all scaled by ``tanh(urgency / startle_urgency_ref)`` where urgency
    is the relative speed over the time to contact.
    """
    rig = character.rig
    q, p, axes = _pose_world(character, pose)
    s = jnp.tanh(feats.urgency / params.startle_urgency_ref)
    right = axes[2]
    offsets = identity_offsets(character.num_joints, q.dtype)
    trunk = quat.from_axis_angle(right, -deg(params.startle_trunk_deg) * s / len(rig.spine))
    deltas = jnp.stack([quat.from_axis_angle(right, -deg(params.startle_neck_deg) * s)] + [trunk] * len(rig.spine))
    offsets = compose_world(offsets, character, q, (rig.neck, *rig.spine), deltas)
    offsets = _elevate_clavicles(character, q, p, offsets, deg(params.startle_clavicle_deg) * s)
    offsets = _pull_arms(character, q, p, axes, offsets, params.startle_arm_pull * s)
    # knee flexion moves the foot back: about a hinge's bend axis, else the body's -right
    bend = bend_axes(character, q, rig.shins)
    is_hinge = np.asarray([character.skeleton.joint_types[j] == "hinge" for j in rig.shins])[:, None]
    axis = jnp.where(is_hinge, bend, -right[None])
    knees = quat.from_axis_angle(axis, jnp.broadcast_to(deg(params.startle_knee_deg) * s, (2,)))
    return compose_world(offsets, character, q, rig.shins, knees)


