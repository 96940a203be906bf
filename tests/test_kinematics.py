"""Kinematics: gradients against finite differences, batching, dtype, the support polygon against
scipy's convex hull, and the quaternion helpers at their singular points."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import anticipax as ax
from anticipax import quaternion as quat
from reference import support_sdf


def _perturbed_pose(character, motion, frame, rng, scale=0.3):
    p = motion.pose(frame)
    q = np.asarray(p.rotations) + scale * rng.normal(size=p.rotations.shape)
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return ax.Pose(jnp.asarray(p.root_position), jnp.asarray(q))


@pytest.mark.parametrize("which", ["humanoid3d", "cmu"])
def test_fk_and_com_gradients_match_finite_differences(which, default_character, cmu_walk, rng):
    character, motion = default_character if which == "humanoid3d" else cmu_walk
    pose = _perturbed_pose(character, motion, 3, rng)

    # jitted: check_grads differentiates them several times, and op by op that is slow
    f_fk = jax.jit(lambda root, rot: ax.fk(character, ax.Pose(root, rot)))
    f_com = jax.jit(lambda root, rot: ax.com(character, ax.Pose(root, rot)))

    # directional finite differences in float64 (check_grads picks random directions)
    check_grads(f_fk, (pose.root_position, pose.rotations), order=1, modes=("fwd", "rev"), atol=1e-6, rtol=1e-6, eps=1e-6)
    check_grads(f_com, (pose.root_position, pose.rotations), order=2 if which == "humanoid3d" else 1,
                modes=("rev",), atol=1e-5, rtol=1e-5, eps=1e-5)
    # COM moves rigidly with the root: d com / d root = identity
    J = jax.jacfwd(f_com, argnums=0)(pose.root_position, pose.rotations)
    np.testing.assert_allclose(np.asarray(J), np.eye(3), atol=1e-12)


def test_batched_fk_equals_vmap_and_jit(default_character):
    character, motion = default_character
    direct = ax.fk(character, motion)
    mapped = jax.vmap(lambda r, q: ax.fk(character, ax.Pose(r, q)))(motion.root_positions, motion.rotations)
    np.testing.assert_allclose(np.asarray(direct), np.asarray(mapped), atol=1e-12)
    two = ax.Pose(jnp.stack([motion.root_positions] * 2), jnp.stack([motion.rotations] * 2))
    np.testing.assert_allclose(np.asarray(ax.fk(character, two))[1], np.asarray(direct), atol=1e-12)
    np.testing.assert_allclose(np.asarray(ax.com(character, two))[1], np.asarray(ax.com(character, motion)), atol=1e-12)
    ends = ax.end_site_positions(character, two)
    assert ends.shape == (2, motion.num_frames, len(character.skeleton.end_site_parents), 3)


def test_float32_poses_stay_float32(default_character):
    character, motion = default_character
    pose = ax.Pose(jnp.asarray(motion.root_positions, jnp.float32), jnp.asarray(motion.rotations, jnp.float32))
    p = ax.fk(character, pose)
    assert p.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(p), np.asarray(ax.fk(character, motion)), atol=2e-6)


def test_wrong_joint_count_is_a_clear_error(default_character):
    character, motion = default_character
    with pytest.raises(ValueError, match="pose has 14 joints, the skeleton has 15"):
        ax.fk(character, ax.Pose(motion.root_positions[0], motion.rotations[0, :14]))


def test_signed_distance_matches_scipy_hull(rng):
    for _ in range(200):
        n = rng.integers(3, 9)
        pts = rng.normal(size=(8, 2)) * rng.uniform(0.05, 0.5)
        mask = np.zeros(8, bool)
        mask[rng.choice(8, n, replace=False)] = True
        sp = ax.SupportPolygon(jnp.asarray(pts), jnp.asarray(mask))
        for _ in range(5):
            p = rng.normal(size=2) * 0.3
            ours = float(ax.signed_distance_to_support(jnp.asarray(p), sp))
            assert abs(ours - support_sdf(p, pts[mask])) < 1e-12


def test_signed_distance_degenerate_supports():
    pts = jnp.asarray([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [5.0, 5.0]])
    one = ax.SupportPolygon(pts, jnp.asarray([True, False, False, False]))
    assert abs(float(ax.signed_distance_to_support(jnp.asarray([3.0, 4.0]), one)) - 5.0) < 1e-12
    line = ax.SupportPolygon(pts, jnp.asarray([True, True, True, False]))
    assert abs(float(ax.signed_distance_to_support(jnp.asarray([1.0, 2.0]), line)) - 2.0) < 1e-12
    none = ax.SupportPolygon(pts, jnp.zeros(4, bool))
    assert float(ax.signed_distance_to_support(jnp.asarray([1.0, 2.0]), none)) == np.inf


def test_signed_distance_gradient(rng):
    pts = jnp.asarray([[0.0, 0.0], [0.3, 0.0], [0.3, 0.2], [0.0, 0.2]])
    sp = ax.SupportPolygon(pts, jnp.ones(4, bool))
    f = lambda p: ax.signed_distance_to_support(p, sp)
    for p in ([0.1, 0.05], [0.5, 0.1], [0.15, -0.3], [0.6, 0.5]):
        check_grads(f, (jnp.asarray(p),), order=1, modes=("fwd", "rev"), atol=1e-7, eps=1e-6)
    # inside, nearest the bottom edge: moving up increases the margin
    np.testing.assert_allclose(np.asarray(jax.grad(f)(jnp.asarray([0.1, 0.05]))), [0.0, -1.0], atol=1e-12)


def test_support_polygon_of_a_standing_pose_contains_its_com(default_character):
    character, motion = default_character
    sp = ax.support_polygon(character, motion)
    margin = -np.asarray(ax.signed_distance_to_support(ax.com_ground(character, motion), sp))
    assert sp.points.shape == (motion.num_frames, 8, 2)
    assert margin.max() > 0.01  # the walk passes over double support with the COM inside
    soles = np.asarray(ax.foot_contact_points(character, motion))
    # the sole is the foot box's bottom: a planted foot's points sit on the ground within 2 cm
    assert np.min(soles[..., 1]) > -0.03 and np.median(np.min(soles[..., 1], axis=-1)) < 0.03


def test_quaternion_singular_points_have_finite_gradients():
    q = quat.identity((), jnp.float64)
    g = jax.grad(lambda x: jnp.sum(quat.to_rotvec(x) ** 2))(q)
    assert np.all(np.isfinite(np.asarray(g)))
    J = jax.jacfwd(quat.from_rotvec)(jnp.zeros(3))
    np.testing.assert_allclose(np.asarray(J[1:]), 0.5 * np.eye(3), atol=1e-12)
    g = jax.grad(lambda t: jnp.sum(quat.slerp(q, q, t)))(0.3)
    assert np.isfinite(float(g))
    g = jax.grad(lambda x: quat.angle_between(x, q))(q)
    assert np.all(np.isfinite(np.asarray(g)))


def test_the_lowest_sole_point_has_a_finite_gradient_on_every_frame(default_character):
    """The lowest sole point of each foot (``maths.lowest``, as the rules, the support and the
    response take it) on every frame of the walk, one compiled gradient per frame as the suite
    compiles it (LLVM's optimisation off): finite, and equal to the gradient of the sole points
    numpy finds lowest (their mean where two lie within 1e-9 m), to 1e-12. ``jnp.min`` in its
    place gave NaN on 14 of the 39 frames: its gradient divides by the count of points equal to
    the minimum, and the compiled program found none equal in the last bit."""
    from anticipax._src.kinematics import foot_contact_points
    from anticipax._src.maths import highest, lowest

    character, motion = default_character
    weights = jnp.asarray([1.0, 2.0])
    heights = lambda root, rot: foot_contact_points(character, ax.Pose(root, rot))[..., 1]  # (2, P)
    grad = jax.jit(jax.grad(lambda root, rot: jnp.sum(weights * lowest(heights(root, rot), axis=-1)), argnums=(0, 1)))
    point_grad = jax.jit(jax.grad(lambda root, rot, pick: jnp.sum(pick * heights(root, rot)), argnums=(0, 1)))
    for i in range(motion.num_frames):
        root, rot = motion.root_positions[i], motion.rotations[i]
        g_root, g_rot = (np.asarray(g) for g in grad(root, rot))
        assert np.all(np.isfinite(g_rot)), i
        h = np.asarray(heights(root, rot))
        near = h <= h.min(axis=-1, keepdims=True) + 1e-9
        pick = np.asarray(weights)[:, None] * near / near.sum(-1, keepdims=True)
        want_root, want_rot = (np.asarray(g) for g in point_grad(root, rot, jnp.asarray(pick)))
        np.testing.assert_allclose(g_root, [0.0, 3.0, 0.0], atol=1e-12)
        np.testing.assert_allclose(g_rot, want_rot, atol=1e-12, err_msg=f"frame {i}")
    # ties share the gradient; values are jnp.min's and jnp.max's exactly
    x = jnp.asarray([[1.0, 1.0, 2.0], [3.0, -1.0, 3.0]])
    np.testing.assert_array_equal(np.asarray(jax.grad(lambda v: jnp.sum(lowest(v, axis=-1)))(x)),
                                  [[0.5, 0.5, 0.0], [0.0, 1.0, 0.0]])
    np.testing.assert_array_equal(np.asarray(jax.grad(lambda v: jnp.sum(highest(v, axis=-1)))(x)),
                                  [[0.0, 0.0, 1.0], [0.5, 0.0, 0.5]])
    np.testing.assert_array_equal(np.asarray(lowest(x, axis=0)), np.asarray(x).min(0))
    np.testing.assert_array_equal(np.asarray(highest(x)), np.asarray(x).max())
    # an infinite element (an edge that is not one) takes no gradient, and all infinite gives zero
    np.testing.assert_array_equal(np.asarray(jax.grad(lowest)(jnp.asarray([jnp.inf, 2.0]))), [0.0, 1.0])
    np.testing.assert_array_equal(np.asarray(jax.grad(lowest)(jnp.asarray([jnp.inf, jnp.inf]))), [0.0, 0.0])


def test_rotvec_and_slerp_against_scipy(rng):
    from scipy.spatial.transform import Rotation, Slerp

    q = rng.normal(size=(100, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    rv = np.asarray(quat.to_rotvec(jnp.asarray(q)))
    np.testing.assert_allclose(rv, Rotation.from_quat(q, scalar_first=True).as_rotvec(), atol=1e-10)
    back = np.asarray(quat.from_rotvec(jnp.asarray(rv)))
    np.testing.assert_allclose(np.abs(np.sum(back * q, -1)), 1.0, atol=1e-12)
    a, b = q[:50], q[50:]
    for t in (0.0, 0.25, 0.7, 1.0):
        ours = np.asarray(quat.slerp(jnp.asarray(a), jnp.asarray(b), t))
        for i in range(50):
            s = Slerp([0, 1], Rotation.from_quat(np.stack([a[i], b[i]]), scalar_first=True))(t).as_quat(scalar_first=True)
            assert abs(abs(ours[i] @ s) - 1) < 1e-12
    v = rng.normal(size=(100, 3))
    np.testing.assert_allclose(np.asarray(quat.rotate(jnp.asarray(q), jnp.asarray(v))),
                               Rotation.from_quat(q, scalar_first=True).apply(v), atol=1e-12)


def test_rotvec_near_stays_on_the_reference_branch(rng):
    """Across a half turn the shortest rotation vector flips to the far side; ``to_rotvec_near``
    keeps the representative nearest the reference, and it is still the same rotation."""
    axis = rng.normal(size=(64, 3))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    ref = axis * np.deg2rad(170.0)
    angle = np.deg2rad(rng.uniform(150.0, 210.0, 64))  # past 180 the shortest form flips
    q = quat.from_rotvec(jnp.asarray(axis * angle[:, None]))
    near = np.asarray(quat.to_rotvec_near(q, jnp.asarray(ref)))
    np.testing.assert_allclose(near, axis * angle[:, None], atol=1e-9)
    np.testing.assert_allclose(np.abs(np.sum(np.asarray(quat.from_rotvec(jnp.asarray(near))) * np.asarray(q), -1)), 1.0, atol=1e-12)
    short = np.asarray(quat.to_rotvec(q))
    assert np.all(np.linalg.norm(short, axis=-1) <= np.pi + 1e-9)
