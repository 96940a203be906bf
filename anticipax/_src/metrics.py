"""Numbers that say whether a response is good: balance, feet, block, face, timing, smoothness,
and how much of the clip survives. Computed by :func:`~anticipax.respond.respond` (so they are
jittable, vmappable and differentiable with it) and used by tests, datasets and tuning.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from . import quaternion as quat
from .maths import safe_normalize
from .ik import ARM_SOFT_REACH
from .kinematics import ground
from .limits import max_limit_excess
from .threat import body_frame

__all__ = ["Metrics", "measure", "touched_joints", "CONTACT_HEIGHT_M", "sole_contacts", "summary"]

#: A sole point this close to the ground (the clip's floor) counts as touching it (foot skate).
CONTACT_HEIGHT_M = 0.02


def sole_contacts(soles, height_m: float = CONTACT_HEIGHT_M):
    """``(floor, on_ground)`` of a motion's sole points ``(T, 2, P, 3)`` (numpy, outside jit): the
    floor is the lowest sole point of the whole motion, and a point is on the ground within
    ``height_m`` of it, ``(T, 2, P)``."""
    soles = np.asarray(soles)
    floor = float(soles[..., 1].min())
    return floor, soles[..., 1] <= floor + height_m


class Metrics(eqx.Module):
    """Scalar measures of one response (per element under ``vmap``).

    - ``min_margin_m``: smallest balance margin (projected COM inside the support polygon's
      boundary, m) over the frames where the response holds both feet (0 when there are none);
      ``planted_frames``: how many such frames.
    - ``foot_skate_cm``: largest horizontal move of a sole point (every contact point of either
      foot: heel and toe alike) between consecutive response frames in which it touches the ground
      (within :data:`CONTACT_HEIGHT_M` of the clip's floor, its lowest sole point in the window), less the clip's own move of that point where it touches
      the ground in the clip too (the clip's skate is its own).
    - ``block_error_m (2,)``: each hand's distance, in the frame nearest contact, from its
      intercept line: the threat's path (the line of its motion at contact), or for a two-handed
      block the parallel line through the hand's intercept, half the hand spacing to the side; ``block_weight (2,)``: how much each arm blocks;
      ``block_reachable (2,)``: its intercept was within the arm's soft reach of the shoulder
      then (``1 - ik.ARM_SOFT_REACH`` of the arm's length: beyond it the arm is held back from
      straight by design), and the rules reached it inside the joint limits.
    - ``face_away_deg``: angle between where the face points at contact and the direction of the
      threat (0 facing it, 180 facing straight away); ``clip_face_away_deg``: the clip's.
    - ``startle_latency_s``: from the appearance to the frame whose neck, clavicles and lower
      spine are nearest the startle pose's (0 without a startle).
    - ``peak_angular_velocity_rps``, ``clip_peak_angular_velocity_rps``: the largest joint angular
      speed (local rotations, finite differences) in the window, response and clip;
      ``peak_jerk_rps3``, ``clip_peak_jerk_rps3``: the same for angular jerk.
    - ``untouched_deviation_rad``: the largest change the response makes to a joint that no rule and
      no solve touches (fingers, toes, wrists, head ...): zero up to rounding.
    - ``limit_excess_rad``: the largest excursion past a joint limit in the response's frames (the
      final frames', against the character's limits widened by the clip's range of motion and its
      pose at each frame; the balance solve's own, before the arms ease back and the clamps, is
      each frame's ``outcomes.limit_excess_rad``).
    - ``converged_fraction``: share of the response's frames whose balance solve converged;
      ``max_steps``: the most solver steps a frame took.
    """

    min_margin_m: Float[Array, ""]
    planted_frames: Int[Array, ""]
    foot_skate_cm: Float[Array, ""]
    block_error_m: Float[Array, " 2"]
    block_weight: Float[Array, " 2"]
    block_reachable: Bool[Array, " 2"]
    face_away_deg: Float[Array, ""]
    clip_face_away_deg: Float[Array, ""]
    startle_latency_s: Float[Array, ""]
    peak_angular_velocity_rps: Float[Array, ""]
    clip_peak_angular_velocity_rps: Float[Array, ""]
    peak_jerk_rps3: Float[Array, ""]
    clip_peak_jerk_rps3: Float[Array, ""]
    untouched_deviation_rad: Float[Array, ""]
    limit_excess_rad: Float[Array, ""]
    converged_fraction: Float[Array, ""]
    max_steps: Int[Array, ""]


def touched_joints(character) -> np.ndarray:
    """Static mask of the joints the rules or the solves may change (root, pelvis, spine, neck,
    clavicles, arms, legs and feet)."""
    rig = character.rig
    roles = [0, rig.pelvis, *rig.spine, rig.neck, *rig.clavicles, *rig.upper_arms, *rig.forearms, *rig.thighs,
             *rig.shins, *rig.feet]
    m = np.zeros(character.num_joints, bool)
    m[[j for j in roles if j >= 0]] = True
    return m


def _angular_velocity(rot, dt):
    """Local angular velocity vectors ``(W-1, J, 3)`` rad/s from rotations ``(W, J, 4)``."""
    return quat.to_rotvec(quat.multiply(quat.conjugate(rot[:-1]), rot[1:])) / dt


def _peaks(rot, dt):
    w = _angular_velocity(rot, dt)
    speed = jnp.sqrt(jnp.sum(w * w, -1) + 1e-30)
    jerk = (w[2:] - 2.0 * w[1:-1] + w[:-2]) / (dt * dt)
    return jnp.max(speed), jnp.max(jnp.sqrt(jnp.sum(jerk * jerk, -1) + 1e-30))


def _face_away(character, q, p, q_ref, toward):
    """Angle (deg) between the face and ``toward``: the face is the reference pose's body forward,
    turned by the head's rotation relative to the reference."""
    rig = character.rig
    _, axes = body_frame(character, q_ref, p)
    face = quat.rotate(quat.multiply(q[rig.head], quat.conjugate(q_ref[rig.head])), axes[0])
    c = jnp.clip(jnp.sum(safe_normalize(face) * safe_normalize(toward)), -1.0, 1.0)
    return jnp.degrees(jnp.arccos(c))


def measure(character, clip, final, times, tl, anticipation, w, planted, margin, outcomes, soles,
            clip_soles, final_world, clip_world) -> Metrics:
    """The :class:`Metrics` of a response window (see :func:`~anticipax.respond.respond`): ``clip``
    the poses underneath, ``final`` the response's, ``soles`` its sole points and ``clip_soles``
    the travelling clip's (whose own foot skate is not counted); ``final_world`` and
    ``clip_world`` the two's world transforms ``(q (W, J, 4), p (W, J, 3))``."""
    rig = character.rig
    dt = times[1] - times[0]
    dtype = times.dtype
    engaged = w.engaged
    # balance
    n_planted = jnp.sum(planted.astype(jnp.int32))
    min_margin = jnp.where(n_planted > 0, jnp.min(jnp.where(planted, margin, jnp.inf)), 0.0)
    # foot skate: sliding on the ground the response adds (the clip's own, where its foot touches
    # the ground too, is the clip's)
    # the ground, per sole point (heel and toe alike: a foot that pivots on its heel slides its toe)
    # the ground is the clip's own floor (its lowest sole point in the window), as in sole_contacts
    floor = jnp.min(clip_soles[..., 1])

    def sliding(s):
        height = s[..., 1] - floor  # (W, 2, P)
        touching = (height[1:] <= CONTACT_HEIGHT_M) & (height[:-1] <= CONTACT_HEIGHT_M)
        g = ground(s)  # (W, 2, P, 2)
        return touching, quat.safe_norm(g[1:] - g[:-1], axis=-1)

    touching, move = sliding(soles)
    clip_touching, clip_move = sliding(clip_soles)
    excess = jnp.maximum(move - jnp.where(clip_touching, clip_move, 0.0), 0.0)
    pair = (engaged[1:] | engaged[:-1])[:, None, None] & touching
    skate = 100.0 * jnp.max(jnp.where(pair, excess, 0.0))
    # at contact: block and face
    kc = jnp.argmin(jnp.abs(times - tl.contact_s))
    q, p = final_world[0][kc], final_world[1][kc]
    q_clip, p_clip = clip_world[0][kc], clip_world[1][kc]
    path_dir = anticipation.features.path_dir_world  # the threat's direction at contact
    hands = p[jnp.asarray(rig.hands)]
    block = anticipation.block
    # off the hand's intercept line: the path itself, or for a two-handed block the parallel line
    # through its intercept (half the hand spacing to the side)
    rel = hands - block.targets
    perp = rel - path_dir[None] * jnp.sum(rel * path_dir[None], -1, keepdims=True)
    block_err = quat.safe_norm(perp, axis=-1)
    ua, fa = jnp.asarray(rig.upper_arms), jnp.asarray(rig.forearms)
    arm = jnp.linalg.norm(p[fa] - p[ua], axis=-1) + jnp.linalg.norm(hands - p[fa], axis=-1)
    reachable = ((jnp.linalg.norm(block.targets - p[ua], axis=-1) <= (1.0 - ARM_SOFT_REACH) * arm) & block.reachable & ~block.limited
                 & (block.weights >= 0.5) & tl.active)
    toward = -anticipation.features.threat_dir_world
    face = _face_away(character, q, p, q_clip, toward)
    clip_face = _face_away(character, q_clip, p_clip, q_clip, toward)
    # startle timing, from the motion
    joints = jnp.asarray([rig.neck, *[c for c in rig.clavicles if c >= 0], *rig.spine[:-1]])
    key = jnp.broadcast_to(anticipation.startle.rotations[joints], final.rotations[:, joints].shape)
    dist = jnp.sum(quat.angle_between(final.rotations[:, joints], key), -1)
    window = engaged & (times <= tl.sustain_s)
    k_s = jnp.argmin(jnp.where(window, dist, jnp.inf))
    latency = jnp.where(tl.startle_on & tl.active, times[k_s] - tl.appear_s, 0.0)
    # smoothness, and what the response leaves alone
    av, jerk = _peaks(final.rotations, dt)
    av_clip, jerk_clip = _peaks(clip.rotations, dt)
    untouched = jnp.asarray(~touched_joints(character))
    dev = quat.angle_between(final.rotations, clip.rotations)  # (W, J)
    untouched_dev = jnp.max(jnp.where(untouched[None, :], dev, 0.0)) if bool(np.any(~touched_joints(character))) \
        else jnp.zeros((), dtype)
    n_eng = jnp.sum(engaged.astype(jnp.int32))
    conv = jnp.where(n_eng > 0, jnp.sum((outcomes.converged & engaged).astype(dtype)) / jnp.maximum(n_eng, 1).astype(dtype), 1.0)
    # the final frames' (after the arms' easing and the clamps), against the limits the response
    # keeps: the character's widened by the clip's range and its pose at each frame
    per_frame = jax.vmap(lambda q, c: max_limit_excess(character, q, c))(final.rotations, clip.rotations)
    excess = jnp.max(jnp.where(engaged, per_frame, 0.0))
    steps = jnp.max(jnp.where(engaged, outcomes.steps, 0))
    return Metrics(min_margin, n_planted, skate, block_err, block.weights, reachable, face, clip_face, latency,
                   av, av_clip, jerk, jerk_clip, untouched_dev, excess, conv, steps)


def summary(metrics: Metrics) -> dict:
    """The metrics of one response as plain Python numbers (for JSON and tables)."""
    out = {}
    for name in Metrics.__dataclass_fields__:
        v = np.asarray(getattr(metrics, name))
        out[name] = v.tolist() if v.ndim else v.item()
    return out
