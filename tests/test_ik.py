"""Two-bone IK's soft reach (ik.soft_reach), against the law of cosines in numpy: a limb whose
target moves out of reach straightens gradually, and reaches exactly what lies inside its soft
reach; and bend planes carried over frames (ik.continued_bend_planes) keep a limb's side where its
input passes through straight."""

import jax
import jax.numpy as jnp
import numpy as np

from anticipax import quaternion as quat
from anticipax._src.ik import continued_bend_planes, two_bone_ik


def _limb():
    """Shoulder at the origin, a 30 cm upper bone and a 26 cm lower one bent 90 degrees."""
    root = np.zeros(3)
    mid = np.array([0.0, -0.30, 0.0])
    end = mid + np.array([0.26, 0.0, 0.0])
    return root, mid, end


def _numpy_reach(d, a, b, soft, margin=1e-4):
    """The distance the limb spans for a target ``d`` away: ``d`` up to ``hi - soft (a + b)``,
    then ``hi - band exp(-(d - start) / band)`` (``hi = a + b - margin``), written out here."""
    hi, band = a + b - margin, soft * (a + b)
    start = hi - band
    return np.where(d <= start, d, hi - band * np.exp(-(d - start) / band)) if soft > 0 else np.minimum(d, hi)


def test_a_limb_reaching_out_straightens_gradually_and_reaches_within_its_soft_reach():
    """Targets along a ray from the shoulder, 0.1 mm apart, from 30 to 70 cm (the limb is 56 cm
    long). With ``soft=0.05`` the hand lands on the ray at the distance the numpy formula gives
    (1e-9 m), so on the target itself (1e-9 m) inside ``(1 - 0.05)`` of the reach, and within
    ``0.37 soft`` of the length of a target at full reach; the distance spanned has a continuous
    slope (no step between neighbouring targets larger than the targets' own); the bend angle
    (law of cosines in numpy) changes by at most 12 rad per metre of target motion. Without it
    (``soft=0``, the old hard clamp, reproduced exactly) the same targets snap the limb straight
    at over 90 rad/m."""
    root, mid, end = _limb()
    a, b = 0.30, 0.26
    L = a + b
    d = np.arange(0.30, 0.70, 1e-4)
    ray = np.array([0.6, -0.7, 0.38])
    ray /= np.linalg.norm(ray)
    targets = d[:, None] * ray[None]
    pole = np.array([0.0, 0.0, -1.0])

    def solve(soft):
        n = d.shape[0]
        tile = lambda x: jnp.broadcast_to(jnp.asarray(x), (n, 3))
        res = jax.vmap(lambda r, m, e, t, p: two_bone_ik(r, m, e, t, p, soft=jnp.asarray(soft)))(
            tile(root), tile(mid), tile(end), jnp.asarray(targets), tile(pole))
        return np.asarray(res.end_world)

    for soft, max_rate in ((0.05, 12.0), (0.0, None)):
        hand = solve(soft)
        span = np.linalg.norm(hand, axis=-1)
        np.testing.assert_allclose(span, _numpy_reach(d, a, b, soft), atol=1e-9)
        np.testing.assert_allclose(hand / span[:, None], np.broadcast_to(ray, hand.shape), atol=1e-9)
        bend = np.pi - np.arccos(np.clip((a * a + b * b - span ** 2) / (2 * a * b), -1, 1))
        rate = np.abs(np.diff(bend)) / 1e-4
        if max_rate is None:
            assert rate.max() > 90.0, rate.max()  # the hard clamp: the elbow snaps straight
            continue
        assert np.all(np.diff(span) <= 1e-4 + 1e-12) and np.all(np.diff(span) >= 0)
        assert np.abs(np.diff(np.diff(span))).max() < 1e-5  # a continuous slope: no kink at the band
        inside = d <= (1.0 - soft) * L - 1e-4
        assert np.linalg.norm(hand[inside] - targets[inside], axis=-1).max() < 1e-9
        at_reach = np.argmin(np.abs(d - L))
        assert 0.0 < d[at_reach] - span[at_reach] <= 0.37 * soft * L + 1e-4
        assert rate.max() <= max_rate, rate.max()


def test_a_bend_plane_carried_over_frames_keeps_its_side_through_straight():
    """An input arm that straightens and bends on through straight (its lower bone turning from
    +0.6 to -0.6 rad about a fixed axis, 61 frames) turns its own plane ``cross(upper, lower)``
    over at straight; ``continued_bend_planes`` keeps the first frame's side (every plane within
    1e-9 of it: the motion is in one plane) and is its own where the limb is free; handed back
    (the drive going to zero) it turns to the limb's own side gradually. Solving the
    same held target (the elbow bent 90 degrees) on each frame's input, the elbow stays where it
    is with the carried plane (it moves less than 1e-9 m), and swings to the other side with the
    limb's own (the one-frame elbow pop of a Bandai block in its hold)."""
    T = 61
    axis = np.array([0.0, 0.0, 1.0])
    upper = np.broadcast_to([0.0, -0.30, 0.0], (T, 3))
    ang = np.linspace(0.6, -0.6, T)
    lower = 0.26 * np.stack([np.sin(ang), -np.cos(ang), np.zeros(T)], -1)  # about +z from straight down
    own = np.cross(upper, lower)
    own /= np.maximum(np.linalg.norm(own, axis=-1, keepdims=True), 1e-300)
    assert own[0] @ own[-1] < -0.99  # the own plane turns over
    fallback = np.broadcast_to([1.0, 0.0, 0.0], (T, 1, 3))
    carried = np.asarray(continued_bend_planes(jnp.asarray(upper[:, None]), jnp.asarray(lower[:, None]),
                                               jnp.asarray(fallback), jnp.ones((T, 1))))[:, 0]
    np.testing.assert_allclose(carried, np.broadcast_to(own[0], (T, 3)), atol=1e-9)
    free = np.asarray(continued_bend_planes(jnp.asarray(upper[:, None]), jnp.asarray(lower[:, None]),
                                            jnp.asarray(fallback), jnp.zeros((T, 1))))[:, 0]
    bent = np.abs(ang) > 0.2
    np.testing.assert_allclose(free[bent], own[bent], atol=1e-9)
    # handed back: driven wholly for the first 31 frames, then the drive going to zero over the
    # rest; the plane turns from the carried side to the arm's own, half a turn over 30 frames
    # (0.105 rad a frame, and the own plane's own turn near straight: at most 0.15), never in one
    # frame (1.8 rad where the gap's sign near half a turn was left to noise), its own at the end
    drive = np.concatenate([np.ones(31), np.linspace(1.0, 0.0, 30)])[:, None]
    back = np.asarray(continued_bend_planes(jnp.asarray(upper[:, None]), jnp.asarray(lower[:, None]),
                                            jnp.asarray(fallback), jnp.asarray(drive)))[:, 0]
    np.testing.assert_allclose(back[:31], carried[:31], atol=1e-9)
    np.testing.assert_allclose(back[-1], own[-1], atol=1e-9)
    step = np.arccos(np.clip(np.sum(back[1:] * back[:-1], -1), -1, 1))
    assert step.max() <= 0.15, step.max()
    # a held target, the elbow bent 90 degrees: solved on every frame's input
    root = np.zeros(3)
    target = np.array([0.0, -0.30, 0.0]) + np.array([0.26, 0.0, 0.0])  # forearm out along +x
    solve = jax.vmap(lambda m, e, pl: two_bone_ik(jnp.asarray(root), m, e, jnp.asarray(target),
                                                 jnp.asarray([1.0, 0.0, 0.0]), swivel=False, plane=pl))
    mid = jnp.asarray(upper)
    end = jnp.asarray(upper + lower)
    elbow = lambda r: root[None] + np.asarray(quat.rotate(r.delta_root, mid))  # root + turned upper bone
    with_plane = elbow(solve(mid, end, jnp.asarray(carried)))
    with_own = elbow(solve(mid, end, jnp.zeros((T, 3))))
    assert np.abs(with_plane - with_plane[0]).max() < 1e-9
    assert np.linalg.norm(with_own - with_own[0], axis=-1).max() > 0.1  # the own plane swings the elbow across
