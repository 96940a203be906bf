"""anticipax.testing: the assertion helpers pass on a good response and fail, naming the frame, the
joint or foot and the amount, on planted faults (a sliding foot, a joint past its limit, a jump
between frames, a body off its feet, a NaN gradient); the pytest plugin's fixtures."""

import re

import jax.numpy as jnp
import numpy as np
import pytest

import anticipax as ax
from anticipax import quaternion as quat
from anticipax.testing import (assert_balanced, assert_feet_planted, assert_finite_gradients, assert_smooth,
                               assert_within_limits)


@pytest.fixture(scope="module")
def good(demo_run):
    """The demo's second response (a large slow object at the chest): balanced, planted,
    within limits and smooth by these checks."""
    root, r = demo_run
    assert r.returncode == 0, r.stderr
    return ax.load_response(root / "demo" / "response_1.npz", with_context=True)


def _with(motion, root=None, rotations=None):
    return ax.Motion(motion.root_positions if root is None else jnp.asarray(root),
                     motion.rotations if rotations is None else jnp.asarray(rotations), motion.frame_time_s,
                     motion.translations, motion.euler_reference_deg)


def test_the_plugin_fixtures_are_the_default(anticipax_default, anticipax_character, anticipax_clip):
    c, m = ax.load_default()
    assert anticipax_character.joint_names == c.joint_names and anticipax_default[0] is anticipax_character
    np.testing.assert_array_equal(np.asarray(anticipax_clip.rotations), np.asarray(m.rotations))


def test_a_good_response_passes(good):
    r, character, clip = good
    assert_balanced(character, r)
    assert_feet_planted(character, r)
    assert_within_limits(character, r, reference=clip)
    assert_smooth(character, r, max_speed_rps=30.0)


def test_a_sliding_foot_is_named_with_its_frames(anticipax_character, anticipax_clip):
    c, m = anticipax_character, anticipax_clip
    assert_feet_planted(c, m, height_m=0.01)  # the clip's own planted foot stays put
    root = np.array(m.root_positions)
    k = np.arange(m.num_frames)
    root[:, 0] += 0.03 * np.clip(k - 20, 0, 4)  # frames 20-24, the left foot flat on the ground
    with pytest.raises(AssertionError, match=r"the left foot slides 3\.0\d cm between frames 20 and 21 \(0\.667 s\)"
                                             r".*allowed 1\.00 cm\); 4 such steps"):
        assert_feet_planted(c, _with(m, root=root), height_m=0.01)


def test_a_joint_past_its_limit_is_named(anticipax_character, anticipax_clip):
    c, m = anticipax_character, anticipax_clip
    assert_within_limits(c, m)
    knee = c.rig.shins[0]
    axis = np.asarray(c.skeleton.hinge_axes)[knee]
    lo, hi = np.asarray(c.limits.lo)[knee] @ axis, np.asarray(c.limits.hi)[knee] @ axis
    rot = np.array(m.rotations)
    rot[10, knee] = np.asarray(quat.from_axis_angle(jnp.asarray(axis), jnp.asarray(hi + 0.5)))  # 0.5 rad past
    with pytest.raises(AssertionError) as e:
        assert_within_limits(c, _with(m, rotations=rot))
    msg = str(e.value)
    assert f"joint {c.joint_names[knee]!r} ({knee}) is 0.500 rad (28.6 deg) past its limits at frame 10" in msg, (msg, lo)
    assert msg.endswith("1 frame past a limit")
    # a reference that has the pose widens the limits to it
    assert_within_limits(c, _with(m, rotations=rot), reference=rot)


def test_a_jump_between_frames_is_named(anticipax_character, anticipax_clip):
    c, m = anticipax_character, anticipax_clip
    assert_smooth(c, m, max_speed_rps=30.0)
    elbow = c.rig.forearms[1]
    rot = np.array(m.rotations)
    turn = np.asarray(quat.from_axis_angle(jnp.asarray([0.0, 0.0, 1.0]), jnp.asarray(1.2)))
    rot[20:, elbow] = np.asarray(quat.multiply(jnp.asarray(turn), jnp.asarray(rot[20:, elbow])))
    # 1.2 rad on top of the clip's own step: about 1.19 rad in one frame, 36 rad/s
    want = re.escape(f"joint {c.joint_names[elbow]!r} ({elbow}) turns ") + r"1\.1[89]\d rad between frames 19 and 20 " \
        + re.escape("(0.633 s): ") + r"3[56]\.\d rad/s, allowed 30\.0 rad/s"
    with pytest.raises(AssertionError, match=want):
        assert_smooth(c, _with(m, rotations=rot), max_speed_rps=30.0)


def test_an_unbalanced_body_is_named_with_its_frames(good, anticipax_character, anticipax_clip):
    """A walk is balanced dynamically, not statically: in single support its COM lies outside
    the stance foot (by up to 24.5 cm on the humanoid3d walk). A response lifted off the ground
    has no support at all."""
    c, m = anticipax_character, anticipax_clip
    with pytest.raises(AssertionError, match=re.escape("24 of 39 frames below a margin of 0.0 cm; worst frame 18 "
                                                       "(0.600 s): the projected COM is 24.5 cm outside")):
        assert_balanced(c, m)
    r, character, _ = good
    held = int(r.window_start) + np.flatnonzero(np.asarray(r.planted))
    root = np.array(r.motion.root_positions)
    root[held, 1] += 0.3
    with pytest.raises(AssertionError, match=f"{held.size} of {held.size} frames .* no foot is on the ground"):
        assert_balanced(character, _with(r.motion, root=root), frames=held)
    with pytest.raises(AssertionError, match="frames below a margin of 50.0 cm"):  # a margin no stance has
        assert_balanced(character, r, min_margin_m=0.5)


def test_a_nan_gradient_is_named_by_its_leaf(anticipax_character, anticipax_clip):
    c, m = anticipax_character, anticipax_clip
    pose = m.pose(0)
    assert_finite_gradients(lambda p: jnp.sum(ax.com(c, p)), pose)
    # |x - x| has no derivative at 0: jax gives NaN
    with pytest.raises(AssertionError, match=re.escape("args[0].root_position: 3 of 3 not finite")):
        assert_finite_gradients(lambda p: jnp.linalg.norm(p.root_position - p.root_position), pose)
    with pytest.raises(ValueError, match="must return a scalar"):
        assert_finite_gradients(lambda p: p.root_position, pose)
    with pytest.raises(TypeError, match="expected an anticipax Motion or Response"):
        assert_smooth(c, "walk.bvh")
