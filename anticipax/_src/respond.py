"""The response: the anticipation turned into motion, every frame re-balanced.

:func:`respond_window` is the method's pipeline, one stage per line, each a pure function of
arrays with its own result type:

1. :func:`~anticipax.halt`: the character stops travelling when the threat appears;
2. :func:`~anticipax.anticipate`: the threat's features and the rules' key poses;
3. :func:`clip_window`: the clip's frames the response spans;
4. :func:`~anticipax.timeline.make_timeline` and its weights: the phases;
5. :func:`plan_feet`: both feet planted, their paths, the clip resuming from where they stand;
6. :func:`blend_frames`: the key poses blended onto the clip, with COM and hand targets;
7. :func:`balance_frames`: every frame re-balanced (``vmap`` over frames);
8. :func:`finish`: arms kept within their limits, frames outside the response put back to the clip;
9. :func:`measure_response`: balance per frame and the metrics.

:func:`respond` is the public call: it compiles that program once per rig and clip length
bucket, with the character, clip, threat and parameters as arguments, and puts the window into
the whole clip. ``jit`` it, ``vmap`` it over threats or parameters, differentiate it.
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from . import programs
from . import quaternion as quat
from .anticipation import Anticipation, anticipate
from .balance import BalanceResult, balance, leg_lowering, moving_fraction
from .character import strip_metadata, upper_body_mask
from .ik import ARM_SOFT_REACH, apply_offsets, continued_bend_planes
from .io.archive import ArchiveError, load_tree, save_tree
from .limits import blend_within_limits, enforce_limits, limit_excess, rotvec_offsets, with_clip_range
from .maths import highest, lowest, minimum_jerk, safe_normalize, smooth_norm, smoothstep, take_rows
from .kinematics import (SupportPolygon, com_at, fk_transforms, ground, signed_distance_to_support, sole_points,
                         support_from_soles)
from .metrics import Metrics, measure
from .motion import Motion, Pose, halt, sample
from .params import RuleParams
from .solver import DERIVATIVES
from .support import Support, desired_com, plant_feet
from .threat import Threat, inert_unless_usable, usable
from .timeline import (Timeline, Weights, at_time, blend_offsets, blend_rotvec_offsets, foot_paths, hand_paths,
                       make_timeline, paced_progress, response_window_s, spread_in_time, weights)
from .rig import needs_roles

__all__ = ["Response", "respond", "load_response", "window_frames", "bucket_frames", "pad_clip", "resumed_clip",
           "played_clip", "resume_delay_s", "RESPONSE_SOLVER"]

#: The per-frame balance search of a response (see :data:`anticipax.balance.SOLVERS`): every
#: frame starts next to its solution, where secant steps converge as fast as Gauss-Newton's and
#: the program, without derivatives in its loop, compiles in half the time.
RESPONSE_SOLVER = "broyden"


class Response(eqx.Module):
    """One response (or a batch, with leading axes, from ``vmap``).

    ``motion``: the clip with the response in it (same frames, rate and skeleton); ``threat`` and
    ``params`` as given; ``timeline``: the phase times; ``anticipation``: the rules' key poses and
    block diagnostics; ``support``: the feet planted when the threat appears; ``root_shift_m
    (3,)``: the ground-plane shift of the clip after the response, and ``resume_delay_s`` how far
    it runs behind its clock (the character stopped to respond: the clip resumes from its gait
    phase at the appearance, from where the character stands, so frames after the return are the
    clip ``resume_delay_s`` earlier, moved by ``root_shift_m``, :func:`resumed_clip`; both zero
    for a miss; the clip's last ``resume_delay_s`` are not played).

    Per frame of the response window (``W`` frames from ``window_start``; times
    ``frame_times_s (W,)``): ``weights`` (the blend), ``com_m (W, 3)``, ``support_polygon`` (the
    feet on the ground), ``margin_m (W,)`` (signed distance of the projected COM inside the
    support's boundary), ``planted (W,)`` (both feet held by the response: the frames whose margin
    counts), ``hand_targets_m (W, 2, 3)`` and ``outcomes`` (the balance solve of every frame, as
    :class:`~anticipax.balance.BalanceResult`, its pose before frames outside the response are put
    back to the clip). ``metrics``: see :class:`~anticipax.metrics.Metrics`.
    """

    motion: Motion
    threat: Threat
    params: RuleParams
    timeline: Timeline
    anticipation: Anticipation
    support: Support
    root_shift_m: Float[Array, " 3"]
    window_start: Int[Array, ""]
    frame_times_s: Float[Array, " W"]
    weights: Weights
    com_m: Float[Array, "W 3"]
    support_polygon: SupportPolygon
    margin_m: Float[Array, " W"]
    planted: Bool[Array, " W"]
    hand_targets_m: Float[Array, "W 2 3"]
    outcomes: BalanceResult
    metrics: Metrics
    resume_delay_s: Float[Array, ""] = 0.0

    def save(self, path, character=None, clip: Motion | None = None) -> None:
        """Write the response as a numpy archive (``.npz``, no pickle); see :func:`load_response`.
        With the ``character`` and the ``clip`` it was made from, the archive is self-contained:
        ``anticipax view`` and ``anticipax plot`` need nothing else."""
        save_tree(path, self, kind="response", extras={"character": character, "clip": clip})


def load_response(path, *, with_context: bool = False):
    """Read a response written by :meth:`Response.save`. With ``with_context``, return
    ``(response, character, clip)``, each of the last two None where the archive has none.

    Arguments:
        path: the ``.npz`` archive.
        with_context: also return the character and the clip stored with it.

    Returns:
        The :class:`Response`, or ``(response, character, clip)`` with ``with_context``.
    """
    response = load_tree(path, kind="response")
    if not with_context:
        return response
    character, clip = load_tree(path, "response", "character"), load_tree(path, "response", "clip")
    if character is not None:
        for what, m in (("response's motion", response.motion), ("clip", clip)):
            if m is not None and m.num_joints != character.num_joints:
                raise ArchiveError(path, f"its {what} has {m.num_joints} joints, its character "
                                         f"{character.num_joints}")
    return response, character, clip


def window_frames(motion: Motion, params: RuleParams | None = None, window_s: float | None = None) -> int:
    """Static length of the response window in frames: ``window_s`` seconds (default
    :func:`response_window_s`) plus two frames, at most the clip's length."""
    window_s = response_window_s(params) if window_s is None else window_s
    try:
        window_s = float(window_s)
    except (TypeError, ValueError):
        raise ValueError(f"respond: window_s must be a number of seconds; got {window_s!r}") from None
    if not (math.isfinite(window_s) and window_s > 0):
        raise ValueError(f"respond: window_s must be a positive number of seconds; got {window_s!r}")
    return int(min(motion.num_frames, math.ceil(window_s / motion.frame_time_s) + 2))


def _offsets(key: Pose, clip: Pose):
    """Local offsets ``o`` with ``key = o * clip``, joint by joint."""
    return quat.normalize(quat.multiply(key.rotations, quat.conjugate(clip.rotations)))


_ARM_LIMIT_SOFTNESS_RAD = 0.2  # past-limit excess at which an arm is ~60 % back to its blended pose
#: s: an arm's pull back toward its blended pose spreads this far (a Gaussian's width) before and after its excess
_ARM_EASE_S = 0.08


def _arms_within_limits(character, blended, solved, times_s):
    """Arm rotations ``solved (W, J, 4)`` slerped back toward ``blended`` by ``1 - exp(-(e/0.2)^2)``,
    ``e`` the arm's excursion past its limits (rad; limits widened to include ``blended``), the
    pull spread over the frames around each, at frame times ``times_s (W,)``
    (:func:`~anticipax._src.timeline.spread_in_time`, :data:`_ARM_EASE_S`): an excess that comes
    in one frame pulls the arm back over the frames before and after it, not in that frame (an
    elbow went from 1 to 19 rad/s and back in a frame as its pull came and went)."""
    rig = character.rig
    excess = jnp.sum(jax.vmap(lambda b, q: limit_excess(character, b, q))(blended, solved), -1)  # (W, J)
    out = solved
    for s in range(2):
        joints = jnp.asarray([rig.upper_arms[s], rig.forearms[s]])
        e = highest(excess[:, joints], axis=-1)  # (W,)
        pull = spread_in_time(1.0 - jnp.exp(-jnp.square(e / _ARM_LIMIT_SOFTNESS_RAD)), times_s, _ARM_EASE_S)
        keep = jnp.broadcast_to(1.0 - pull[:, None], (pull.shape[0], 2))
        mixed = quat.slerp(blended[:, joints], solved[:, joints], keep)
        out = out.at[:, joints].set(mixed)
    return out


def _despike(character, rotations, threshold_rad=0.3):
    """Arm rotations ``(W, J, 4)`` with pops of one or two frames taken out: frames whose
    shoulder or elbow are all more than ``threshold_rad`` from the slerp between the frames around
    them move onto it (fully at twice that). Frames solved one by one can land on another IK
    branch for a frame or two."""
    rig = character.rig
    joints = jnp.asarray([*rig.upper_arms, *rig.forearms])
    q = rotations[:, joints]  # (W, 4 joints, 4)
    half = lambda x, f: jnp.full(x.shape[:-1], f, x.dtype)
    ramp = lambda d: smoothstep((d - threshold_rad) / threshold_rad)
    # two-frame pops: frames j, j+1 against the slerp between j-1 and j+2
    m1 = quat.slerp(q[:-3], q[3:], half(q[:-3], 1.0 / 3.0))
    m2 = quat.slerp(q[:-3], q[3:], half(q[:-3], 2.0 / 3.0))
    w = ramp(jnp.minimum(quat.angle_between(q[1:-2], m1), quat.angle_between(q[2:-1], m2)))
    q = q.at[1:-2].set(quat.slerp(q[1:-2], m1, w)).at[2:-1].set(quat.slerp(q[2:-1], m2, w))
    # one-frame pops
    mid = quat.slerp(q[:-2], q[2:], half(q[:-2], 0.5))
    q = q.at[1:-1].set(quat.slerp(q[1:-1], mid, ramp(quat.angle_between(q[1:-1], mid))))
    return rotations.at[:, joints].set(q)


def _predicted_shift(character, q, p, support: Support, target_xz, fraction):
    """Where balance will move a pose of world transforms ``q, p``: the drop that stands it on the
    support (as :func:`~anticipax.balance.ground_pose` does) and the horizontal shift that takes
    its COM to ``target_xz``."""
    feet = character.rig.feet
    have = lowest(sole_points(character, take_rows(q, feet), take_rows(p, feet))[..., 1])
    want = lowest(support.contact_points(character)[..., 1])
    dxz = (target_xz - ground(com_at(character, q, p))) / fraction
    return jnp.stack([dxz[0], want - have, dxz[1]])


def bucket_frames(num_frames: int) -> int:
    """The padded length of a clip of ``num_frames`` frames: the smallest power of two of at least
    256 that holds it. Programs are compiled per bucket, so clips of similar lengths share one (the
    program only samples the clip, so padding costs nothing per response)."""
    n = 256
    while n < num_frames:
        n *= 2
    return n


def pad_clip(motion: Motion) -> Motion:
    """``motion`` padded to :func:`bucket_frames` frames by repeating its last frame (sampling
    past its end already holds the last frame, so nothing downstream sees the padding), without
    its Euler reference (the writer's business, not the program's)."""
    T = motion.num_frames
    n = bucket_frames(T) - T
    arrays = (motion.root_positions, motion.rotations, motion.translations)
    concrete = all(x is None or not isinstance(x, jax.core.Tracer) for x in arrays)
    xp = np if concrete else jnp

    def pad(x):
        if x is None:
            return None
        x = xp.asarray(x)
        return xp.concatenate([x, xp.repeat(x[-1:], n, axis=0)], axis=0) if n else x

    return Motion(pad(motion.root_positions), pad(motion.rotations), motion.frame_time_s, pad(motion.translations))


def resumed_clip(clip: Motion, delay_s, shift_m) -> Motion:
    """The clip as it plays after a response: ``delay_s`` behind its own clock (sampled between
    frames, :func:`~anticipax.motion.sample`, translations with the rotations; its first frame
    before its start) and moved by ``shift_m (3,)`` on the ground. The clip's own frames, moved,
    where the delay is zero (a miss). Without the clip's Euler reference."""
    dtype = jnp.result_type(clip.rotations)
    times = jnp.arange(clip.num_frames, dtype=dtype) * clip.frame_time_s
    p = _delayed(clip, jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), clip.poses), times, delay_s)
    return Motion(p.root_position + jnp.asarray(shift_m, dtype)[None], p.rotations, clip.frame_time_s, p.translations)


def _delayed(clip: Motion, own: Pose, times_s, delay_s) -> Pose:
    """The clip ``delay_s`` behind its clock at ``times_s`` (sampled between frames); ``own``, the
    clip's poses at those times, exactly, where the delay is zero (a miss)."""
    delay = jnp.asarray(delay_s, jnp.result_type(own.rotations))
    late = sample(clip, times_s - delay)
    pick = lambda x, y: None if x is None else jnp.where(delay > 0, y, x)
    return Pose(pick(own.root_position, late.root_position), pick(own.rotations, late.rotations),
                pick(own.translations, late.translations))


def _after(clip: Motion, later, other: Motion) -> Motion:
    """``clip``'s frames, ``other``'s where ``later (T,)`` (root, rotations and translations)."""
    dtype = jnp.result_type(clip.rotations)
    pick = lambda x, y: None if x is None else jnp.where(
        jnp.reshape(later, later.shape + (1,) * (jnp.ndim(x) - 1)), jnp.asarray(y, dtype), jnp.asarray(x, dtype))
    return Motion(pick(clip.root_positions, other.root_positions), pick(clip.rotations, other.rotations),
                  clip.frame_time_s, pick(clip.translations, other.translations), clip.euler_reference_deg)


def played_clip(clip: Motion, end_s, delay_s, shift_m) -> Motion:
    """The clip as a response plays it: its own frames until the return ends at ``end_s``, then
    resumed (:func:`resumed_clip`). What a response is compared with frame by frame (its offsets
    from the clip, the clip's own spikes and skate); the clip itself for a miss."""
    dtype = jnp.result_type(clip.rotations)
    later = (jnp.arange(clip.num_frames, dtype=dtype) * clip.frame_time_s >= jnp.asarray(end_s, dtype)) & (
        jnp.asarray(delay_s, dtype) > 0)
    return _after(clip, later, resumed_clip(clip, delay_s, shift_m))


def assemble(clip: Motion, response: Response) -> Response:
    """The response whose ``motion`` is the whole clip: the clip before the response window, the
    window (the program's output, in ``response.motion``), and after it the clip resumed
    (:func:`resumed_clip`: ``resume_delay_s`` behind, moved by the response's ground shift; the
    return has ended inside the window, so that is exact)."""
    win = response.motion
    dtype = jnp.result_type(win.rotations)
    i0 = jnp.asarray(response.window_start, jnp.int32)
    clip_d = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype),
                                    Motion(clip.root_positions, clip.rotations, clip.frame_time_s, clip.translations))
    after = jnp.arange(clip.num_frames, dtype=jnp.int32) >= i0 + win.num_frames
    whole = _after(clip_d, after, resumed_clip(clip_d, response.resume_delay_s, response.root_shift_m))
    put = lambda x, y: None if x is None else jax.lax.dynamic_update_slice(
        x, jnp.asarray(y, dtype), (i0,) + (jnp.zeros((), jnp.int32),) * (x.ndim - 1))
    motion = Motion(put(whole.root_positions, win.root_positions), put(whole.rotations, win.rotations),
                    clip.frame_time_s, put(whole.translations, win.translations), clip.euler_reference_deg)
    return eqx.tree_at(lambda r: r.motion, response, motion)


class ClipWindow(eqx.Module):
    """The clip's ``W`` frames a response spans, from ``start`` (the frame at or just before the
    threat's appearance): their ``times_s (W,)``, the travelling clip's poses ``travel`` and world
    transforms ``q_world (W, J, 4)``, ``p_world (W, J, 3)``, the halted clip's poses ``halted``
    (:func:`~anticipax.halt`), and ``end_limit_s``, the latest time the return may end (inside
    the window and the clip)."""

    start: Int[Array, ""]
    times_s: Float[Array, " W"]
    travel: Pose
    halted: Pose
    q_world: Float[Array, "W J 4"]
    p_world: Float[Array, "W J 3"]
    end_limit_s: Float[Array, ""]


def clip_window(character, motion: Motion, halted: Motion, n_frames, t_appear_s, W: int) -> ClipWindow:
    """The response window of ``motion`` (padded past its ``n_frames`` frames) for a threat
    appearing at ``t_appear_s``."""
    T, dt = motion.num_frames, motion.frame_time_s
    dtype = jnp.result_type(motion.rotations)
    start = jnp.clip(jnp.floor(t_appear_s / dt).astype(jnp.int32), 0, jnp.maximum(jnp.minimum(n_frames, T) - W, 0))
    idx = start + jnp.arange(W, dtype=jnp.int32)
    frames = lambda m: Pose(jnp.asarray(m.root_positions)[idx], jnp.asarray(m.rotations)[idx],
                            None if m.translations is None else jnp.asarray(m.translations)[idx])
    travel = frames(motion)
    q, p = fk_transforms(character, travel)
    last = jnp.minimum(start + W, n_frames) - 1
    return ClipWindow(start, idx.astype(dtype) * dt, travel, frames(halted), q, p, last.astype(dtype) * dt)


class FeetPlan(eqx.Module):
    """Where the feet go, and the clip under the response: ``planted`` (both feet put down when the
    threat appears, :func:`~anticipax.plant_feet`); ``frames`` the feet on their paths in every
    frame (:func:`~anticipax._src.timeline.foot_paths`); ``shift_m (3,)`` the ground shift of the clip
    after the response (a travelling clip resumes from where the character stands); ``clip`` the
    clip under the response (halted, then resuming toward the shifted clip) and its world
    transforms ``q_world``, ``p_world``; ``q_resumed``, ``p_resumed`` the world transforms of the
    clip the return goes back to (:func:`resume_delay_s` behind, not shifted)."""

    planted: Support
    frames: Support
    shift_m: Float[Array, " 3"]
    clip: Pose
    q_world: Float[Array, "W J 4"]
    p_world: Float[Array, "W J 3"]
    q_resumed: Float[Array, "W J 4"]
    p_resumed: Float[Array, "W J 3"]


_STANCE_SPEED_MPS = 0.3  # a clip foot moving this fast at the release is mostly swinging
_STANCE_HEIGHT_M = 0.03  # and one this far above the lower foot


def _resume_shift(times_s, feet_world, planted_m, release_s, dt):
    """The ground shift ``(3,)`` of the clip for its return: each foot's offset from its planted
    spot at the release, weighted by how much the clip's foot (world positions ``feet_world (W,
    2, 3)`` at ``times_s (W,)``) stands then (slow and low), so the clip resumes with its standing
    foot where the character's stands, and its swinging foot goes on to land. Smooth in the
    release time; ``dt`` is the clip's frame time."""
    at = lambda t: at_time(times_s, feet_world, t)  # (2, 3)
    now = at(release_s)
    speed = smooth_norm(ground(at(release_s + 0.5 * dt) - at(release_s - 0.5 * dt))) / dt
    height = now[:, 1] - lowest(now[:, 1])
    stands = jnp.exp(-jnp.square(speed / _STANCE_SPEED_MPS) - jnp.square(height / _STANCE_HEIGHT_M)) + 1e-3
    offset = jnp.sum(stands[:, None] * (planted_m - now), axis=0) / jnp.sum(stands)
    return offset * jnp.asarray([1.0, 0.0, 1.0], offset.dtype)


def resume_delay_s(tl: Timeline):
    """How far (s) the clip runs behind its own clock after a response: the time from the
    appearance to the release, while the character stood braced (zero for a miss). The return
    resumes the clip from its gait phase at the appearance, where the planted feet came from, so
    a foot planted mid-stride does not have the strides the clip took meanwhile to make up."""
    return jnp.where(tl.active, jnp.maximum(tl.release_s - tl.appear_s, 0.0), 0.0)


def plan_feet(character, motion: Motion, halted: Motion, win: ClipWindow, tl: Timeline, w: Weights,
              params: RuleParams) -> FeetPlan:
    """Both feet planted when the threat appears, and their paths through the response and the
    return; the clip underneath resumes, from its gait phase at the appearance
    (:func:`resume_delay_s` behind its clock), from where they stand."""
    rig = character.rig
    planted = plant_feet(character, halted, tl.appear_s, params)
    # the clip the return goes back to: the travelling clip, delayed, sampled at the window's times
    resumed = _delayed(motion, win.travel, win.times_s, resume_delay_s(tl))  # a miss: exact
    q_b, p_b = fk_transforms(character, resumed)
    # the ground shift that puts the clip's standing foot at the release on the planted one (both
    # feet, their middle, where both stand or both swing): the clip resumes from where the
    # character stands, its gait going on from there (near zero for a clip in place, zero for a
    # miss)
    shift = _resume_shift(win.times_s, take_rows(p_b, rig.feet), planted.positions_m, tl.release_s,
                          halted.frame_time_s)
    shift = jnp.where(tl.active, shift, 0.0)
    back = resumed.root_position + shift[None]
    u = w.resume[:, None]
    root = jnp.where(u >= 1.0, back, win.halted.root_position + u * (back - win.halted.root_position))  # exact once back
    # the joints cross-fade from the clip playing on to the resumed clip over the return
    rot = quat.slerp(win.travel.rotations, resumed.rotations, jnp.broadcast_to(u, u.shape[:1] + (1,)))
    rot = jnp.where((u >= 1.0)[:, :, None], resumed.rotations, jnp.where((u <= 0.0)[:, :, None], win.travel.rotations,
                                                                         rot))  # exact before and after
    # the translation channels (a clip whose hips carry the travel) as the root: from the halted
    # clip's to the resumed clip's
    trans = None
    if win.halted.translations is not None:
        h, b = win.halted.translations, resumed.translations
        trans = jnp.where((u >= 1.0)[:, :, None], b, h + u[:, :, None] * (b - h))
    clip = Pose(root, rot, trans)
    q_c, p_c = fk_transforms(character, clip)
    back_feet = take_rows(p_b, rig.feet) + shift[None, None]
    foot_rot, foot_pos = foot_paths(tl, win.times_s, planted, take_rows(q_c, rig.feet), take_rows(p_c, rig.feet),
                                    params, back_feet, jnp.asarray(character.body.foot_contacts_local_m, back_feet.dtype),
                                    back_foot_rot=take_rows(q_b, rig.feet))  # turning as the feet they follow
    frames = Support(foot_pos, foot_rot, jnp.broadcast_to(planted.placed, foot_pos.shape[:-1]))
    return FeetPlan(planted, frames, shift, clip, q_c, p_c, q_b, p_b)


class Frames(eqx.Module):
    """Every frame of the window before balance: the blended ``pose`` (the key poses' offsets on
    the clip, limits enforced), and what balance aims each frame at: ``com_targets (W, 2)``,
    ``hand_targets (W, 2, 3)`` with ``hand_weights (W, 2)``, the warm start ``initial_xz (W, 2)``,
    how far the pelvis is lowered in advance of the legs' reach, ``lower_m (W,)``
    (:func:`plan_lowering`), and the arms' bend planes carried over the frames, ``arm_planes (W,
    2, 3)`` (:func:`~anticipax._src.ik.continued_bend_planes`)."""

    pose: Pose
    com_targets: Float[Array, "W 2"]
    hand_targets: Float[Array, "W 2 3"]
    hand_weights: Float[Array, "W 2"]
    initial_xz: Float[Array, "W 2"]
    lower_m: Float[Array, " W"]
    arm_planes: Float[Array, "W 2 3"]


#: s: the legs' lowering of the pelvis is planned this far ahead and behind (a Gaussian reach)
_LOWER_AHEAD_S = 0.06


def plan_lowering(own, times_s, tl: Timeline):
    """How far ``(W,)`` to lower the pelvis of every frame before balance, so that it goes down
    smoothly where the legs will need it instead of in the frame a leg runs out of reach: each
    frame's lowering by the legs' reach, ``own (W,)``
    (:func:`~anticipax._src.balance.leg_lowering`), spread over time as the largest of the
    frames' around it, each weighted by a Gaussian of :data:`_LOWER_AHEAD_S` in their time apart
    (:func:`~anticipax._src.timeline.spread_in_time`). It fades in from the appearance to the
    startle and out over as long before the end (minimum-jerk), where the caps in balance take
    over, so the response still starts and ends on the clip."""
    spread = spread_in_time(own, times_s, _LOWER_AHEAD_S)
    lead = jnp.maximum(tl.startle_s - tl.appear_s, 1e-6)
    fade = minimum_jerk((times_s - tl.appear_s) / lead) * minimum_jerk((tl.end_s - times_s) / lead)
    return fade.astype(own.dtype) * spread


def blend_frames(character, a: Anticipation, tl: Timeline, w: Weights, feet: FeetPlan, params: RuleParams,
                 times_s) -> Frames:
    """The frames the timeline blends from the clip and the key poses, with their targets: the
    COM from the clip's to the braced target while the feet settle, and straight hand paths
    between the key poses' hands (where balance will carry them)."""
    rig, clip = character.rig, feet.clip
    dtype = jnp.result_type(clip.rotations)
    # the joints blend their key poses in the space the limits are a box in (a path between poses
    # inside the limits stays inside); the root, unlimited, by its quaternion offsets
    offsets = blend_offsets(w, _offsets(a.startle, a.clip_startle), _offsets(a.sustained, a.clip_sustained))
    d_s = rotvec_offsets(character, a.startle.rotations, a.clip_startle.rotations)
    d_u = rotvec_offsets(character, a.sustained.rotations, a.clip_sustained.rotations)
    d = blend_rotvec_offsets(w, d_s, d_u)
    rot = jax.vmap(lambda c, o, dv: blend_within_limits(character, c, dv, apply_offsets(c, o)))(clip.rotations,
                                                                                             offsets, d)
    pose = Pose(clip.root_position, rot, clip.translations)
    centre = feet.planted.polygon(character).centre
    braced = desired_com(character, feet.planted, a.features, params)
    clip_com = ground(com_at(character, feet.q_world, feet.p_world))
    key_target = centre[None] + w.sustained[:, None] * (braced - centre)[None]
    targets = clip_com + w.balance[:, None] * (key_target - clip_com)
    frac = moving_fraction(character).astype(dtype)  # turns a wanted COM shift into a pelvis shift
    w_s = weights(tl, tl.startle_s)
    keys = jax.tree_util.tree_map(lambda *x: jnp.stack(x), a.startle, a.sustained, a.clip_startle)
    q_k, p_k = fk_transforms(character, keys)  # the startle, the sustained pose, the clip at the startle
    target_s = ground(com_at(character, q_k[2], p_k[2]))
    target_s = target_s + w_s.balance * (centre + w_s.sustained * (braced - centre) - target_s)
    shift_s = _predicted_shift(character, q_k[0], p_k[0], feet.planted, target_s, frac)
    hands_s = take_rows(p_k[0], rig.hands) + shift_s[None]
    # a blocking hand stays where the rules put it (on the threat's path, inside the arm's limits);
    # the other moves with the body
    shift_p = _predicted_shift(character, q_k[1], p_k[1], feet.planted, braced, frac)
    hands_p = a.hands_m + (1.0 - a.block.weights[:, None]) * shift_p[None]
    # the approach's hands keep their straight paths at the arm joints' even pace (from the
    # startle's hands, or the clip's at the appearance without a startle, to the sustained pose's)
    clip_hands = take_rows(feet.p_world, rig.hands)
    ua, fa, hd = (list(c[k] for c in rig.arm_chains) for k in range(3))
    from_pose = jnp.where(tl.startle_on, p_k[0], p_k[2])
    from_hands = jnp.where(tl.startle_on, hands_s, at_time(times_s, clip_hands, tl.appear_s))
    upper_m = quat.safe_norm(take_rows(p_k[1], fa) - take_rows(p_k[1], ua), axis=-1)
    fore_m = quat.safe_norm(take_rows(p_k[1], hd) - take_rows(p_k[1], fa), axis=-1)
    paced = paced_progress(w.sustained, from_hands, hands_p, take_rows(from_pose, ua) + shift_s[None],
                           take_rows(p_k[1], ua) + shift_p[None], upper_m, fore_m, ARM_SOFT_REACH * (upper_m + fore_m))
    progress = jnp.where((times_s < tl.release_s)[:, None], paced, w.sustained[:, None])
    hand_targets = hand_paths(w, clip_hands, hands_s, hands_p, progress)
    # a blocking hand follows its straight path as the sustained pose comes in (from the startle
    # through the hold), handing back to the joint-space blend over the return; an arm that does
    # not block keeps the blend (the rules' recoil and startle already place it)
    hand_weights = w.sustained[:, None] * a.block.weights[None, :]
    # each frame starts at its predicted pelvis shift
    q_0, p_0 = fk_transforms(character, pose)
    x_init = ground(p_0[:, rig.pelvis]) + (targets - ground(com_at(character, q_0, p_0))) / frac
    own = jax.vmap(lambda p, s, x: leg_lowering(character, p, s, x))(pose, feet.frames, x_init)
    lower = plan_lowering(own, times_s, tl)
    # the blocking arms bend to the side they bent to in the frame before, where the blended arm
    # passes through straight (its own plane turns over there): carried over the frames, and
    # turned back to the arm's own side as the hand path hands back to the blend
    upper, fore = p_0[:, fa] - p_0[:, ua], p_0[:, hd] - p_0[:, fa]
    down = jnp.zeros(3, dtype).at[1].set(-1.0)
    planes = continued_bend_planes(upper, fore, safe_normalize(jnp.cross(down, upper)), hand_weights)
    return Frames(pose, targets, hand_targets, hand_weights, x_init, lower, planes)


def balance_frames(character, frames: Frames, feet: FeetPlan, params: RuleParams, *, solver: str,
                   max_steps: int, com_tol_m: float = 1e-4, derivative: str = "jvp") -> BalanceResult:
    """Every frame re-balanced (:func:`~anticipax.balance`, ``vmap`` over the frames): the feet on
    their paths, the hands on theirs, the COM on its target."""
    solve = lambda p, s, d, h, hw, x, lo, ap: balance(character, p, s, d, head_follow=params.head_follow,
                                                      hand_targets=h, hand_weights=hw, initial_xz=x, solver=solver,
                                                      max_steps=max_steps, com_tol_m=com_tol_m, derivative=derivative,
                                                      lower_m=lo, arm_planes=ap)
    return jax.vmap(solve)(frames.pose, feet.frames, frames.com_targets, frames.hand_targets, frames.hand_weights,
                           frames.initial_xz, frames.lower_m, frames.arm_planes)


def _trunk_mask(character) -> np.ndarray:
    """Static mask ``(J,)`` of the joints above the hips but for the arms from the shoulder down
    (the spine, neck, head, clavicles): those the final clamp holds to their limits in full. The
    legs are the balance solve's (their feet are planted), the arms the limit easing's and then
    the gated clamp's (:func:`finish`)."""
    m = upper_body_mask(character)
    for j in character.rig.upper_arms:
        m[[j, *character.skeleton.descendants(j)]] = False
    return m


#: rad: an arm's clamp into its limits after the easing applies in full up to this correction and
#: fades out (smoothstep) by twice it. The easing leaves small excesses (at most 0.051 rad in the
#: humanoid3d response sweep), which the clamp takes; a correction of many times that is an arm
#: out through the half-turn shell, where the box's faces on the two rotation vectors lie apart
#: (0.68 rad in one frame of that sweep, a shoulder at 58 rad/s) and the easing alone decides
_ARM_CLAMP_RAD = 0.1


def finish(character, frames: Frames, solved: BalanceResult, feet: FeetPlan, w: Weights,
           times_s) -> tuple[Pose, BalanceResult]:
    """The response's frames: an arm the straight hand path would take past its joint limits goes
    back toward its blended (limit-respecting) pose, smoothly with the excess, the trunk (spine,
    neck, head, clavicles) is then clamped into its limits, and frames outside the response are
    the clip. The arms are then clamped too where the clamp is small (:data:`_ARM_CLAMP_RAD`).
    Returns the frames and the balance outcomes with those rotations."""
    arms = _despike(character, _arms_within_limits(character, frames.pose.rotations, solved.pose.rotations, times_s))
    clip = feet.clip
    # no trunk joint past its limits (the character's, widened by the clip's range and pose), and
    # no arm joint where the easing left it a little past them
    held = jax.vmap(lambda c, q: enforce_limits(character, c, q))(clip.rotations, arms)
    gate = 1.0 - smoothstep(quat.angle_between(arms, held) / _ARM_CLAMP_RAD - 1.0)  # (W, J)
    arm_held = quat.slerp(arms, held, gate)
    upper = jnp.asarray(upper_body_mask(character))[:, None]
    held = jnp.where(jnp.asarray(_trunk_mask(character))[:, None], held, jnp.where(upper, arm_held, arms))
    solved = eqx.tree_at(lambda o: o.pose.rotations, solved, held)
    pick = lambda x, y: jnp.where(jnp.reshape(w.engaged, w.engaged.shape + (1,) * (x.ndim - 1)), x, y)
    final = Pose(pick(solved.pose.root_position, clip.root_position), pick(solved.pose.rotations, clip.rotations),
                 clip.translations)
    return final, solved


class Measured(eqx.Module):
    """What the response's frames do: ``com_m (W, 3)``, the ``polygon`` of the feet on the ground,
    ``margin_m (W,)`` (the projected COM inside its boundary), ``planted (W,)`` (both feet held by
    the response: the frames whose margin counts) and the :class:`~anticipax.Metrics`."""

    com_m: Float[Array, "W 3"]
    polygon: SupportPolygon
    margin_m: Float[Array, " W"]
    planted: Bool[Array, " W"]
    metrics: Metrics


def measure_response(character, win: ClipWindow, feet: FeetPlan, final: Pose, solved: BalanceResult,
                     a: Anticipation, tl: Timeline, w: Weights, params: RuleParams) -> Measured:
    """Balance per frame (both feet count while the response holds them, else a foot near the
    ground) and the metrics of the window."""
    rig = character.rig
    q_f, p_f = fk_transforms(character, final)
    c = com_at(character, q_f, p_f)
    soles = sole_points(character, take_rows(q_f, rig.feet), take_rows(p_f, rig.feet))  # (W, 2, P, 3)
    # the clip's own soles, whose sliding is the clip's: the travelling clip's, and from the
    # release the resumed clip's (the one the return steps with)
    back = (win.times_s >= tl.release_s)[:, None, None]
    clip_q = jnp.where(back, take_rows(feet.q_resumed, rig.feet), take_rows(win.q_world, rig.feet))
    clip_p = jnp.where(back, take_rows(feet.p_resumed, rig.feet), take_rows(win.p_world, rig.feet))
    clip_soles = sole_points(character, clip_q, clip_p)
    # near the clip's floor (its lowest sole point in the window)
    low = jnp.min(soles[..., 1], axis=-1) - jnp.min(clip_soles[..., 1]) <= params.free_foot_height_m
    planted = w.engaged & (win.times_s >= tl.settle_s) & (win.times_s <= tl.release_s)
    polygon = support_from_soles(soles, low | planted[:, None])
    margin = -signed_distance_to_support(ground(c), polygon)
    margin = jnp.where(jnp.isfinite(margin), margin, -1.0)  # no foot on the ground: 1 m outside
    metrics = measure(character, feet.clip, final, win.times_s, tl, a, w, planted, margin, solved, soles, clip_soles,
                      (q_f, p_f), (feet.q_world, feet.p_world))
    return Measured(c, polygon, margin, planted, metrics)


def respond_window(character, motion: Motion, n_frames, threat: Threat, params: RuleParams, *, startle: bool, W: int,
                   solver: str, max_steps: int, com_tol_m: float = 1e-4, derivative: str = "jvp") -> Response:
    """The response program, stage by stage (``motion`` may be padded past its ``n_frames`` real
    frames, by repeating the last). The Response it returns holds the window's motion only
    (``W`` frames from ``window_start``); :func:`respond` puts it into the whole clip."""
    character = with_clip_range(character, motion.rotations)  # what the clip does is within limits
    given = threat  # an unusable threat (traced, so unchecked) is a miss: the response is the clip, all finite
    dtype = jnp.result_type(motion.rotations)
    threat = inert_unless_usable(threat, usable(threat, jnp.asarray(n_frames - 1, dtype) * motion.frame_time_s))
    t_a = jnp.asarray(threat.appear_time_s, dtype)
    halted = halt(character, motion, t_a, params.plant_lookahead_s)  # the character stops to respond; the joints play on
    a = anticipate(character, halted, threat, params)  # the threat's features and the key poses
    win = clip_window(character, motion, halted, n_frames, t_a, W)
    tl = make_timeline(t_a, a.features.contact_time_s, a.features.will_hit, params, startle, win.end_limit_s)
    w = weights(tl, win.times_s)
    feet = plan_feet(character, motion, halted, win, tl, w, params)
    frames = blend_frames(character, a, tl, w, feet, params, win.times_s)
    solved = balance_frames(character, frames, feet, params, solver=solver, max_steps=max_steps, com_tol_m=com_tol_m,
                            derivative=derivative)
    final, solved = finish(character, frames, solved, feet, w, win.times_s)
    m = measure_response(character, win, feet, final, solved, a, tl, w, params)
    window = Motion(final.root_position, final.rotations, motion.frame_time_s, final.translations, None)
    return Response(window, given, params, tl, a, feet.planted, feet.shift_m, win.start, win.times_s, w, m.com_m,
                    m.polygon, m.margin_m, m.planted, frames.hand_targets, solved, m.metrics, resume_delay_s(tl))


_respond_program = eqx.filter_jit(respond_window)
_assemble_program = eqx.filter_jit(assemble)


@needs_roles
def respond(character, motion: Motion, threat: Threat, params: RuleParams | None = None, *, startle: bool = True,
            window_s: float | None = None, solver: str = RESPONSE_SOLVER, max_steps: int = 12,
            com_tol_m: float = 1e-4, derivative: str = "jvp") -> Response:
    """The response of ``character`` playing ``motion`` to ``threat`` (see the module docstring
    and :mod:`anticipax.timeline` for the phases).

    ``startle``: include the startle pose (if there is time). ``window_s``: the response window
    (static; see :func:`window_frames`), needed when ``params`` are traced. ``solver``,
    ``max_steps`` and ``derivative`` go to the per-frame balance (``derivative="vjp"``: its
    implicit derivative for reverse mode only, ``grad`` and ``vjp``, in a smaller program, as the
    tuning program uses; the default ``"jvp"`` serves forward mode too). One threat: batch with
    ``jax.vmap``.

    Compiled on its own: the character, the clip (padded to :func:`bucket_frames`), the threat and
    the parameters are arguments, so another clip of the same rig, frame rate and length bucket, or
    another threat, runs the same compiled program; a plain call costs milliseconds after the first.

    The impact is taken physically by :func:`anticipax.simulate` (``ax.simulate(character, motion,
    response)``), which returns a :class:`~anticipax.dynamics.SimulatedResponse`.

    Inside another traced program (a loss, a ``vmap``) the call is traced inline with the rest.

    Arguments:
        character: the :class:`~anticipax.Character` (skeleton, rig, body, limits).
        motion: the clip it plays, a :class:`~anticipax.Motion` of ``T`` frames.
        threat: one :class:`~anticipax.Threat` (``jax.vmap`` for a batch).
        params: the rules' settings, :class:`~anticipax.RuleParams` (default ``RuleParams()``).
        startle: include the startle pose (when there is time for it).
        window_s: the response window in seconds (static); needed when ``params`` are traced.
        solver: the per-frame balance search: ``"broyden"``, ``"gauss-newton"`` or ``"bfgs"``.
        max_steps: the most steps of each frame's balance search.
        com_tol_m: the balance search's tolerance on the projected COM, metres (static).
        derivative: ``"jvp"`` (forward and reverse mode) or ``"vjp"`` (reverse mode only, a
            smaller program): the per-frame balance's implicit derivative.

    Returns:
        A :class:`Response`: ``motion`` (the whole clip with the response in it), the timeline, the
        key poses, the planted feet, per-frame COM, support and margin, and the metrics.
    """
    W = window_frames(motion, params, window_s)
    if solver not in ("gauss-newton", "broyden", "bfgs"):
        raise ValueError(f"respond: solver must be gauss-newton, broyden or bfgs; got {solver!r}")
    if derivative not in DERIVATIVES:
        raise ValueError(f"respond: derivative must be one of {', '.join(DERIVATIVES)}; got {derivative!r}")
    params = RuleParams() if params is None else params.arrays()
    args = (strip_metadata(character), pad_clip(motion), jnp.asarray(motion.num_frames, jnp.int32), threat, params)
    static = dict(startle=bool(startle), W=W, solver=solver, max_steps=int(max_steps), com_tol_m=float(com_tol_m),
                  derivative=derivative)
    response = programs.run("respond", respond_window, args, static, _respond_program)
    if any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(response)):
        return assemble(motion, response)  # inside another program: traced inline with the rest
    # outside one, compiled as one program (its operations one at a time would each compile their
    # own, about 30 ms apiece on 2 cores); the Euler reference is the writer's, not the program's
    bare = Motion(motion.root_positions, motion.rotations, motion.frame_time_s, motion.translations)
    out = _assemble_program(bare, response)
    return eqx.tree_at(lambda r: r.motion, out, dataclasses.replace(out.motion, euler_reference_deg=motion.euler_reference_deg))
