"""Small numerical helpers shared by the stages, in one home: finite under autodiff at their
singular points, and written so that XLA fuses them (slices, not gathers, for static rows)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

__all__ = ["safe_normalize", "take_rows", "put_rows", "smoothstep", "minimum_jerk", "deg", "dist_to_line",
           "point_segment", "softmin", "lowest", "highest"]


def safe_normalize(v, eps=1e-9):
    """Unit vector (zero where ``v`` is zero), with finite gradients."""
    sq = jnp.sum(v * v, axis=-1, keepdims=True)
    ok = sq > eps * eps
    return jnp.where(ok, v / jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0)


def smooth_norm(v, eps=1e-6):
    """``|v|`` over the last axis, as ``sqrt(|v|^2 + eps^2)``: differentiable where ``v`` is zero
    (a still foot, a padded frame), where the plain norm's gradient is NaN."""
    return jnp.sqrt(jnp.sum(v * v, axis=-1) + eps * eps)


def take_rows(x, index):
    """``x[..., index, :]`` for a static tuple of row indices, as stacked slices (XLA fuses those;
    a gather with a constant index array it does not, and on the CPU it is slow)."""
    return jnp.stack([x[..., int(i), :] for i in index], axis=-2)


def put_rows(x, index, values):
    """``x`` with rows ``index`` (static, distinct) set to ``values (..., len(index), k)``, as
    in-place updates of single rows."""
    for k, i in enumerate(index):
        x = x.at[..., int(i), :].set(values[..., k, :])
    return x


def minimum_jerk(u):
    """``10u^3 - 15u^4 + 6u^5`` on ``[0, 1]`` (clipped): the minimum-jerk profile from 0 to 1."""
    u = jnp.clip(u, 0.0, 1.0)
    return u * u * u * (10.0 + u * (-15.0 + 6.0 * u))


def smoothstep(x):
    """``3x^2 - 2x^3`` on ``[0, 1]`` (clipped): a smooth step from 0 to 1."""
    x = jnp.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def deg(x):
    """Degrees to radians."""
    return x * (jnp.pi / 180.0)


def dist_to_line(x, point, direction):
    """Distance of points ``x (..., 3)`` from the line through ``point`` along unit ``direction``."""
    rel = x - jnp.broadcast_to(point, x.shape)
    direction = jnp.broadcast_to(direction, x.shape)
    perp = rel - direction * jnp.sum(rel * direction, -1, keepdims=True)
    return jnp.sqrt(jnp.sum(perp * perp, -1) + 1e-18)


def point_segment(p, a, b):
    """Closest point on segments ``a-b`` to points ``p`` and its distance (finite gradients)."""
    ab = b - a
    len2 = jnp.sum(ab * ab, -1)
    t = jnp.clip(jnp.sum((p - a) * ab, -1) / jnp.where(len2 > 0, len2, 1.0), 0.0, 1.0)
    c = a + t[..., None] * ab
    d = p - c
    d2 = jnp.sum(d * d, -1)
    ok = d2 > 1e-18
    return c, jnp.where(ok, jnp.sqrt(jnp.where(ok, d2, 1.0)), 0.0)


def segment_segment(p0, p1, q0, q1):
    """Closest points of segments ``p0-p1`` and ``q0-q1`` (broadcast over leading axes):
    ``(s, t, distance)``, the closest points being ``p0 + s (p1 - p0)`` and ``q0 + t (q1 - q0)``
    with ``s, t`` in ``[0, 1]``. Exact for every configuration: parallel segments and segments of
    zero length (points) included."""
    d1, d2, r = p1 - p0, q1 - q0, p0 - q0
    a, e = jnp.sum(d1 * d1, -1), jnp.sum(d2 * d2, -1)
    b, c, f = jnp.sum(d1 * d2, -1), jnp.sum(d1 * r, -1), jnp.sum(d2 * r, -1)
    tiny = 1e-12 * (1.0 + a + e)
    safe = lambda x: jnp.where(x > tiny, x, 1.0)
    denom = a * e - b * b
    # s on the infinite lines (0 where they are parallel), then t for it, then s again for t clamped
    s = jnp.where(denom > tiny * (a + e), jnp.clip((b * f - c * e) / safe(denom), 0.0, 1.0), 0.0)
    t = jnp.where(e > tiny, (b * s + f) / safe(e), 0.0)
    s = jnp.where(t < 0.0, jnp.clip(-c / safe(a), 0.0, 1.0), jnp.where(t > 1.0, jnp.clip((b - c) / safe(a), 0.0, 1.0), s))
    s = jnp.where(e > tiny, s, jnp.clip(-c / safe(a), 0.0, 1.0))  # q a point: the nearest point of p to it
    s = jnp.where(a > tiny, s, 0.0)  # p a point
    # t for the final s (exact when q is a point or s moved)
    t = jnp.where(e > tiny, jnp.clip((b * s + f) / safe(e), 0.0, 1.0), 0.0)
    d = (p0 + s[..., None] * d1) - (q0 + t[..., None] * d2)
    d2sum = jnp.sum(d * d, -1)
    ok = d2sum > 1e-18
    return s, t, jnp.where(ok, jnp.sqrt(jnp.where(ok, d2sum, 1.0)), 0.0)


def softmin(values, tau):
    """Soft minimum of a list of arrays, within ``tau`` of the true one (``-tau logsumexp(-v/tau)``)."""
    v = jnp.stack(values)
    return -tau * jax.nn.logsumexp(-v / tau, axis=0)


def lowest(x, axis=None, keepdims=False):
    """``jnp.min(x, axis)``, with a derivative that stays finite under any compilation: shared
    equally among the elements within ``1e-9 (1 + |min|)`` of the minimum (ties of two soles level
    get half each), none to infinite ones. ``jnp.min`` divides its derivative by the count of the
    elements *equal* to the minimum, and a compiled program that computes the elements in one
    fused loop and the minimum in another may find none equal in the last bit (0 / 0: the
    response's gradient came out NaN at XLA's optimisation level 0). A custom JVP, so a program
    that only evaluates is ``jnp.min`` itself."""
    return _lowest(jnp.asarray(x), axis if not isinstance(axis, list) else tuple(axis), bool(keepdims))


@functools.partial(jax.custom_jvp, nondiff_argnums=(1, 2))
def _lowest(x, axis, keepdims):
    return jnp.min(x, axis=axis, keepdims=keepdims)


@_lowest.defjvp
def _lowest_jvp(axis, keepdims, primals, tangents):
    (x,), (t,) = primals, tangents
    m = jnp.min(x, axis=axis, keepdims=True)
    near = (x <= m + 1e-9 * (1.0 + jnp.abs(m))) & jnp.isfinite(x)
    count = jnp.maximum(jnp.sum(near, axis=axis, keepdims=True), 1).astype(x.dtype)
    dt = jnp.sum(jnp.where(near, t, jnp.zeros_like(t)), axis=axis, keepdims=True) / count
    squeeze = (lambda v: v) if keepdims else (lambda v: jnp.squeeze(v, axis=axis))
    return squeeze(m), squeeze(dt)


def highest(x, axis=None, keepdims=False):
    """``jnp.max(x, axis)`` with :func:`lowest`'s finite gradient."""
    return -lowest(-jnp.asarray(x), axis=axis, keepdims=keepdims)
