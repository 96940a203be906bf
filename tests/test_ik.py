"""Two-bone IK's soft reach (ik.soft_reach), against the law of cosines in numpy: a limb whose
target moves out of reach straightens gradually, and reaches exactly what lies inside its soft
reach."""

import jax
import jax.numpy as jnp
import numpy as np

from anticipax._src.ik import two_bone_ik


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
