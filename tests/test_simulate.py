"""``ax.simulate(character, clip, ax.respond(...), library=...)``: the kinematic response handed to the integrator at
contact and back to motion capture (float64, the embedded walk, a library of the walk, a run and a get-up):
the library search against a brute-force numpy one, continuity at the hand-overs, the library clip
after them, the pelvis held up by the second simulation, the ball's momentum, a miss left alone,
batches."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import anticipax as ax
import reference
from conftest import shared_path

#: the library's clips besides the walk the character plays
OTHERS = ("run", "getup_faceup")


def _library_clips(clip):
    clips = {"walk": clip}
    for name in OTHERS:
        m = ax.load_default(name)[1]
        clips[name] = ax.cycle(m, 3.0) if name == "run" else m
    return clips


@pytest.fixture(scope="module")
def struck(default_character):
    character, clip = default_character
    clip = ax.cycle(clip, 3.0)
    library = ax.MotionLibrary.from_clips(character, _library_clips(clip))
    threats = [ax.aimed_threat(character, clip, direction="front", target="chest", speed_mps=8.0, mass_kg=1.0),
               ax.aimed_threat(character, clip, direction="left", target="head", speed_mps=10.0, mass_kg=0.3),
               ax.aimed_threat(character, clip, direction="front", target=3.0, speed_mps=8.0),  # passes overhead
               ax.aimed_threat(character, clip, direction="front", target="chest", speed_mps=12.0, mass_kg=8.0)]  # knocks down
    batch = jax.tree.map(lambda *x: jnp.stack(x), *threats)
    run = jax.jit(jax.vmap(lambda th, lib: ax.simulate(character, clip, ax.respond(character, clip, th), library=lib),
                           in_axes=(0, None)))
    out = run(batch, library)
    return character, clip, threats, out, library


def _one(out, i):
    return jax.tree.map(lambda x: x[i], out)


def test_hits_are_simulated_and_a_miss_is_left_alone(struck):
    out = struck[3]
    hit = np.isfinite(np.asarray(out.hit_time_s))
    assert hit.tolist() == [True, True, False, True]
    miss = _one(out, 2)
    np.testing.assert_array_equal(np.asarray(miss.motion.rotations), np.asarray(miss.kinematic.motion.rotations))
    np.testing.assert_array_equal(np.asarray(miss.motion.root_positions), np.asarray(miss.kinematic.motion.root_positions))
    assert not bool(np.any(np.asarray(miss.simulated)))


@pytest.mark.parametrize("i", [0, 1, 3])
def test_the_motion_is_the_clip_before_and_the_library_clip_after_the_simulation(struck, i):
    """Before the start frame the motion is the kinematic response exactly; after the blend every
    joint below the root is the library clip returned to, from its re-entry frame on (1e-12), and
    the root is that clip's turned and moved rigidly (its height and frame-to-frame steps kept)."""
    _, clip, _, out, library = struck
    r = _one(out, i)
    s, e, cf = int(r.start_frame), int(r.reentry_frame), int(r.clip_frame)
    chosen = library.clip(int(r.library_clip))
    m, kin = r.motion, r.kinematic.motion
    np.testing.assert_array_equal(np.asarray(m.rotations[:s]), np.asarray(kin.rotations[:s]))
    nb = int(np.ceil(0.4 / m.frame_time_s))
    after = np.arange(e + nb, min(m.num_frames, e + nb + chosen.num_frames - cf))
    c_idx = cf + after - e
    assert len(after) > 10
    np.testing.assert_allclose(np.asarray(m.rotations[after, 1:]), np.asarray(chosen.rotations[c_idx, 1:]), atol=1e-12)
    root, croot = np.asarray(m.root_positions[after]), np.asarray(chosen.root_positions[c_idx])
    np.testing.assert_allclose(root[:, 1], croot[:, 1], atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(np.diff(root[:, [0, 2]], axis=0), axis=1),
                               np.linalg.norm(np.diff(croot[:, [0, 2]], axis=0), axis=1), atol=1e-9)


def test_the_clips_and_frames_tracked_and_returned_to_are_the_brute_force_searchs(struck):
    """Both library searches of each hit against a brute-force numpy search (scipy rotations,
    every frame of every clip, resampled independently) on the simulated state the output shows:
    at the search frame (its pose and the frame before), among the frames that leave their clip
    playing through the blend, the clip and frame the second simulation tracks; at the re-entry
    frame, among those that play through the blend, the clip and frame the motion returns to, its
    cost to 1e-9. Where a reported frame is not the reference's own argmin, the two costs tie
    within 1e-9."""
    _, clip, _, out, library = struck
    clips = _library_clips(clip)
    ft = clip.frame_time_s
    for i in (0, 1, 3):
        r = _one(out, i)
        m, k, e = r.motion, int(r.search_frame), int(r.reentry_frame)
        assert int(r.start_frame) < k < e
        state = lambda f: ((np.asarray(m.root_positions[f - 1]), np.asarray(m.rotations[f - 1])),
                           (np.asarray(m.root_positions[f]), np.asarray(m.rotations[f])))
        for frame, left, got, cost in ((k, (e - k) * ft + 0.4, (r.tracked_clip, r.tracked_frame), None),
                                       (e, 0.4, (r.library_clip, r.clip_frame), float(r.match_error))):
            c, f, best, costs = reference.library_search(clips, library.frame_time_s, float(library.velocity_s),
                                                         *state(frame), ft, min_left_s=left)
            got = (int(got[0]), int(got[1]))
            assert got == (c, f) or abs(costs[got[0]][got[1]] - best) <= 1e-9, (i, frame, got, (c, f))
            if cost is not None:
                np.testing.assert_allclose(cost, best, rtol=1e-9, atol=1e-9)


def test_the_library_index_and_search_against_numpy(default_character):
    """The feature index and ``MotionLibrary.match`` against the brute force on queries that are
    not library frames (frames of the punch and the kick, and library frames rotated 0.05-0.3 rad
    per joint at random): every cost of every frame to 1e-9, the same argmin. A library frame
    turned about +Y and moved on the ground is found as itself at zero cost (1e-12) with that turn
    (1e-9). A clip at another rate (the get-up's 60 Hz) is resampled to the library's 30 Hz as the
    numpy slerp resamples it (1e-12)."""
    character, walk = default_character
    clips = _library_clips(ax.cycle(walk, 3.0))
    library = ax.MotionLibrary.from_clips(character, clips)
    frames = reference.library_frames(clips, library.frame_time_s)
    for c, (root, rot) in enumerate(frames):
        n = root.shape[0]
        assert int(library.lengths[c]) == n
        np.testing.assert_allclose(np.asarray(library.root_positions[c, :n]), root, atol=1e-12)
        d = np.abs(np.sum(np.asarray(library.rotations[c, :n]) * rot, -1))
        np.testing.assert_allclose(d, 1.0, atol=1e-12)
    ft = walk.frame_time_s
    match = jax.jit(lambda lib, p, q: lib.match(p, q, ft, min_left_s=0.5))
    costs = jax.jit(lambda lib, p, q: lib.costs(p, q, ft))
    rng = np.random.default_rng(3)
    queries = []
    for name, k in (("punch", 20), ("kick", 30)):
        m = ax.load_default(name)[1]
        queries.append(((np.asarray(m.root_positions[k - 1]), np.asarray(m.rotations[k - 1])),
                        (np.asarray(m.root_positions[k]), np.asarray(m.rotations[k]))))

    def noisy(q):
        v = rng.normal(size=q.shape[:-1] + (3,)) * rng.uniform(0.05, 0.3, q.shape[:-1] + (1,))
        return reference.qmul(q, np.asarray(ax.quaternion.from_rotvec(jnp.asarray(v))))

    for c, f in ((0, 40), (1, 10), (2, 60)):
        root, rot = frames[c]
        queries.append(((root[f - 1], noisy(rot[f - 1])), (root[f], noisy(rot[f]))))
    pose = lambda p: ax.Pose(jnp.asarray(p[0]), jnp.asarray(p[1]))
    for prev, cur in queries:
        ref_c, ref_f, ref_cost, ref_costs = reference.library_search(clips, library.frame_time_s,
                                                                     float(library.velocity_s), prev, cur, ft,
                                                                     min_left_s=0.5)
        got = np.asarray(costs(library, pose(prev), pose(cur)))
        for c, rc in enumerate(ref_costs):
            np.testing.assert_allclose(got[c, :len(rc)], rc, rtol=1e-9, atol=1e-9)
        found = match(library, pose(prev), pose(cur))
        assert (int(found.clip), int(found.frame)) == (ref_c, ref_f)
        np.testing.assert_allclose(float(found.cost), ref_cost, rtol=1e-9)
    # heading and ground position play no part
    root, rot = frames[2]  # the get-up (the cycled clips hold each frame once per cycle)
    for turn in (-2.5, 0.7, 3.0):
        yaw = np.array([np.cos(turn / 2), 0.0, np.sin(turn / 2), 0.0])
        moved = lambda r, q: (reference.qrot(yaw, r) + np.array([3.0, 0.0, -1.0]),
                              np.concatenate([reference.qmul(yaw, q[:1]), q[1:]], 0))
        found = match(library, pose(moved(root[59], rot[59])), pose(moved(root[60], rot[60])))
        assert (int(found.clip), int(found.frame)) == (2, 60)
        assert float(found.cost) <= 1e-12
        np.testing.assert_allclose(float(found.yaw_rad), np.arctan2(np.sin(turn), np.cos(turn)), atol=1e-9)


def test_the_second_simulation_holds_the_pelvis_up(struck):
    """Tracking the clip it returns to, the struck body does not sag: the pelvis stays within 8 cm
    of its height at the start of the simulation (measured 0.6 and 2.6 cm; 3.5 and 1.0 cm on the
    softer ground before the torque limits' active set, 4.9 and 4.4 on a floor at y = 0 rather
    than the clip's; with the servos
    tracking the kinematic response until the blend, before the library search, 15 and 9 cm)."""
    out = struck[3]
    for i in (0, 1):
        r = _one(out, i)
        span = np.flatnonzero(np.asarray(r.simulated))
        y = np.asarray(r.motion.root_positions[span, 1])
        assert y[0] - y.min() < 0.08, (i, y[0] - y.min())


def test_a_body_knocked_down_returns_to_the_get_up(struck):
    """An 8 kg ball at 12 m/s on the chest knocks the walker down: the pelvis falls below 30 cm in
    the simulation. The first search (0.2 s after contact, the body still upright) tracks the
    walk; the search at the hand-over finds the body lying and returns to the get-up, not to a
    walk the blend would lift the body into; after the blend the motion is the get-up (the test
    above); no sole point sinks more than 3 cm into the ground."""
    character, _, _, out, library = struck
    r = _one(out, 3)
    span = np.flatnonzero(np.asarray(r.simulated))
    y = np.asarray(r.motion.root_positions[:, 1])
    assert y[span].min() < 0.3 and y[int(r.reentry_frame)] < 0.3, (y[span].min(), y[int(r.reentry_frame)])
    assert library.names[int(r.tracked_clip)] == "walk"
    assert library.names[int(r.library_clip)] == "getup_faceup"
    pts = ax.foot_contact_points(character, ax.Pose(r.motion.root_positions[span], r.motion.rotations[span]))
    assert float(jnp.min(pts[..., 1])) > -0.03


def test_a_library_of_another_skeleton_or_a_bad_window_is_refused(struck):
    character, clip, _, out, _ = struck
    r = _one(out, 0).kinematic
    other = ax.Motion(jnp.zeros((3, 3)), jnp.tile(jnp.asarray([1.0, 0, 0, 0]), (3, 4, 1)), 1 / 30)
    with pytest.raises(ValueError, match="clip 'other' has 4 joints; the character has 15"):
        ax.MotionLibrary.from_clips(character, {"other": other})
    with pytest.raises(ValueError, match="non-empty mapping"):
        ax.MotionLibrary.from_clips(character, {})
    with pytest.raises(ValueError, match="no humanoid3d clip named 'stumble'"):
        ax.MotionLibrary.embedded(("walk", "stumble"))
    with pytest.raises(ValueError, match="search_s .* must be shorter than window_s"):
        ax.simulate(character, clip, r, search_s=0.7)
    with pytest.raises(ValueError, match="library must be a MotionLibrary"):
        ax.simulate(character, clip, r, library={"walk": clip})


@pytest.mark.parametrize("i", [0, 1])
def test_no_jumps_at_the_hand_overs(struck, i):
    """Around each hand-over (the start frame, the re-entry frame where the blend to the clip
    begins, the last simulated frame: two 30 Hz frames either side) no joint turns more than 0.45
    rad between frames (or 0.02 rad more than the library clip turns where the motion plays it),
    and the root moves less than 8 cm between frames from the start to two frames after the blend
    (8 m/s ball strikes); the simulated body never sinks more than 3 cm into the ground. Between
    the hand-overs a joint may turn up to 0.5 rad in a frame (the returning swing foot lands and
    slaps flat)."""
    character, _, _, out, library = struck
    r = _one(out, i)
    s = int(r.start_frame)
    span = np.flatnonzero(np.asarray(r.simulated))
    lo, hi = s, int(span.max()) + 3
    m = r.motion
    q = np.asarray(m.rotations[lo:hi])
    jump = np.asarray(ax.quaternion.angle_between(jnp.asarray(q[1:]), jnp.asarray(q[:-1]))).max(axis=1)
    frame = lo + 1 + np.arange(jump.size)  # jump[k]: from frame - 1 to frame
    near = np.zeros(jump.size, bool)
    for h in (s, int(r.reentry_frame), int(span.max())):
        near |= np.abs(frame - h) <= 2
    assert near.sum() >= 9
    # the clip's own frame-to-frame turns where the motion plays it (the humanoid3d walk turns its
    # left shoulder 0.50 rad in one frame of its cycle)
    chosen = library.clip(int(r.library_clip))
    e, cf = int(r.reentry_frame), int(r.clip_frame)
    own = np.zeros(jump.size)
    for n, f in enumerate(frame):
        c = cf + f - e
        if f >= e and 1 <= c < chosen.num_frames:
            own[n] = float(jnp.max(ax.quaternion.angle_between(chosen.rotations[c], chosen.rotations[c - 1])))
    assert np.all(jump[near] < np.maximum(0.45, own[near] + 0.02)), (jump[near].max(), frame[near][jump[near].argmax()])
    assert np.all(jump < np.maximum(0.5, own + 0.02)), (jump.max(), frame[jump.argmax()])
    step = np.linalg.norm(np.diff(np.asarray(m.root_positions[lo:hi]), axis=0), axis=1)
    assert step.max() < 0.08
    pts = ax.foot_contact_points(character, ax.Pose(m.root_positions[span], m.rotations[span]))
    assert float(jnp.min(pts[..., 1])) > -0.03


def test_the_body_takes_the_balls_momentum(struck):
    """The impulse the body gave the ball is the ball's change of momentum over the simulation
    (straight throws: no gravity on the ball), to 1e-9 N s; it pushes the ball back the way it
    came; and after the hit the ball's recorded path is a straight line at its final velocity."""
    _, _, threats, out, _ = struck
    for i in (0, 1):
        r, th = _one(out, i), threats[i]
        dp = float(th.mass_kg) * (np.asarray(r.ball_end_mps) - np.asarray(th.velocity_mps))
        np.testing.assert_allclose(np.asarray(r.impulse_ns), dp, atol=1e-9)
        assert float(np.dot(np.asarray(r.impulse_ns), np.asarray(th.velocity_mps))) < 0
        e, ft = int(r.reentry_frame), r.motion.frame_time_s
        b = np.asarray(r.ball_m)
        np.testing.assert_allclose((b[e + 3] - b[e]) / (3 * ft), np.asarray(r.ball_end_mps), atol=0.02)


def test_a_simulated_response_is_drawn_with_its_motion_and_its_ball(struck):
    """``viz.make_scene`` of a SimulatedResponse draws the simulated motion (its joints are the
    numpy FK of it, 1e-9 m) and the simulated ball where it flies (its recorded path, which after
    the hit leaves the threat's line), with the kinematic response's timeline."""
    from anticipax import viz

    character, clip, threats, out, _ = struck
    r = _one(out, 0)
    scene = viz.make_scene(character, r, clip, label="simulated")
    _, pw = reference.fk(character.skeleton, np.asarray(r.motion.root_positions), np.asarray(r.motion.rotations))
    np.testing.assert_allclose(scene.joints, pw, rtol=0, atol=1e-9)
    flying = ~np.isnan(scene.ball[:, 0])
    np.testing.assert_allclose(scene.ball[flying], np.asarray(r.ball_m)[flying], rtol=0, atol=1e-12)
    hit = int(np.ceil(float(r.hit_time_s) / r.motion.frame_time_s)) + 3
    assert flying[hit], "the ball is drawn after the hit"
    line = reference.threat_position(threats[0], np.asarray([hit * r.motion.frame_time_s]))[0]
    assert np.linalg.norm(scene.ball[hit] - line) > 0.05  # bounced off, not through the body
    assert scene.hit and scene.phases == viz.make_scene(character, r.kinematic, clip).phases


def test_a_rig_whose_hips_carry_the_travel_is_struck_where_it_walks():
    """A Bandai Namco walk: a fixed ground-level root, and the hips' position channels carry the
    walk (5 m of it). The model has the skeleton's offsets only, so the simulation takes the clip
    with the placement on the root (``fold_to_root``): the pelvis and every joint below it where
    the clip has them (numpy FK of both, 1e-6 m: the file's position channels below the hips differ
    from its offsets by its rounding, 1.6e-7 m); the model welds the hips to the massless root.
    The simulated body starts where the kinematic response is (every joint below the pelvis, 1e-6
    m), the ball hits it within 0.1 s of the kinematic contact and is sent back the way it came. The
    pelvis moves no more in a frame than the walk does, and 2 cm (the blend moves the pelvis, not
    the root, which sits 0.93 m below it). The library's index holds the pelvis's height (numpy
    FK, 1e-6 m), not the fixed root's."""
    character, clip = ax.load_bvh(shared_path("bandai", "dataset-2_walk_normal_001.bvh"))
    pelvis = character.rig.pelvis
    below = [pelvis, *character.skeleton.descendants(pelvis)]
    folded = ax.fold_to_root(character, clip)
    assert folded.translations is None
    np.testing.assert_allclose(reference.motion_fk(character, folded)[1][:, below],
                               reference.motion_fk(character, clip)[1][:, below], rtol=0, atol=1e-6)
    assert np.ptp(np.asarray(clip.root_positions)) == 0 and np.ptp(np.asarray(folded.root_positions)[:, 2]) > 5.0
    assert ax.dynamics.make_model(character).joint_types[pelvis] == "fixed"
    library = ax.MotionLibrary.from_clips(character, {"walk": clip})  # its index: the pelvis's height, on any rig
    np.testing.assert_allclose(np.asarray(library.heights[0]), reference.motion_fk(character, clip)[1][:, pelvis, 1],
                               rtol=0, atol=1e-6)

    threat = ax.aimed_threat(character, clip, direction="left", target="chest", speed_mps=12.0, radius_m=0.25,
                             mass_kg=1.5, appear_time_s=0.8)
    response = ax.respond(character, clip, threat)
    r = ax.simulate(character, clip, response)
    s = int(r.start_frame)
    frames = np.arange(s + 1)
    np.testing.assert_allclose(reference.motion_fk(character, r.motion, frames)[1][:, below],
                               reference.motion_fk(character, response.motion, frames)[1][:, below], rtol=0, atol=1e-6)
    assert abs(float(r.hit_time_s) - float(response.timeline.contact_s)) < 0.1, (float(r.hit_time_s),
                                                                                float(response.timeline.contact_s))
    assert float(np.dot(np.asarray(r.impulse_ns), np.asarray(threat.velocity_mps))) < 0
    # through the hand-overs and the blend the pelvis moves no more in a frame than the walk does, and 2 cm
    step = lambda m: np.linalg.norm(np.diff(reference.motion_fk(character, m)[1][:, pelvis], axis=0), axis=1)
    assert step(r.motion).max() <= step(clip).max() + 0.02, (step(r.motion).max(), step(clip).max())
