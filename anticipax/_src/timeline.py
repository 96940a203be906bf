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
``startle = appear + startle_latency_s``; ``sustain = contact - sustain_lead_s``, never sooner
than the startle latency after the threat appears nor than ``approach_min_s`` after the approach
starts (at the startle, or at the appearance without one: a limb needs that long to get into the
sustained pose, so a sudden threat is blocked late rather than at a speed no arm reaches); ``release = max(contact, sustain) + hold_s``;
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
from .ik import soft_reach
from .kinematics import ground
from .maths import lowest, minimum_jerk, smooth_norm, smoothstep
from .params import RuleParams

__all__ = ["response_window_s", "Timeline", "Weights", "make_timeline", "weights", "minimum_jerk", "blend_offsets", "blend_rotvec_offsets", "hand_paths",
           "paced_progress", "foot_paths"]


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
    # the limbs take approach_min_s at least to get from where the approach starts (the startle
    # pose, or the clip at the appearance) to the sustained pose
    t_p = jnp.maximum(jnp.maximum(want, t_s), jnp.where(on, t_s, t_a) + params.approach_min_s)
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


def blend_rotvec_offsets(w: Weights, startle_offsets, sustained_offsets):
    """Per-frame rotation-vector offsets ``(..., J, 3)`` from the two key poses' ``(J, 3)``
    (:func:`~anticipax._src.limits.rotvec_offsets`), with the weights :func:`blend_offsets`
    gives them: ``startle (1 - sustained)`` and ``sustained``."""
    lead = lambda x: jnp.reshape(x, (1,) * jnp.ndim(w.startle) + jnp.shape(x))
    a = (w.startle * (1.0 - w.sustained))[..., None, None]
    return a * lead(startle_offsets) + w.sustained[..., None, None] * lead(sustained_offsets)


def hand_paths(w: Weights, clip_hands, startle_hands, sustained_hands, progress=None):
    """World hand targets ``(..., 2, 3)``: from the clip's hands ``clip_hands (..., 2, 3)`` to
    ``startle_hands (2, 3)``, then in straight lines to ``sustained_hands (2, 3)`` (the block's
    intercepts), held, and back to the clip's. ``progress (..., 2)``: how far each hand is along
    the way to the sustained pose's (default ``w.sustained``; :func:`paced_progress`)."""
    progress = w.sustained[..., None] if progress is None else progress
    base = clip_hands + w.startle[..., None, None] * (jnp.broadcast_to(startle_hands, clip_hands.shape) - clip_hands)
    return base + progress[..., None] * (jnp.broadcast_to(sustained_hands, base.shape) - base)


_PACE_SAMPLES = 17  # points along a hand path at which its joint-space pace is measured


def paced_progress(progress, start, end, shoulder_start, shoulder_end, upper_m, fore_m, band_m):
    """How far ``(..., H)`` along their straight paths the hands are, at the timeline's
    ``progress (...)`` (a weight from 0 to 1), so that the arm's joints move at an even pace.
    Each hand ``h`` goes from ``start (H, 3)`` to ``end (H, 3)`` while its shoulder goes from
    ``shoulder_start`` to ``shoulder_end`` (``H`` arms of ``upper_m``, ``fore_m`` segments, held
    back from straight over ``band_m`` by soft IK). The pace of a step along the path is the
    hand's move over the arm's length, the turn of the shoulder-to-hand direction and the
    elbow's change of bend, taken together (as a distance); a path that passes close to the
    shoulder, or that takes the arm out to straight, then turns the arm as evenly as any other
    instead of in the frames where the bend or the direction changes fastest. The path and its
    ends are unchanged: only the timing along it."""
    dtype = start.dtype
    s = jnp.linspace(0.0, 1.0, _PACE_SAMPLES, dtype=dtype)[:, None, None]  # (K, 1, 1)
    hand = start[None] + s * (end - start)[None]  # (K, H, 3)
    rel = hand - (shoulder_start[None] + s * (shoulder_end - shoulder_start)[None])
    dist = smooth_norm(rel)  # (K, H)
    u, f = upper_m[None], fore_m[None]
    reach = u + f
    d = soft_reach(dist, reach, band_m[None])
    cos_in = (u * u + f * f - d * d) / (2.0 * u * f)
    bend = jnp.arccos(jnp.clip(cos_in, -1.0 + 1e-7, 1.0 - 1e-7))  # the elbow's inner angle
    direction = rel / dist[..., None]
    turn = 2.0 * jnp.arctan2(smooth_norm(direction[1:] - direction[:-1]), smooth_norm(direction[1:] + direction[:-1]))
    step = jnp.sqrt(jnp.square(smooth_norm(hand[1:] - hand[:-1]) / reach) + jnp.square(bend[1:] - bend[:-1])
                    + jnp.square(turn))  # (K-1, H)
    pace = jnp.concatenate([jnp.zeros_like(step[:1]), jnp.cumsum(step, axis=0)], axis=0)
    pace = pace / pace[-1:]
    grid = s[:, 0, 0]
    flat = jnp.reshape(progress, (-1,))
    out = jax.vmap(lambda e: jnp.interp(flat, e, grid), in_axes=1, out_axes=-1)(pace)  # (N, H)
    return jnp.reshape(out, jnp.shape(progress) + (start.shape[0],))


def at_time(t, values, t0):
    """``values (W, ...)`` sampled at frame times ``t (W,)`` (uniform), linearly interpolated
    at ``t0`` (held outside)."""
    dt = jnp.maximum(t[1] - t[0], 1e-9) if t.shape[0] > 1 else jnp.ones((), t.dtype)
    x = jnp.clip((t0 - t[0]) / dt, 0.0, t.shape[0] - 1.0)
    i = jnp.clip(jnp.floor(x).astype(jnp.int32), 0, max(t.shape[0] - 2, 0))
    f = (x - i.astype(x.dtype)).astype(values.dtype)
    nxt = jnp.minimum(i + 1, t.shape[0] - 1)
    return values[i] + f * (values[nxt] - values[i])


def _smoothed(t, x, width_s):
    """``x (W, ...)`` at frame times ``t (W,)`` blurred by a Gaussian of ``width_s`` (both ways in
    time, each frame's weights summing to one)."""
    W = t.shape[0]
    if W < 2:
        return x
    d = (t[:, None] - t[None, :]) / width_s
    k = jnp.exp(-0.5 * d * d)
    return jnp.tensordot((k / jnp.sum(k, axis=1, keepdims=True)).astype(x.dtype), x, axes=1)


def spread_in_time(x, times_s, width_s):
    """``x (W,)`` at frame times ``times_s (W,)`` spread over the frames around each: at every
    frame the largest of ``x[s] exp(-((t - t_s) / width_s)^2 / 2)`` over the frames ``s`` (a
    dilation by a Gaussian). Never less than ``x``, and for ``x >= 0`` it changes by at most
    ``max(x) e^-1/2 / width_s`` per second, so a value that comes in one frame is reached
    smoothly over the frames before it and left over the frames after."""
    d = (times_s[:, None] - times_s[None, :]) / width_s
    candidates = x[None, :] * jnp.exp(-0.5 * d * d).astype(x.dtype)  # (W, W)
    # the largest by its index, so that the derivative is the largest's own: near-ties (many
    # frames a hair above zero) would share it among frames that are not the largest
    # (maths.highest), and a pull that grows off zero got a derivative 3 % off its own
    best = jnp.argmax(candidates, axis=1)
    return jnp.take_along_axis(candidates, best[:, None], axis=1)[:, 0]


def _gait_progress(t, release_s, end_s, back_foot_pos, slack_m):
    """How far ``(W, 2)`` each foot's return has come at frame times ``t (W,)`` (0 at the release,
    1 from the end of its clip foot's first swing after the release on, or of the return where
    the clip foot never swings), at the clip's pace: the path its clip foot (``back_foot_pos (W,
    2, 3)``) has travelled on the ground in that swing, over the swing's whole path, with
    ``slack_m`` of it spread evenly over the return's time (so a clip foot that never moves still
    gets back). A foot's offset goes while its clip foot swings, at the clip's own gait phase, and
    never while the clip's foot stands."""
    g = ground(back_foot_pos)
    step = smooth_norm(g[1:] - g[:-1])  # (W-1, 2)
    a, b = t[:-1], t[1:]
    overlap = jnp.clip((jnp.minimum(b, end_s) - jnp.maximum(a, release_s)) / jnp.maximum(b - a, 1e-9), 0.0, 1.0)
    # the first swing: the clip foot moving, from the release until it has moved and stopped
    moving = smoothstep((step / jnp.maximum(b - a, 1e-9)[:, None] - _SWING_FROM_MPS) / _SWING_FROM_MPS) \
        * overlap[:, None]
    has_moved = jax.lax.cummax(moving, axis=0)
    landed = jnp.concatenate([jnp.zeros_like(moving[:1]), jax.lax.cummax(has_moved * (1.0 - moving), axis=0)[:-1]])
    counts = step * overlap[:, None] * (1.0 - landed)
    path = jnp.concatenate([jnp.zeros_like(step[:1]), jnp.cumsum(counts, axis=0)], axis=0)
    r = _ramp(t, release_s, end_s)[:, None]
    return (path + slack_m * r) / (path[-1] + slack_m)[None]


def _lagged(t, x, lag_s):
    """``x (W, ...)`` at frame times ``t (W,)`` through a critically damped lag of ``lag_s``: a
    causal filter (kernel ``n e^-n``, ``n`` in lags, summing to one) that keeps a monotone path
    monotone and starts a path from rest with no jump in velocity."""
    W = t.shape[0]
    if W < 2:
        return x
    n = jnp.arange(W, dtype=t.dtype) * jnp.maximum(t[1] - t[0], 1e-9) / lag_s
    kernel = n * jnp.exp(-n)
    kernel = kernel / jnp.maximum(jnp.sum(kernel), 1e-12)
    k = jnp.arange(W)[:, None] - jnp.arange(W)[None, :]
    toeplitz = jnp.where(k >= 0, kernel[jnp.clip(k, 0, W - 1)], 0.0).astype(x.dtype)
    return jnp.tensordot(toeplitz, x, axes=1)


def _lift(leading, start, trailing, goal, height_m, rise_m, reach_m):
    """How far ``(W, 2)`` to lift stepping feet: ``height_m``, smoothly from nothing while the
    ``leading`` path (``(W, 2, 3)``, ahead of the foot) is within ``rise_m`` of the ``start`` and
    while the ``trailing`` one (behind the foot) is within ``reach_m`` of the ``goal``, so a step
    never scuffs: it rises before it moves and lands before it stops."""
    d = lambda x, y: smooth_norm(ground(x) - ground(y))
    return height_m * smoothstep(d(leading, start) / rise_m) * smoothstep(d(trailing, goal) / reach_m)


_SWING_FROM_MPS = 0.4  # a clip foot moving faster than this (fully at twice) swings
_GAIT_SLACK_M = 0.02  # of a foot's return path spread over time rather than over the clip's swing
_GAIT_LAG_S = 0.06  # a step follows its clip foot this far behind (a few lags make a step)
_CATCH_UP_LAGS = 4.0  # what the lag leaves is made up over this many lags before the end
_STEP_RISE_M = 0.05  # a step is lifted step_height_m once a path ahead of it is this far from its start
_STEP_REACH_M = 0.15  # and until a path behind it is this close to its end
_LIFT_SMOOTH_S = 0.05  # a step's lift rises and falls over a few of these, whatever the frame rate


def foot_paths(tl: Timeline, t, support, clip_foot_rot, clip_foot_pos, params, back_foot_pos=None, sole_local=None,
               back_foot_rot=None):
    """Where each foot is at times ``t (W,)``: ``(rotations (W, 2, 4), positions (W, 2, 3))``.

    ``support`` is the :class:`~anticipax.balance.Support` planted when the threat appears; the
    clip's feet at the same times are ``clip_foot_rot (W, 2, 4)``, ``clip_foot_pos (W, 2, 3)``,
    and ``back_foot_pos``, ``back_foot_rot`` (default the same) where the feet return to (the clip
    as it resumes): a returning foot turns as the foot whose path it follows does.
    A foot held where the clip has it stays on its spot from the appearance on and settles flat
    onto it over ``plant_lookahead_s``; a foot that was in the air goes down to its landing spot
    over the same time. Both stay until release. Then each
    foot follows its clip foot, offset by where it stood from it at the release, and the offset
    goes as the clip's foot travels (:func:`_gait_progress`): the feet step when and as the clip
    steps them, lifted by the clip, and a foot never slides while the clip's foot stands. A foot
    whose clip foot stands through the return steps over to it in time, lifted up to
    ``step_height_m`` at mid-step. With ``sole_local (2, P, 3)`` (the feet's sole points in their
    joints' frames), a stepping foot that turns is raised so no sole point goes below its flat
    sole's height.
    """
    dtype = clip_foot_pos.dtype
    t1 = jnp.asarray(t, dtype)
    t = jnp.broadcast_to(t1[:, None], clip_foot_pos.shape[:-1])  # (W, 2): one column per foot
    placed = jnp.broadcast_to(support.placed, t.shape)
    # a lifted foot gets over its spot first (in half the time), kept clear of the ground until it
    # is, and then goes down, so it does not slide in on the ground
    # a held foot stays on its spot from the appearance (it does not slide) and settles flat
    # onto it over the look-ahead
    land_h = jnp.where(placed, _ramp(t, tl.appear_s, tl.appear_s + 0.5 * params.plant_lookahead_s),
                       jnp.where(t >= tl.appear_s, 1.0, 0.0))
    land_v = _ramp(t, tl.appear_s, tl.appear_s + params.plant_lookahead_s)
    planted_pos = jnp.broadcast_to(support.positions_m, clip_foot_pos.shape)
    planted_rot = jnp.broadcast_to(support.rotations, clip_foot_rot.shape)
    weight = jnp.stack([land_h, land_v, land_h], axis=-1)
    pos = clip_foot_pos + weight * (planted_pos - clip_foot_pos)
    clear = jnp.maximum(_LANDING_CLEARANCE_M * (1.0 - land_h) - (pos[..., 1] - planted_pos[..., 1]), 0.0)
    pos = pos.at[..., 1].add(jnp.where(placed & (t > tl.appear_s), clear, 0.0))
    rot = quat.slerp(clip_foot_rot, planted_rot, land_v)
    # the return: each foot follows its clip foot from where it stands at the release
    back_pos = clip_foot_pos if back_foot_pos is None else back_foot_pos
    at_release = at_time(t1, back_pos, tl.release_s)  # (2, 3): the clip's feet at the release
    offset = support.positions_m - at_release
    progress = _gait_progress(t1, tl.release_s, tl.end_s, back_pos, _GAIT_SLACK_M)
    left = 1.0 - progress
    ret = jnp.where((t1 >= tl.release_s)[:, None, None], back_pos + left[..., None] * offset[None], planted_pos)
    # a step takes a few lags, even from a clip foot in mid-stride at the release, and starts from
    # rest; what the lag leaves is made up before the end
    lagged = _lagged(t1, ret, _GAIT_LAG_S)
    catch_up = _ramp(t1, tl.end_s - _CATCH_UP_LAGS * _GAIT_LAG_S, tl.end_s)[:, None]
    # lifted over where it stood while it steps: from when a path leading its own leaves its spot
    # (the foot rises before it moves) to when one lagging its own arrives (it lands, then
    # stops); that one catches up too, so a foot still making up its lag is still lifted
    ahead, behind = _lagged(t1, ret, 0.5 * _GAIT_LAG_S), _lagged(t1, lagged, _GAIT_LAG_S)
    behind = behind + catch_up[..., None] * (ret - behind)
    lift = _lift(ahead, planted_pos, behind, back_pos, params.step_height_m, _STEP_RISE_M, _STEP_REACH_M)
    lifted = planted_pos[..., 1] + _smoothed(t1, lift, _LIFT_SMOOTH_S)
    ret = lagged + catch_up[..., None] * (ret - lagged)
    # and at least as far up as its clip foot has risen since the release (the clip's own lift,
    # giving way over the catch-up); all of it goes in the last moments, so the return ends on
    # the clip's foot
    risen = planted_pos[..., 1] + (1.0 - catch_up) * (back_pos[..., 1] - at_release[None, :, 1])
    late = _ramp(t1, tl.end_s - 2.0 * _LIFT_SMOOTH_S, tl.end_s)[:, None]
    under = jax.nn.relu(jnp.maximum(lifted, risen) - ret[..., 1])
    ret = ret.at[..., 1].add((1.0 - late) * under)
    returning = t >= tl.release_s
    pos = jnp.where(returning[..., None], ret, pos)
    back_rot = clip_foot_rot if back_foot_rot is None else back_foot_rot
    rot = jnp.where(returning[..., None], quat.slerp(back_rot, planted_rot, left), rot)
    if sole_local is not None:
        # a foot turned from flat (toe down as it lands or steps off) is raised so that no sole
        # point goes lower than its flat sole would at the same height; the return still ends on
        # the clip's foot
        below = lambda r: lowest(quat.rotate(r[..., None, :], jnp.broadcast_to(sole_local, r.shape[:-2] + sole_local.shape))[
            ..., 1], axis=-1)  # (..., 2)
        raise_m = jax.nn.relu(below(planted_rot[:1]) - below(rot))
        keep = jnp.where(returning, 1.0 - late, jnp.where(t >= tl.appear_s, 1.0, 0.0))
        pos = pos.at[..., 1].add(keep * raise_m)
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
