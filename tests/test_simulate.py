"""``ax.simulate(character, clip, ax.respond(...))``: the kinematic response handed to the integrator at contact and back
to the clip (float64, the embedded walk): continuity at both hand-overs, the clip after them, the
ball's momentum, a miss left alone, batches."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import anticipax as ax


@pytest.fixture(scope="module")
def struck(default_character):
    character, clip = default_character
    clip = ax.cycle(clip, 3.0)
    threats = [ax.aimed_threat(character, clip, direction="front", target="chest", speed_mps=8.0, mass_kg=1.0),
               ax.aimed_threat(character, clip, direction="left", target="head", speed_mps=10.0, mass_kg=0.3),
               ax.aimed_threat(character, clip, direction="front", target=3.0, speed_mps=8.0)]  # passes overhead
    batch = jax.tree.map(lambda *x: jnp.stack(x), *threats)
    run = jax.jit(jax.vmap(lambda th: ax.simulate(character, clip, ax.respond(character, clip, th))))
    out = run(batch)
    return character, clip, threats, out


def _one(out, i):
    return jax.tree.map(lambda x: x[i], out)


def test_hits_are_simulated_and_a_miss_is_left_alone(struck):
    _, _, _, out = struck
    hit = np.isfinite(np.asarray(out.hit_time_s))
    assert hit.tolist() == [True, True, False]
    miss = _one(out, 2)
    np.testing.assert_array_equal(np.asarray(miss.motion.rotations), np.asarray(miss.kinematic.motion.rotations))
    np.testing.assert_array_equal(np.asarray(miss.motion.root_positions), np.asarray(miss.kinematic.motion.root_positions))
    assert not bool(np.any(np.asarray(miss.simulated)))


@pytest.mark.parametrize("i", [0, 1])
def test_the_motion_is_the_clip_before_and_after_the_simulation(struck, i):
    """Before the start frame the motion is the kinematic response exactly; after the blend every
    joint below the root is the clip's re-entry frame onwards, and the root is the clip's turned and
    moved rigidly (its height and frame-to-frame steps kept)."""
    _, clip, _, out = struck
    r = _one(out, i)
    s, e, cf = int(r.start_frame), int(r.reentry_frame), int(r.clip_frame)
    m, kin = r.motion, r.kinematic.motion
    np.testing.assert_array_equal(np.asarray(m.rotations[:s]), np.asarray(kin.rotations[:s]))
    nb = int(np.ceil(0.4 / m.frame_time_s))
    after = np.arange(e + nb, min(m.num_frames, e + nb + clip.num_frames - cf))
    c_idx = cf + after - e
    assert len(after) > 10
    np.testing.assert_allclose(np.asarray(m.rotations[after, 1:]), np.asarray(clip.rotations[c_idx, 1:]), atol=1e-12)
    root, croot = np.asarray(m.root_positions[after]), np.asarray(clip.root_positions[c_idx])
    np.testing.assert_allclose(root[:, 1], croot[:, 1], atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(np.diff(root[:, [0, 2]], axis=0), axis=1),
                               np.linalg.norm(np.diff(croot[:, [0, 2]], axis=0), axis=1), atol=1e-9)


@pytest.mark.parametrize("i", [0, 1])
def test_no_jumps_at_the_hand_overs(struck, i):
    """Around each hand-over (the start frame, the re-entry frame where the blend to the clip
    begins, the last simulated frame: two 30 Hz frames either side) no joint turns more than 0.45
    rad between frames, and the root moves less than 8 cm between frames from the start to two
    frames after the blend (8 m/s ball strikes); the simulated body never sinks more than 3 cm into
    the ground. In the free simulation between hand-overs a joint may turn up to 0.5 rad in a
    frame: the body sags after the impact (issue 22: no balance control yet), so the returning
    swing foot lands early and slaps flat (the left ankle, 0.47 rad, of the head strike)."""
    character, _, _, out = struck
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
    assert jump[near].max() < 0.45, (jump[near].max(), frame[near][jump[near].argmax()])
    assert jump.max() < 0.5, (jump.max(), frame[jump.argmax()])
    step = np.linalg.norm(np.diff(np.asarray(m.root_positions[lo:hi]), axis=0), axis=1)
    assert step.max() < 0.08
    pts = ax.foot_contact_points(character, ax.Pose(m.root_positions[span], m.rotations[span]))
    assert float(jnp.min(pts[..., 1])) > -0.03


def test_the_body_takes_the_balls_momentum(struck):
    """The impulse the body gave the ball is the ball's change of momentum over the simulation
    (straight throws: no gravity on the ball), to 1e-9 N s; it pushes the ball back the way it
    came; and after the hit the ball's recorded path is a straight line at its final velocity."""
    _, _, threats, out = struck
    for i in (0, 1):
        r, th = _one(out, i), threats[i]
        dp = float(th.mass_kg) * (np.asarray(r.ball_end_mps) - np.asarray(th.velocity_mps))
        np.testing.assert_allclose(np.asarray(r.impulse_ns), dp, atol=1e-9)
        assert float(np.dot(np.asarray(r.impulse_ns), np.asarray(th.velocity_mps))) < 0
        e, ft = int(r.reentry_frame), r.motion.frame_time_s
        b = np.asarray(r.ball_m)
        np.testing.assert_allclose((b[e + 3] - b[e]) / (3 * ft), np.asarray(r.ball_end_mps), atol=0.02)
