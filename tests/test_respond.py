"""The response (anticipax.respond) over threat sweeps on humanoid3d and the CMU rig: its timing,
the clip outside it, balance, feet, blocks and smoothness, checked against independent
recomputation from the output motion; BVH (through bvhio) and archive output."""

import functools
import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import anticipax as ax
from anticipax._src.io.archive import ArchiveError
from anticipax import RuleParams
from anticipax._src.maths import minimum_jerk
from anticipax._src.timeline import make_timeline, weights
import reference
from helpers import bvhio_world_positions, joint_limit_excess, limits_rotvec, make_sweep

N = {"humanoid3d": 96, "cmu": 48}
WINDOW_S = 2.4  # covers the longest response of the default parameters (2.33 s)
#: Peak joint angular speed may exceed the clip's own peak by this much (rad/s). The median
#: excess is 6 rad/s on humanoid3d and 17 on the CMU rig (its knees in the return step, at 60 fps;
#: the startle is reached in 80 ms, a block in 0.2 s at the least); the worst measured 15 and 31
#: rad/s (28 and 51 before the blocking arms' bend planes were carried over the frames).
#: docs/guide/response.md, "Measured by the tests".
PEAK_SPEED_BOUND_RPS = 35.0
TYPICAL_SPEED_EXCESS_RPS = {True: 8.0, False: 20.0}  # keyed by "is humanoid3d"


def _stack(tree, n):
    return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n, *jnp.shape(x))), tree)


@functools.lru_cache(maxsize=None)
def _responses(which):
    import conftest

    if which == "humanoid3d":
        character, motion = ax.load_default()
        motion = ax.cycle(motion, 3.0)
    else:
        character, motion = ax.load_bvh(conftest.shared_path("cmu-iclone", "002_01.bvh"))
    n = N[which]
    sweep = make_sweep(character, motion, n, seed=3, halted=True)
    # the first threat passes 5 m to the side of the character: a clear miss
    pos, vel = np.array(sweep.position_m), np.array(sweep.velocity_mps)
    pos[0] += [0.0, 0.0, 5.0]
    vel[0] = [-8.0, 0.0, 0.0]
    threats = ax.Threat(pos, vel, sweep.radius_m, sweep.mass_kg, sweep.appear_time_s, np.array(sweep.gravity))
    fn = jax.jit(jax.vmap(lambda th, p: ax.respond(character, motion, th, p, window_s=WINDOW_S)))
    params = jax.tree_util.tree_map(lambda x: jnp.full((n,), float(x), jnp.float64), RuleParams())
    return character, motion, threats, fn, params, fn(threats, params)


@pytest.fixture(params=["humanoid3d", "cmu"])
def sweep(request):
    return _responses(request.param)


def _one(tree, i):
    return jax.tree_util.tree_map(lambda x: x[i], tree)


def test_timing_and_the_clip_outside_the_response(sweep):
    """Startle at appear + 80 ms to within a frame; frames before the appearance are the clip,
    frames after the return the clip resumed from its phase at the appearance: ``release -
    appear`` behind its clock (interpolated between frames: numpy lerp and slerp, here) and moved
    by the reported ground-plane shift."""
    character, motion, threats, fn, params, r = sweep
    dt = motion.frame_time_s
    tl = r.timeline
    active = np.asarray(tl.active)
    assert not active[0] and active[1:].mean() > 0.9
    on = active & np.asarray(tl.startle_on)
    assert on.mean() > 0.8
    lat = np.asarray(r.metrics.startle_latency_s)[on]
    assert np.all(np.abs(lat - 0.08) <= dt + 1e-9), np.abs(lat - 0.08).max()
    t = np.arange(motion.num_frames) * dt
    clip_rot, clip_root = np.asarray(motion.rotations), np.asarray(motion.root_positions)
    rot, root = np.asarray(r.motion.rotations), np.asarray(r.motion.root_positions)
    shift, delay = np.asarray(r.root_shift_m), np.asarray(r.resume_delay_s)
    np.testing.assert_allclose(delay[active], np.asarray(tl.release_s - tl.appear_s)[active], rtol=0, atol=1e-12)
    for i in range(len(active)):
        before = t < float(tl.appear_s[i])
        assert np.array_equal(rot[i, before], clip_rot[before]) and np.array_equal(root[i, before], clip_root[before])
        after = t > float(tl.end_s[i]) + 1e-9
        want_root, want_rot = (x[after] for x in reference.resumed_clip(motion, delay[i], shift[i]))
        assert np.max(np.abs(rot[i, after] - want_rot), initial=0.0) <= 1e-9, i
        assert np.max(np.abs(root[i, after] - want_root), initial=0.0) <= 1e-9, i
    # a miss is the clip, untouched, with no shift or delay
    assert np.array_equal(rot[0], clip_rot) and np.array_equal(root[0], clip_root) and np.all(shift[0] == 0)
    assert delay[0] == 0


def test_balance_feet_block_and_smoothness(sweep):
    character, motion, threats, fn, params, r = sweep
    m = r.metrics
    active = np.asarray(r.timeline.active)
    margin = np.asarray(m.min_margin_m)[active]
    assert np.mean(margin >= 0) >= 0.99, np.sort(margin)[:5]
    assert np.asarray(m.planted_frames)[active].min() > 0
    skate = np.asarray(m.foot_skate_cm)[active]
    # skate counts from the clip's own floor (these CMU soles stand 4-6 cm above y = 0, where a
    # fixed 2 cm threshold never counted them), every sole point (heel and toe) while it touches
    # it, beyond the clip's own as the response plays it (resumed from its phase at the
    # appearance). The CMU rig's worst is 0.99 cm in 48 (the any-rig issue asks at most 1 cm),
    # nine in ten under 0.9 cm. docs/guide/response.md states these.
    if character.name == "humanoid3d":
        assert skate.max() < 0.75, skate.max()
    else:
        assert skate.max() < 1.0 and np.percentile(skate, 90) < 0.95, (skate.max(), np.percentile(skate, 90))
    reach = np.asarray(m.block_reachable) & active[:, None]
    assert reach.sum() >= 3
    err = np.asarray(m.block_error_m)[reach]
    assert err.max() < 0.005, np.sort(err)[-3:]
    excess = (np.asarray(m.peak_angular_velocity_rps) - np.asarray(m.clip_peak_angular_velocity_rps))[active]
    assert excess.max() <= PEAK_SPEED_BOUND_RPS, excess.max()
    assert np.median(excess) <= TYPICAL_SPEED_EXCESS_RPS[character.name == "humanoid3d"], np.median(excess)
    assert np.asarray(m.untouched_deviation_rad).max() <= 1e-9
    assert np.asarray(m.converged_fraction)[active].mean() >= 0.99
    assert np.all(np.isfinite(np.asarray(r.motion.rotations))) and np.all(np.isfinite(np.asarray(r.margin_m)))


def test_returning_feet_turn_with_the_feet_they_follow(sweep):
    """Over the return each foot goes from where it was planted to the resumed clip's foot, and
    it turns the same way: its world rotation (numpy FK of the output) lies on the shortest arc
    between its planted rotation and the resumed clip's foot (numpy FK of the numpy resumed clip),
    to 1e-4 rad, in every frame of the return of every response; at the end it is the clip's foot.
    (A foot turned as the clip playing on had it while it followed the resumed foot's path was
    heel-up in a landing step, and scraped its toe 10 cm in a frame.)"""
    character, motion, threats, fn, params, r = sweep
    feet = list(character.rig.feet)
    tl = r.timeline
    t = np.arange(motion.num_frames) * motion.frame_time_s
    qw = reference.fk(character.skeleton, np.asarray(r.motion.root_positions), np.asarray(r.motion.rotations))[0][:, :, feet]
    angle = lambda a, b: 2 * np.arccos(np.clip(np.abs(np.sum(a * b, -1)), 0, 1))
    checked = 0
    for i in np.flatnonzero(np.asarray(tl.active)):
        root, rot = reference.resumed_clip(motion, float(r.resume_delay_s[i]), np.zeros(3))
        back = reference.fk(character.skeleton, root, rot)[0][:, feet]
        ret = np.flatnonzero((t > float(tl.release_s[i])) & (t < float(tl.end_s[i])))
        planted = np.asarray(r.support.rotations[i])[None]
        off_arc = angle(qw[i, ret], planted) + angle(qw[i, ret], back[ret]) - angle(planted, back[ret])
        assert off_arc.max() <= 1e-4, (i, off_arc.max())
        checked += ret.size
    assert checked > 100


#: responses of the humanoid3d sweep whose arms end past their limits: one, an arm out through
#: the half-turn shell, where the clamp would jump between the box's faces (12 before the clamp)
ARMS_PAST_LIMITS = {"humanoid3d": 1, "cmu": 0}


def test_the_arms_end_within_their_limits_and_the_metric_reads_the_final_motion(sweep):
    """After the arms ease back from their limits, what the easing leaves is clamped away: arms
    past their limits (read in numpy and scipy on the output motion, against the limits widened
    by the clip's range of motion, 1e-3 rad) in at most :data:`ARMS_PAST_LIMITS` responses. And
    ``Metrics.limit_excess_rad`` is the final motion's, not the balance solve's before the easing
    (which read up to 1.15 rad on this sweep where the final motion is within its limits): it is
    at most the excess read here (which widens the limits by less), to 1e-9."""
    character, motion, threats, fn, params, r = sweep
    rig = character.rig
    lo, hi = np.asarray(character.limits.lo, np.float64), np.asarray(character.limits.hi, np.float64)
    clip_rv = limits_rotvec(character, motion.rotations)
    lo, hi = np.minimum(lo, clip_rv.min(0)), np.maximum(hi, clip_rv.max(0))
    excess = joint_limit_excess(character, limits_rotvec(character, r.motion.rotations), lo, hi)  # (N, T, J)
    arms = [*rig.upper_arms, *rig.forearms]
    active = np.asarray(r.timeline.active)
    over = excess[:, :, arms].max(axis=(1, 2))[active]
    name = "humanoid3d" if character.name == "humanoid3d" else "cmu"
    assert (over > 1e-3).sum() <= ARMS_PAST_LIMITS[name], np.sort(over)[-3:]
    metric = np.asarray(r.metrics.limit_excess_rad)[active]
    assert np.all(metric <= excess.max(axis=(1, 2))[active] + 1e-9), (metric.max(), excess.max())


def test_per_frame_quantities_match_the_output_motion(sweep):
    """COM, support and margin recomputed from the output motion by the numpy reference
    (tests/reference.py: its own forward kinematics, COM and scipy's hull); planted feet do not
    move; a blocking hand's path is a straight line from the startle to the block, and the hand is
    on it once the path has its full weight. Every response of the sweep."""
    character, motion, threats, fn, params, r = sweep
    rig = character.rig
    active = np.flatnonzero(np.asarray(r.timeline.active))
    straight, reached, eased = [], [], 0
    for i in active:
        ri = _one(r, i)
        i0, W = int(ri.window_start), ri.frame_times_s.shape[0]
        qw, pw = reference.motion_fk(character, ri.motion, np.arange(i0, i0 + W))
        com = reference.com(character, qw, pw)
        np.testing.assert_allclose(com, np.asarray(ri.com_m), atol=1e-9)
        planted = np.asarray(ri.planted)
        soles = reference.soles(character, qw, pw)[..., [0, 2]].reshape(W, -1, 2)
        com_xz = com[:, [0, 2]]
        margin = np.array([-reference.support_sdf(com_xz[k], soles[k]) for k in np.flatnonzero(planted)])
        np.testing.assert_allclose(margin, np.asarray(ri.margin_m)[planted], atol=1e-9)
        feet = pw[:, list(rig.feet)]
        assert np.abs(feet[planted] - feet[planted][:1]).max(initial=0.0) < 1e-6
        # a blocking hand's path from the startle to the sustained pose is the chord between its
        # ends, and the hand is on it wherever the path has its full weight (before that the
        # hand is handed over from the joint-space blend)
        t = np.asarray(ri.frame_times_s)
        seg = (t >= float(ri.timeline.startle_s)) & (t <= float(ri.timeline.sustain_s))
        hands = pw[:, list(rig.hands)]
        path = np.asarray(ri.hand_targets_m)
        full = np.asarray(ri.weights.sustained) >= 0.999
        for s in range(2):
            if not bool(ri.metrics.block_reachable[s]) or seg.sum() < 3:
                continue
            a, b = path[seg][0, s], path[seg][-1, s]
            d = (b - a) / max(np.linalg.norm(b - a), 1e-9)
            rel = path[seg][:, s] - a
            straight.append(np.linalg.norm(rel - np.outer(rel @ d, d), axis=-1).max())
            on = full & (t <= float(ri.timeline.release_s))
            # where the solved arm would pass its limits, the arm eases back toward the blended
            # pose instead (README, "The response"): the hand leaves the path then, by design
            if np.any(np.asarray(ri.outcomes.limit_excess_rad)[on] > 1e-9):
                eased += 1
                continue
            reached.append(np.linalg.norm(hands[on, s] - path[on, s], axis=-1).max(initial=0.0))
    assert len(straight) >= 3, len(straight)  # the sweep has blocks to check
    assert max(straight) < 1e-6, max(straight)
    assert max(reached) < 0.01, max(reached)
    # one humanoid3d block of the sweep's 18 has its arm eased from the frame after its contact: the
    # solve's arm jumps 0.35 rad past its limits in one frame and the hand 15 cm off the path (a
    # known defect of the per-frame arm solve, the any-rig issue's blocking-arm spikes)
    assert eased <= 1, (eased, len(reached))


def test_vmap_over_params():
    """The same compiled response, other parameters: the hold and the startle latency move."""
    character, motion, threats, fn, params, r0 = _responses("humanoid3d")
    n = threats.radius_m.shape[0]
    hold = jnp.asarray(np.linspace(0.05, 0.3, n), jnp.float64)
    p = eqx.tree_at(lambda q: (q.hold_s, q.startle_latency_s), params, (hold, jnp.full((n,), 0.12, jnp.float64)))
    r = fn(threats, p)
    tl = r.timeline
    active = np.asarray(tl.active & ~tl.compressed)
    held = np.asarray(tl.release_s - jnp.maximum(tl.contact_s, tl.sustain_s))
    np.testing.assert_allclose(held[active], np.asarray(hold)[active], atol=1e-12)
    on = active & np.asarray(tl.startle_on)
    assert np.all(np.abs(np.asarray(r.metrics.startle_latency_s)[on] - 0.12) <= motion.frame_time_s + 1e-9)


def test_the_return_steps_follow_the_clips_gait():
    """The return (timeline.foot_paths) on a made-up gait: the left clip foot stands through the
    return 20 cm from where the left foot was planted, the right one swings 70 cm forward in the
    middle of it. Each foot starts from its planted spot at the release and ends exactly on its
    clip foot at the end; the right foot does not leave its spot before its clip foot does (no
    slide while the clip's foot stands) and steps as it swings; the left one steps over in time,
    lifted; no frame jumps."""
    from anticipax._src.support import Support
    from anticipax._src.timeline import foot_paths

    p = RuleParams()
    tl = make_timeline(jnp.asarray(0.3), jnp.asarray(1.0), jnp.asarray(True), p)
    rel, end = float(tl.release_s), float(tl.end_s)
    dt = 1.0 / 60.0
    t = np.arange(0.0, 2.2, dt)
    clip = np.zeros((len(t), 2, 3))
    clip[:, 0] = [0.1, 0.08, 0.0]  # stands
    u = np.clip((t - (rel + 0.15)) / 0.3, 0.0, 1.0)
    swing = u ** 3 * (10 - 15 * u + 6 * u * u)
    clip[:, 1] = np.stack([np.full_like(t, -0.1), 0.08 + 0.1 * np.sin(np.pi * u), -0.3 + 0.7 * swing], -1)
    planted = np.array([[0.1, 0.08, 0.2], [-0.1, 0.08, -0.3]])
    rot = np.broadcast_to(np.array([1.0, 0, 0, 0]), (len(t), 2, 4))
    support = Support(jnp.asarray(planted), jnp.asarray(rot[0]), jnp.asarray([False, False]))
    _, pos = foot_paths(tl, jnp.asarray(t), support, jnp.asarray(rot), jnp.asarray(clip), p, jnp.asarray(clip))
    pos = np.asarray(pos)
    at = lambda x: int(np.argmin(np.abs(t - x)))
    np.testing.assert_allclose(pos[at(rel) - 1], planted, atol=1e-9)
    after = t >= end
    np.testing.assert_allclose(pos[after], clip[after], atol=1e-9)
    # no jump from the release on: each foot moves less than 6 m/s between frames (the clip's
    # swing peaks at 4.4)
    ret = t[1:] >= rel - dt
    speed = np.linalg.norm(np.diff(pos, axis=0), axis=-1)[ret] / dt
    assert speed.max() < 6.0, speed.max()
    # the right foot stays put (the slack: at most 1 cm) until its clip foot moves
    before = (t >= rel) & (t < rel + 0.15)
    assert np.linalg.norm(pos[before, 1] - planted[1], axis=-1).max() < 0.01
    # the left foot, whose clip foot stands, steps over: lifted (6 cm) half way
    half = int(np.argmin(np.abs(np.linalg.norm(pos[:, 0, [0, 2]] - planted[0, [0, 2]], axis=-1) - 0.1)))
    assert pos[half, 0, 1] - 0.08 > 0.5 * float(p.step_height_m), pos[half, 0, 1]


def test_timeline_weights_are_smooth_and_phased():
    p = RuleParams()
    assert float(minimum_jerk(0.0)) == 0.0 and float(minimum_jerk(1.0)) == 1.0
    for u in (0.0, 1.0):
        assert abs(float(jax.grad(minimum_jerk)(u))) < 1e-12
        assert abs(float(jax.grad(jax.grad(minimum_jerk))(u))) < 1e-9
    tl = make_timeline(jnp.asarray(0.3), jnp.asarray(1.0), jnp.asarray(True), p)
    assert bool(tl.startle_on) and float(tl.startle_s) == pytest.approx(0.38)
    assert float(tl.sustain_s) == pytest.approx(0.95) and float(tl.release_s) == pytest.approx(1.15)
    assert float(tl.end_s) == pytest.approx(1.75)
    t = jnp.linspace(0.0, 2.0, 20001)
    w = weights(tl, t)
    for name in ("sustained", "balance", "resume"):
        x = np.asarray(getattr(w, name))
        assert np.abs(np.diff(x)).max() < 1e-2, name  # continuous: no jump between samples
        assert x.min() >= 0 and x.max() <= 1
    # the startle weight drops at release, where the sustained weight is 1 and hides it: the
    # blended offsets slerp(slerp(1, S, ws), P, wp) are continuous
    ws, wp = np.asarray(w.startle), np.asarray(w.sustained)
    jump = np.abs(np.diff(ws)) > 1e-2
    assert np.all(wp[1:][jump] > 1.0 - 1e-6) and np.all(wp[:-1][jump] > 1.0 - 1e-6)
    # no time for a startle: it is left out
    fast = make_timeline(jnp.asarray(0.3), jnp.asarray(0.5), jnp.asarray(True), p)
    assert not bool(fast.startle_on)
    late = make_timeline(jnp.asarray(0.3), jnp.asarray(0.35), jnp.asarray(True), p)
    assert bool(late.late)
    # the approach to the sustained pose takes approach_min_s at least (0.2 s): from the startle
    # (contact 0.3 s after the appearance: sustained at 0.58, not 0.55) or, without one, from the
    # appearance (sustained at 0.5, when the threat arrives; 0.15 s after it for a threat 0.05 s away)
    assert float(p.approach_min_s) == 0.2
    quick = make_timeline(jnp.asarray(0.3), jnp.asarray(0.6), jnp.asarray(True), p)
    assert bool(quick.startle_on) and float(quick.sustain_s) == pytest.approx(0.58) and not bool(quick.late)
    assert float(fast.sustain_s) == pytest.approx(0.5) and not bool(fast.late)
    assert float(late.sustain_s) == pytest.approx(0.5) and float(late.release_s) == pytest.approx(0.65)
    slow = make_timeline(jnp.asarray(0.3), jnp.asarray(0.6), jnp.asarray(True), RuleParams(approach_min_s=0.0))
    assert float(slow.sustain_s) == pytest.approx(0.55)


def _numpy_pace(hands, shoulders, upper, fore, band):
    """The arm's joint-space distance travelled along hand positions ``hands (N, 3)`` (shoulder
    ``shoulders (N, 3)``), cumulative: the hand's moves over the arm's length, the turns of the
    shoulder-to-hand direction, the changes of the elbow's inner angle (law of cosines on the
    soft-reach distance), taken together, written out in numpy."""
    rel = hands - shoulders
    d = np.linalg.norm(rel, axis=-1)
    L = upper + fore
    s0 = L - band
    d = np.where(d > s0, s0 + band * (1.0 - np.exp(-(d - s0) / band)), d)
    bend = np.arccos(np.clip((upper ** 2 + fore ** 2 - d ** 2) / (2 * upper * fore), -1.0, 1.0))
    u = rel / np.linalg.norm(rel, axis=-1, keepdims=True)
    turn = np.arccos(np.clip(np.sum(u[1:] * u[:-1], -1), -1.0, 1.0))
    step = np.sqrt((np.linalg.norm(np.diff(hands, axis=0), axis=-1) / L) ** 2 + np.diff(bend) ** 2 + turn ** 2)
    return np.concatenate([[0.0], np.cumsum(step)]), bend


def test_a_hand_keeps_its_straight_path_at_the_arms_even_pace():
    """``paced_progress`` retimes a hand along its straight path so that the arm's joints move at
    an even pace (the method's straight-line hand paths, with the elbow no longer straightening
    in the few frames where the path crosses the arm's length). A hand from beside the shoulder
    out past the arm's reach (a 30 + 26 cm arm, its shoulder moving 5 cm), at a minimum-jerk
    progress over 61 frames: the ends are kept (1e-12) and the progress rises; the hand stays on
    its line; the joint-space distance it has covered (``_numpy_pace``) is the timeline's
    progress to 2 % of the whole (the pace is measured on 17 points); and the elbow's largest
    change in a frame is under 0.8 of the untimed path's (measured 0.73: the turn of the
    shoulder-to-hand direction and the hand's own move share the pace)."""
    from anticipax._src.timeline import paced_progress

    upper, fore = np.array([0.30]), np.array([0.26])
    band = 0.15 * (upper + fore)
    start, end = np.array([[0.12, -0.22, 0.10]]), np.array([[0.62, 0.12, 0.28]])
    sh0, sh1 = np.zeros((1, 3)), np.array([[-0.05, 0.0, 0.0]])
    w = np.asarray(minimum_jerk(jnp.linspace(0.0, 1.0, 61)))
    s = np.asarray(paced_progress(jnp.asarray(w), *(jnp.asarray(x) for x in (start, end, sh0, sh1, upper, fore, band))))[:, 0]
    assert abs(s[0]) <= 1e-12 and abs(s[-1] - 1.0) <= 1e-12 and np.all(np.diff(s) >= 0.0)
    hands, shoulders = start + s[:, None] * (end - start), sh0 + s[:, None] * (sh1 - sh0)
    along = np.cross(hands - start, (end - start) / np.linalg.norm(end - start))
    assert np.abs(along).max() <= 1e-12
    pace, bend = _numpy_pace(hands, shoulders, upper[0], fore[0], band[0])
    assert np.abs(pace / pace[-1] - w).max() <= 0.02, np.abs(pace / pace[-1] - w).max()
    plain = start + w[:, None] * (end - start)
    _, bend_plain = _numpy_pace(plain, sh0 + w[:, None] * (sh1 - sh0), upper[0], fore[0], band[0])
    assert np.abs(np.diff(bend)).max() < 0.8 * np.abs(np.diff(bend_plain)).max(), (
        np.abs(np.diff(bend)).max(), np.abs(np.diff(bend_plain)).max())


def test_bvh_export_reimports_with_bvhio(tmp_path):
    character, motion, threats, fn, params, r = _responses("cmu")
    i = int(np.flatnonzero(np.asarray(r.timeline.active))[0])
    ri = _one(r, i)
    out = tmp_path / "response.bvh"
    ax.save_bvh(out, character, ri.motion)
    assert character.file_up == "y"
    names, pos = bvhio_world_positions(out, range(ri.motion.num_frames))
    assert names == list(character.joint_names)
    ours = np.asarray(ax.fk(character, ri.motion))
    # bvhio composes in float32: 2e-6 m on these files (tests/test_bvh.py), the file 6 decimals
    assert np.abs(pos * character.file_scale_m - ours).max() < 5e-6
    c2, m2 = ax.load_bvh(out)
    np.testing.assert_allclose(np.asarray(ax.fk(c2, m2)), ours, atol=2e-6)


def test_archive_round_trip_and_errors(tmp_path):
    character, motion, threats, fn, params, r = _responses("humanoid3d")
    ri = _one(r, 1)
    path = tmp_path / "r.npz"
    ri.save(path)
    back = ax.load_response(path)
    a, b = jax.tree_util.tree_leaves(ri), jax.tree_util.tree_leaves(back)
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert np.array_equal(np.asarray(x), np.asarray(y))
    assert back.motion.frame_time_s == ri.motion.frame_time_s
    with np.load(path, allow_pickle=False) as z:  # numpy alone reads it
        assert "motion/rotations" in z.files and json.loads(str(z["__tree__"]))["kind"] == "response"
    bad = tmp_path / "bad.npz"
    bad.write_text("not an archive")
    with pytest.raises(ArchiveError, match="bad.npz: not a numpy archive"):
        ax.load_response(bad)
    np.savez(tmp_path / "plain.npz", x=np.zeros(3))
    with pytest.raises(ArchiveError, match="no __tree__"):
        ax.load_response(tmp_path / "plain.npz")
    with pytest.raises(ArchiveError, match="no such file"):
        ax.load_response(tmp_path / "missing.npz")


def test_bad_options_are_clear():
    character, motion = ax.load_default()
    th = ax.Threat([2.0, 1.4, 0.5], [-8.0, 0.0, -2.0], 0.1, 0.5, 0.3)
    with pytest.raises(ValueError, match="window_s must be a positive number"):
        ax.respond(character, motion, th, window_s=-1.0)
    with pytest.raises(ValueError, match="pass window_s"):
        jax.vmap(lambda p: ax.respond(character, motion, th, p))(_stack(RuleParams(), 2))
    with pytest.raises(ValueError, match="threat direction must be one of"):
        ax.aimed_threat(character, motion, direction="sideways")
    with pytest.raises(ValueError, match="threat speed out of range"):
        ax.aimed_threat(character, motion, speed_mps=-3.0)


def test_a_joint_within_its_limits_on_either_rotation_vector_is_within_them():
    """A rotation has two rotation vectors, ``v`` and ``v - 2 pi v / |v|``. A shoulder raised
    overhead through the half turn (humanoid3d's left shoulder at ``v = (1.71, -0.04, 2.56)``,
    inside its limits, from a clip pose whose nearest branch is the other one) is within its
    limits: no excess, and the clamp leaves it as it is (to 1e-12). Before, the branch nearest
    the clip's was read alone: 1.8 rad past the limits, and a clamp would turn the arm there."""
    from anticipax import quaternion as quat
    from anticipax._src.limits import enforce_limits, limit_excess

    character, motion = ax.load_default()
    j = character.skeleton.names.index("left_shoulder")
    lo, hi = np.asarray(character.limits.lo)[j], np.asarray(character.limits.hi)[j]
    v = np.array([1.71, -0.04, 2.56])
    assert np.all((v >= lo) & (v <= hi)) and np.linalg.norm(v) < np.pi
    other = v - 2 * np.pi * v / np.linalg.norm(v)
    assert np.max(np.maximum(lo - other, 0) + np.maximum(other - hi, 0)) > 1.0  # the other branch is outside
    clip = np.asarray(motion.rotations[0], np.float64).copy()
    clip[j] = np.asarray(quat.from_rotvec(jnp.asarray([0.53, -0.61, -0.82])))
    assert np.sum((other - [0.53, -0.61, -0.82]) ** 2) < np.sum((v - [0.53, -0.61, -0.82]) ** 2)  # and nearer the clip's
    pose = clip.copy()
    pose[j] = np.asarray(quat.from_rotvec(jnp.asarray(v)))
    assert float(np.max(np.asarray(limit_excess(character, jnp.asarray(clip), jnp.asarray(pose)))[j])) == 0.0
    held = np.asarray(enforce_limits(character, jnp.asarray(clip), jnp.asarray(pose)))[j]
    assert np.abs(np.abs(held @ pose[j]) - 1.0) < 1e-12


def test_arms_past_their_limits_ease_back_toward_the_blended_pose():
    """An arm solve that passes the arm's limits by ``e`` rad is slerped back toward the blended
    pose by ``p = 1 - exp(-(e / 0.2)^2)`` (numpy, here): nothing at all within the limits, 22 % at
    0.1 rad, 63 % at 0.2, 99.8 % at 0.5; the other joints are the solve's. Frames a second apart
    take their own pull; at 30 fps the pull is spread over the frames around as the largest of
    ``p_s exp(-((t - t_s) / 0.08)^2 / 2)`` (numpy): an elbow whose excess comes in one frame
    (0.5 rad) is pulled back over the frames before it, by at most 0.26 of the way per frame,
    instead of all of the way in that frame."""
    from anticipax import quaternion as quat
    from anticipax._src.respond import _arms_within_limits

    character, motion = ax.load_default()
    rig = character.rig
    lo = np.asarray(character.limits.lo)
    elbow = rig.forearms[0]
    axis = int(np.argmax(np.abs(np.asarray(character.skeleton.hinge_axes)[elbow])))  # the elbow's hinge
    run = jax.jit(lambda b, s, t: _arms_within_limits(character, b, s, t))

    def case(over, times):
        blended = np.asarray(motion.rotations[np.arange(len(over)) % motion.num_frames], np.float64)
        solved = blended.copy()
        rv = np.zeros((len(over), 3))
        rv[:, axis] = lo[elbow, axis] - over
        solved[:, elbow] = np.asarray(quat.from_rotvec(jnp.asarray(rv)))
        solved[:, rig.thighs[0]] = np.asarray(quat.from_rotvec(jnp.asarray([0.3, 0.1, 0.0])))  # not an arm
        out = np.asarray(run(jnp.asarray(blended), jnp.asarray(solved), jnp.asarray(times)))
        # the blended pose's own elbow is inside, so the limits are not widened
        assert np.all(np.asarray(quat.to_rotvec(jnp.asarray(blended[:, elbow])))[:, axis] >= lo[elbow, axis])
        pull = 1.0 - np.exp(-np.square(np.maximum(over, 0.0) / 0.2))
        spread = np.max(pull[None, :] * np.exp(-0.5 * np.square((times[:, None] - times[None, :]) / 0.08)), axis=1)
        for k in range(len(over)):
            for j in (rig.upper_arms[0], elbow):
                want = np.asarray(quat.slerp(jnp.asarray(solved[k, j]), jnp.asarray(blended[k, j]), jnp.asarray(spread[k])))
                assert min(np.abs(out[k, j] - want).max(), np.abs(out[k, j] + want).max()) < 1e-9, (k, j, spread[k])
        others = [j for j in range(character.num_joints) if j not in (rig.upper_arms[0], elbow)]
        np.testing.assert_allclose(out[:, others], solved[:, others], rtol=0, atol=1e-12)  # the other arm: slerp(., ., 0)
        np.testing.assert_array_equal(out[:, rig.thighs[0]], solved[:, rig.thighs[0]])
        return pull, spread

    over = np.array([-0.3, 0.1, 0.2, 0.5])  # -0.3: inside, 0.3 rad from the lower limit
    pull, spread = case(over, np.arange(4.0))
    np.testing.assert_allclose(pull, [0.0, 0.2212, 0.6321, 0.9981], atol=1e-4)
    np.testing.assert_allclose(spread, pull, rtol=0, atol=1e-12)  # a second apart: each its own
    # at 30 fps, an excess of 0.5 rad from frame 15 on
    over = np.where(np.arange(30) < 15, -0.3, 0.5)
    pull, spread = case(over, np.arange(30) / 30.0)
    assert np.all(spread >= pull - 1e-15)
    assert np.abs(np.diff(spread)).max() <= np.exp(-0.5) / 0.08 / 30.0 + 1e-12  # 0.253 per frame
    assert 0.1 < spread[14] < 0.99 and spread[10] > 0.01  # pulled back ahead of the excess


def test_key_poses_blend_on_a_straight_line_inside_the_limits():
    """A shoulder swinging between two key poses inside its limits (rotation vectors (0.3, -1.45,
    -0.6) and (0.3, 1.4, 1.0), where the humanoid3d shoulder's y range is +-1.5 rad) follows the straight line between them in rotation-vector space (scipy's exponential
    map of the line, here, to 1e-12), so it never passes its limits. The quaternion slerp between
    the same poses leaves the limits through the half-turn shell (checked, with scipy's Slerp): a
    clamp of that path jumps between the box's opposite faces, the blocking-arm spike the fidelity
    benchmark measured."""
    from scipy.spatial.transform import Rotation, Slerp

    from anticipax._src.limits import blend_within_limits, rotvec_offsets

    character, motion = ax.load_default()
    j = character.rig.upper_arms[0]
    assert character.skeleton.joint_types[j] == "ball"
    lo, hi = np.asarray(character.limits.lo)[j], np.asarray(character.limits.hi)[j]
    assert character.limits.centre is None
    clip = jnp.asarray(motion.rotations[0], jnp.float64)
    rv_a, rv_b = np.array([0.3, -1.45, -0.6]), np.array([0.3, 1.4, 1.0])
    assert np.all((lo <= rv_a) & (rv_a <= hi) & (lo <= rv_b) & (rv_b <= hi))
    to_q = lambda rv: jnp.asarray(Rotation.from_rotvec(rv).as_quat()[..., [3, 0, 1, 2]])
    key_a, key_b = clip.at[j].set(to_q(rv_a)), clip.at[j].set(to_q(rv_b))
    d_a, d_b = rotvec_offsets(character, key_a, clip), rotvec_offsets(character, key_b, clip)
    blend = jax.jit(lambda d: blend_within_limits(character, clip, d, clip))
    ws = np.linspace(0.0, 1.0, 21)
    outside = 0
    path = Slerp([0.0, 1.0], Rotation.from_rotvec(np.stack([rv_a, rv_b])))(ws)
    for w, slerped in zip(ws, path):
        got = np.asarray(blend((1.0 - w) * d_a + w * d_b))
        want = Rotation.from_rotvec((1.0 - w) * rv_a + w * rv_b).as_quat()[[3, 0, 1, 2]]
        assert min(np.abs(got[j] - want).max(), np.abs(got[j] + want).max()) < 1e-12, w
        others = [k for k in range(character.num_joints) if k != j]
        np.testing.assert_allclose(got[others], np.asarray(clip)[others], rtol=0, atol=1e-12)
        # the slerp's rotation vector, the shortest form (humanoid3d's limits are about the identity)
        v = slerped.as_rotvec()
        outside += bool(np.any(v < lo - 1e-6) or np.any(v > hi + 1e-6))
    assert outside >= 15, outside  # of 21


def test_the_pelvis_is_lowered_ahead_of_the_legs_reach():
    """``respond.plan_lowering`` on a made-up lowering (a 3 cm plateau and a one-frame 5 cm pop,
    30 fps) against a numpy dilation written out here: equal to 1e-12; never less than a frame's
    own lowering where it has faded in (from the startle to as long before the end); changing by
    at most ``max e^-1/2 / 0.06 s`` per second there; zero at and before the appearance and from
    the end on; and zero for no lowering."""
    from anticipax._src import respond as R
    from anticipax._src.timeline import make_timeline

    t = np.arange(90) / 30.0
    own = np.zeros(90)
    own[40:50] = 0.03
    own[60] = 0.05
    tl = make_timeline(jnp.asarray(0.5), jnp.asarray(1.2), jnp.asarray(True), RuleParams())
    plan = np.asarray(R.plan_lowering(jnp.asarray(own), jnp.asarray(t), tl))
    sigma = R._LOWER_AHEAD_S
    want = np.array([max(own[j] * np.exp(-0.5 * ((t[i] - t[j]) / sigma) ** 2) for j in range(90)) for i in range(90)])
    a, s, e = float(tl.appear_s), float(tl.startle_s), float(tl.end_s)
    lead = s - a
    mj = lambda u: np.clip(u, 0, 1) ** 3 * (10 - 15 * np.clip(u, 0, 1) + 6 * np.clip(u, 0, 1) ** 2)
    np.testing.assert_allclose(plan, mj((t - a) / lead) * mj((e - t) / lead) * want, atol=1e-12)
    full = (t >= s) & (t <= e - lead)
    assert np.all(plan[full] >= own[full] - 1e-15)
    rate = np.abs(np.diff(plan)) * 30.0
    both = full[1:] & full[:-1]
    assert rate[both].max() <= 0.05 * np.exp(-0.5) / sigma * 1.001, rate[both].max()
    assert np.all(plan[(t <= a) | (t >= e)] == 0.0)
    assert not np.any(np.asarray(R.plan_lowering(jnp.zeros(90), jnp.asarray(t), tl)))
