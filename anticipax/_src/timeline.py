"""The response's timeline: when each key pose is reached, and what every frame blends.

From the method (../shared/reference/seed-anticipation-sketch.txt, "Motion generation"): *"we
interpolate from a motion capture sequence to the target anticipation pose and back again (after
the threat has been averted). We also include an intermediate 'startle' pose (if the animator
chooses) just following (~80ms after) the threat's appearance"*, blending joint angles by slerp,
with *"IK to guide the hand trajectories along straight-line paths"*.

Phases, on the clip's clock (seconds)::

    appear ──► startle ──► sustain ─────── contact ── release ──► end
       clip → startle   startle → sustained   held            sustained → clip

``settle = appear + plant_lookahead_s`` (both feet down, the COM on its target);
``startle = appear + startle_latency_s``; ``sustain = contact - sustain_lead_s`` (never sooner
than the startle latency after the threat appears); ``release = max(contact, sustain) + hold_s``;
``end = release + return_s``. The startle is left out (the clip blends straight to the sustained
pose) when the caller asks or when less than ``startle_min_gap_s`` would separate it from the
sustained pose. Every weight is a minimum-jerk ramp (zero velocity and acceleration at both ends).
Joint rotations blend as offsets on the clip, which keeps playing underneath.

All functions are pure JAX on one threat; ``t`` may carry frame axes.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from . import quaternion as quat
from .kinematics import ground
from .maths import minimum_jerk
from .params import RuleParams

__all__ = ["response_window_s", "Timeline", "Weights", "make_timeline", "weights", "minimum_jerk", "blend_offsets", "hand_paths",
           "foot_paths"]


_LANDING_CLEARANCE_M = 0.03  # a landing foot keeps this much of the ground until over its spot


def _ramp(t, t0, t1):
    """Minimum-jerk ramp from 0 at ``t0`` to 1 at ``t1`` (a step at ``t0`` when they coincide)."""
    span = t1 - t0
    return minimum_jerk((t - t0) / jnp.where(span > 1e-9, span, 1e-9))


class Timeline(eqx.Module):
    """Phase times (s, clip clock) of one response, and how they were decided.

    ``startle_on``: the startle pose is part of the response; ``late``: the sustained pose comes
    after contact (the threat arrives sooner than the character can react); ``compressed``: the
    return was shortened to end inside the response window (or the clip); ``active``: the threat
    hits, so there is a response at all (a miss leaves the clip untouched)."""

    appear_s: Float[Array, ""]
    settle_s: Float[Array, ""]
    startle_s: Float[Array, ""]
    sustain_s: Float[Array, ""]
    contact_s: Float[Array, ""]
    release_s: Float[Array, ""]
    end_s: Float[Array, ""]
    startle_on: Bool[Array, ""]
    late: Bool[Array, ""]
    compressed: Bool[Array, ""]
    active: Bool[Array, ""]


def make_timeline(appear_s, contact_s, hit, params, startle: bool = True, end_limit_s=None) -> Timeline:
    """The phase times for a threat appearing at ``appear_s`` and arriving at ``contact_s``
    (``hit``: it arrives at all). ``end_limit_s``: the latest time the return may end (the end
    of the response window); a longer return is compressed to fit."""
    t_a = jnp.asarray(appear_s)
    t_c = jnp.asarray(contact_s, t_a.dtype)
    t_s = t_a + params.startle_latency_s
    want = t_c - params.sustain_lead_s
    on = jnp.asarray(bool(startle)) & (want - t_s >= params.startle_min_gap_s)
    t_p = jnp.maximum(want, t_s)
    t_r = jnp.maximum(t_c, t_p) + params.hold_s
    t_e = t_r + params.return_s
    compressed = jnp.asarray(False)
    if end_limit_s is not None:
        limit = jnp.asarray(end_limit_s, t_a.dtype)
        compressed = t_e > limit
        t_e = jnp.minimum(t_e, limit)
        t_r = jnp.minimum(t_r, t_e)
    settle = jnp.minimum(t_a + params.plant_lookahead_s, t_r)
    return Timeline(t_a, settle, t_s, t_p, t_c, t_r, t_e, on, t_p > t_c, compressed, jnp.asarray(hit))


class Weights(eqx.Module):
    """Blend weights at times ``t`` (each shaped like ``t``).

    ``startle``, ``sustained``: the offsets at a frame are ``slerp(slerp(1, startle_offsets,
    startle), sustained_offsets, sustained)``; ``balance``: how far the COM target has moved from
    the clip's COM to the braced target (reached when the feet have settled); ``resume``: how far
    the clip underneath has gone back from the halted clip to the travelling one (0 until release,
    1 from the end of the return on); ``engaged``: the frame belongs to the response (strictly
    between appearance and the end of the return, for a threat that hits)."""

    startle: Float[Array, "*t"]
    sustained: Float[Array, "*t"]
    balance: Float[Array, "*t"]
    resume: Float[Array, "*t"]
    engaged: Bool[Array, "*t"]


def weights(tl: Timeline, t) -> Weights:
    """The blend weights of :class:`Weights` at clip times ``t``."""
    before_release = t < tl.release_s
    ws = jnp.where(tl.startle_on & before_release, _ramp(t, tl.appear_s, tl.startle_s), 0.0)
    approach = jnp.where(tl.startle_on, _ramp(t, tl.startle_s, tl.sustain_s), _ramp(t, tl.appear_s, tl.sustain_s))
    back = 1.0 - _ramp(t, tl.release_s, tl.end_s)
    wp = jnp.where(before_release, approach, back)
    wb = jnp.where(before_release, _ramp(t, tl.appear_s, tl.settle_s), back)
    engaged = tl.active & (t > tl.appear_s) & (t < tl.end_s)
    off = lambda w: jnp.where(engaged, w, 0.0)
    resume = jnp.where(tl.active, _ramp(t, tl.release_s, tl.end_s), 1.0)  # a miss: the clip itself
    return Weights(off(ws), off(wp), off(wb), resume, engaged)


def blend_offsets(w: Weights, startle_offsets, sustained_offsets):
    """Per-frame local offsets ``(..., J, 4)`` from the two key poses' offsets ``(J, 4)``."""
    shape = (*w.startle.shape, *startle_offsets.shape)
    ident = quat.identity(shape[:-1], startle_offsets.dtype)
    s = quat.slerp(ident, jnp.broadcast_to(startle_offsets, shape), w.startle[..., None])
    return quat.slerp(s, jnp.broadcast_to(sustained_offsets, shape), w.sustained[..., None])


def hand_paths(w: Weights, clip_hands, startle_hands, sustained_hands):
    """World hand targets ``(..., 2, 3)``: from the clip's hands ``clip_hands (..., 2, 3)`` to
    ``startle_hands (2, 3)``, then in straight lines to ``sustained_hands (2, 3)`` (the block's
    intercepts), held, and back to the clip's."""
    base = clip_hands + w.startle[..., None, None] * (jnp.broadcast_to(startle_hands, clip_hands.shape) - clip_hands)
    return base + w.sustained[..., None, None] * (jnp.broadcast_to(sustained_hands, base.shape) - base)


def foot_paths(tl: Timeline, t, support, clip_foot_rot, clip_foot_pos, params, back_foot_pos=None):
    """Where each foot is at times ``t (W,)``: ``(rotations (W, 2, 4), positions (W, 2, 3))``.

    ``support`` is the :class:`~anticipax.balance.Support` planted when the threat appears; the
    clip's feet at the same times are ``clip_foot_rot (W, 2, 4)``, ``clip_foot_pos (W, 2, 3)``,
    and ``back_foot_pos`` (default the same) where the feet return to (the clip as it resumes).
    A foot held where the clip has it stays from the appearance on; a foot that was in the air
    goes down to its landing spot over ``plant_lookahead_s``. Both stay until release; then each
    foot steps back to the clip in turn (the one with further to go first, each in half of the
    return), lifted ``step_height_m`` at mid-step so it never slides on the ground.
    """
    dtype = clip_foot_pos.dtype
    t1 = jnp.asarray(t, dtype)
    t = jnp.broadcast_to(t1[:, None], clip_foot_pos.shape[:-1])  # (W, 2): one column per foot
    placed = jnp.broadcast_to(support.placed, t.shape)
    # a lifted foot gets over its spot first (in half the time), kept clear of the ground until it
    # is, and then goes down, so it does not slide in on the ground
    held = jnp.where(t >= tl.appear_s, 1.0, 0.0)
    land_h = jnp.where(placed, _ramp(t, tl.appear_s, tl.appear_s + 0.5 * params.plant_lookahead_s), held)
    land_v = jnp.where(placed, _ramp(t, tl.appear_s, tl.appear_s + params.plant_lookahead_s), held)
    # return: order the feet by how far they have to go to reach the clip at the end
    # (the clip's feet at the end are read from the frames nearest it)
    back_pos = clip_foot_pos if back_foot_pos is None else back_foot_pos
    k_end = jnp.argmin(jnp.abs(t1 - tl.end_s))
    end_pos = back_pos[k_end]
    dist = jnp.linalg.norm(ground(end_pos) - ground(support.positions_m), axis=-1)  # (2,)
    first = jnp.where(dist[0] >= dist[1], jnp.asarray([0.0, 1.0], dtype), jnp.asarray([1.0, 0.0], dtype))
    half = 0.5 * (tl.end_s - tl.release_s)
    t0 = jnp.broadcast_to(tl.release_s + first * half, t.shape)
    u = jnp.clip((t - t0) / jnp.maximum(half, 1e-9), 0.0, 1.0)  # (..., 2)
    # a step lifts the foot first and puts it down last: it travels in the middle 70 %
    back = minimum_jerk((u - 0.15) / 0.7)
    lift = params.step_height_m * 4.0 * u * (1.0 - u)
    returning = t >= tl.release_s
    to_spot = jnp.where(returning, 1.0 - back, land_h)  # weight of the planted spot
    to_spot_v = jnp.where(returning, 1.0 - back, land_v)
    planted_pos = jnp.broadcast_to(support.positions_m, clip_foot_pos.shape)
    planted_rot = jnp.broadcast_to(support.rotations, clip_foot_rot.shape)
    weight = jnp.stack([to_spot, to_spot_v, to_spot], axis=-1)
    other = jnp.where(returning[..., None], back_pos, clip_foot_pos)
    pos = other + weight * (planted_pos - other)
    clear = jnp.maximum(_LANDING_CLEARANCE_M * (1.0 - land_h) - (pos[..., 1] - planted_pos[..., 1]), 0.0)
    pos = pos.at[..., 1].add(jnp.where(returning, lift, clear))
    rot = quat.slerp(clip_foot_rot, planted_rot, to_spot_v)
    return rot, pos


def response_window_s(params: RuleParams | None = None) -> float:
    """The longest response the parameters allow, in seconds: ``lookahead_s + startle_latency_s +
    hold_s + return_s`` (contact comes within the look-ahead). Needs concrete parameters.

    Arguments:
        params: concrete :class:`~anticipax.RuleParams` (default the defaults).

    Returns:
        Seconds.
    """
    names = ("lookahead_s", "startle_latency_s", "hold_s", "return_s")
    try:
        if params is None:  # the defaults, as Python numbers (RuleParams() inside jit is traced)
            return sum(float(RuleParams.__dataclass_fields__[k].default) for k in names)
        return sum(float(getattr(params, k)) for k in names)
    except (jax.errors.ConcretizationTypeError, TypeError):
        raise ValueError("respond: the parameters are traced (vmap or grad over params): pass window_s, "
                         "the response window in seconds") from None
