"""Rotations as unit quaternions, the one rotation type inside anticipax.

Glossary of notations (every module uses these and nothing else):

* ``q_wxyz``: unit quaternion ``(w, x, y, z)``, scalar first, shape ``(..., 4)``. ``q`` and ``-q``
  are the same rotation; functions return whichever sign falls out unless they say otherwise.
* ``rotvec``: rotation vector (axis times angle in radians), shape ``(..., 3)``; the log map of a
  quaternion, used for joint limits and small offsets.
* ``euler_deg`` with an ``order`` string such as ``"ZYX"``: *intrinsic* Tait-Bryan angles in
  degrees as written in BVH files: ``R = R_Z(a) @ R_Y(b) @ R_X(c)`` for ``"ZYX"`` with ``a, b, c`` in
  the order the channels are listed. Only the edge (``anticipax.io``) uses Euler angles; they are
  numpy, float64, and never traced.
* ``R``: 3x3 rotation matrix acting on column vectors.

All jnp functions broadcast over leading axes, are pure, and stay finite under ``jax.grad`` at their
singular points (zero rotation, antipodal slerp) through the double-``where`` trick.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

__all__ = [
    "identity",
    "multiply",
    "conjugate",
    "rotate",
    "normalize",
    "from_axis_angle",
    "from_rotvec",
    "to_rotvec",
    "to_rotvec_near",
    "other_rotvec",
    "to_matrix",
    "slerp",
    "angle_between",
    "euler_to_quat_np",
    "quat_to_euler_np",
    "quat_to_matrix_np",
    "slerp_np",
    "multiply_np",
    "safe_norm",
]


def _eps(x):
    return jnp.finfo(jnp.result_type(x)).eps


def identity(shape=(), dtype=jnp.float32):
    """Identity rotations of the given batch shape, ``(*shape, 4)``.

    Arguments:
        shape: the batch shape.
        dtype: the float type.

    Returns:
        Quaternions ``(*shape, 4)`` (1, 0, 0, 0).
    """
    q = jnp.zeros((*shape, 4), dtype)
    return q.at[..., 0].set(1)


def _hamilton(a, b, stack):
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def multiply(a, b):
    """Hamilton product ``a * b`` (apply ``b`` first, then ``a``), ``(..., 4)``.

    Arguments:
        a: quaternions ``(..., 4)``, wxyz.
        b: quaternions ``(..., 4)``; broadcasts against ``a``.

    Returns:
        The products ``(..., 4)``.
    """
    return _hamilton(a, b, jnp.stack)


def conjugate(q):
    """Inverse of a unit quaternion.

    Arguments:
        q: quaternions ``(..., 4)``.

    Returns:
        The conjugates ``(..., 4)``.
    """
    return jnp.concatenate([q[..., :1], -q[..., 1:]], axis=-1)


def rotate(q, v):
    """Rotate vectors ``v (..., 3)`` by unit quaternions ``q (..., 4)``.

    Arguments:
        q: unit quaternions ``(..., 4)``.
        v: vectors ``(..., 3)``.

    Returns:
        The rotated vectors ``(..., 3)``.
    """
    w = q[..., :1]
    u = q[..., 1:]
    t = 2.0 * jnp.cross(u, v)
    return v + w * t + jnp.cross(u, t)


def safe_norm(x, axis=-1, keepdims=False):
    """Euclidean norm whose gradient is 0 (not NaN) at the zero vector."""
    sq = jnp.sum(x * x, axis=axis, keepdims=keepdims)
    ok = sq > _eps(x) ** 2
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0)


def normalize(q):
    """Project onto unit norm (identity where ``q`` is zero).

    Arguments:
        q: quaternions ``(..., 4)``.

    Returns:
        Unit quaternions ``(..., 4)``.
    """
    n = safe_norm(q, keepdims=True)
    ok = n > 0
    return jnp.where(ok, q / jnp.where(ok, n, 1.0), identity(q.shape[:-1], q.dtype))


def from_axis_angle(axis, angle_rad):
    """Rotation of ``angle_rad (...)`` about unit ``axis (..., 3)``.

    Arguments:
        axis: unit axes ``(..., 3)``.
        angle_rad: angles ``(...)``, radians.

    Returns:
        Unit quaternions ``(..., 4)``.
    """
    half = 0.5 * angle_rad
    return jnp.concatenate([jnp.cos(half)[..., None], jnp.sin(half)[..., None] * axis], axis=-1)


def from_rotvec(rotvec):
    """Exponential map: rotation vector ``(..., 3)`` (radians) to quaternion ``(..., 4)``.

    Arguments:
        rotvec: rotation vectors ``(..., 3)``, radians.

    Returns:
        Unit quaternions ``(..., 4)``.
    """
    sq = jnp.sum(rotvec * rotvec, axis=-1)
    small = sq < 1e-8
    sq_safe = jnp.where(small, 1.0, sq)
    theta = jnp.sqrt(sq_safe)
    # sin(theta/2)/theta, with its Taylor series near zero so gradients stay finite.
    k = jnp.where(small, 0.5 - sq / 48.0, jnp.sin(0.5 * theta) / theta)
    w = jnp.where(small, 1.0 - sq / 8.0, jnp.cos(0.5 * theta))
    return jnp.concatenate([w[..., None], k[..., None] * rotvec], axis=-1)


def to_rotvec(q):
    """Log map: quaternion to rotation vector with angle in ``[0, pi]`` (shortest form).

    Arguments:
        q: unit quaternions ``(..., 4)``.

    Returns:
        Rotation vectors ``(..., 3)``, radians, angle in ``[0, pi]``.
    """
    q = jnp.where(q[..., :1] < 0, -q, q)
    w = q[..., 0]
    v = q[..., 1:]
    s = safe_norm(v)
    small = s < 1e-6
    s_safe = jnp.where(small, 1.0, s)
    angle = 2.0 * jnp.arctan2(s_safe, w)
    k = jnp.where(small, 2.0 / jnp.where(small, w, 1.0) * (1.0 - s * s / (3.0 * w * w + 1e-30)), angle / s_safe)
    return k[..., None] * v


def to_rotvec_near(q, reference):
    """Rotation vector of ``q`` on the branch nearest ``reference (..., 3)``: ``v`` or the same
    rotation one turn back, ``v - 2 pi v/|v|`` (continuous through half turns, where the shortest
    form flips).

    Arguments:
        q: unit quaternions ``(..., 4)``.
        reference: rotation vectors ``(..., 3)`` to be near.

    Returns:
        Rotation vectors ``(..., 3)``.
    """
    v = to_rotvec(q)
    alt, has = other_rotvec(v)
    d_v = jnp.sum((v - reference) ** 2, -1, keepdims=True)
    d_alt = jnp.sum((alt - reference) ** 2, -1, keepdims=True)
    return jnp.where((d_alt < d_v) & has, alt, v)


def other_rotvec(v):
    """The other rotation vector of the rotation ``v (..., 3)``: the same rotation one turn back,
    ``v - 2 pi v/|v|``, and ``(..., 1)`` whether there is one (not for no rotation at all)."""
    n = safe_norm(v)[..., None]
    return v - (2.0 * jnp.pi) * v / jnp.maximum(n, 1e-12), n > 1e-6


def to_matrix(q):
    """Rotation matrices ``(..., 3, 3)``.

    Arguments:
        q: unit quaternions ``(..., 4)``.

    Returns:
        Rotation matrices ``(..., 3, 3)``.
    """
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.stack(
        [
            jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def slerp(a, b, t):
    """Shortest-path spherical interpolation from ``a`` (t=0) to ``b`` (t=1); ``t`` broadcasts.

    Arguments:
        a: unit quaternions ``(..., 4)`` at ``t = 0``.
        b: unit quaternions ``(..., 4)`` at ``t = 1``.
        t: the fraction(s) of the way.

    Returns:
        Unit quaternions ``(..., 4)``.
    """
    t = jnp.asarray(t, a.dtype)[..., None] if jnp.ndim(t) > 0 else jnp.asarray(t, a.dtype)
    d = jnp.sum(a * b, axis=-1, keepdims=True)
    b = jnp.where(d < 0, -b, b)
    d = jnp.abs(d)
    # Near-parallel quaternions: normalised lerp (exact to second order, finite gradients).
    close = d > 1.0 - 1e-6
    d_safe = jnp.where(close, 0.5, d)
    theta = jnp.arccos(d_safe)
    sin_t = jnp.sin(theta)
    wa = jnp.where(close, 1.0 - t, jnp.sin((1.0 - t) * theta) / sin_t)
    wb = jnp.where(close, t, jnp.sin(t * theta) / sin_t)
    return normalize(wa * a + wb * b)


def angle_between(a, b):
    """Angle in radians (``[0, pi]``) of the rotation taking ``a`` to ``b``.

    Arguments:
        a: unit quaternions ``(..., 4)``.
        b: unit quaternions ``(..., 4)``.

    Returns:
        Angles ``(...)``, radians.
    """
    return safe_norm(to_rotvec(multiply(conjugate(a), b)))


# ---------------------------------------------------------------------------------------------
# Euler angles: numpy, float64, only at the file edge.
# ---------------------------------------------------------------------------------------------

_AXIS = {"X": 0, "Y": 1, "Z": 2}


def _np_axis_quat(axis: int, angle_rad: np.ndarray) -> np.ndarray:
    q = np.zeros(angle_rad.shape + (4,))
    q[..., 0] = np.cos(0.5 * angle_rad)
    q[..., 1 + axis] = np.sin(0.5 * angle_rad)
    return q


def multiply_np(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return _hamilton(np.asarray(a), np.asarray(b), np.stack)


def euler_to_quat_np(euler_deg: np.ndarray, order: str) -> np.ndarray:
    """Intrinsic Euler angles in degrees (``(..., len(order))``) to wxyz quaternions, float64.

    ``order`` lists the axes as the BVH channels do; it may hold 0 to 3 distinct axes.

    Arguments:
        euler_deg: angles ``(..., len(order))``, degrees.
        order: the axes, e.g. ``"ZXY"`` (intrinsic, as BVH channels list them).

    Returns:
        Quaternions ``(..., 4)``, float64 numpy.
    """
    euler = np.asarray(euler_deg, np.float64)
    q = np.zeros(euler.shape[:-1] + (4,))
    q[..., 0] = 1.0
    for i, ax in enumerate(order):
        q = multiply_np(q, _np_axis_quat(_AXIS[ax], np.deg2rad(euler[..., i])))
    return q


def to_rotvec_np(q: np.ndarray) -> np.ndarray:
    """Rotation vectors (angle times unit axis, angle in [0, pi]) of wxyz quaternions, float64 numpy.

    Arguments:
        q: quaternions ``(..., 4)``.

    Returns:
        Rotation vectors ``(..., 3)``.
    """
    q = np.asarray(q, np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    q = np.where(q[..., :1] < 0, -q, q)
    s = np.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., :1])
    return q[..., 1:] * np.where(s > 1e-12, angle / np.maximum(s, 1e-300), 2.0)


def quat_to_matrix_np(q: np.ndarray) -> np.ndarray:
    """Rotation matrices of wxyz quaternions, float64 numpy.

    Arguments:
        q: quaternions ``(..., 4)``.

    Returns:
        Rotation matrices ``(..., 3, 3)``.
    """
    q = np.asarray(q, np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def slerp_np(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Shortest-path slerp of wxyz quaternions ``a, b (..., J, 4)`` at ``t (...)``, float64 numpy.

    Arguments:
        a: quaternions ``(..., J, 4)``.
        b: quaternions ``(..., J, 4)``.
        t: fractions ``(...)``.

    Returns:
        Quaternions ``(..., J, 4)``, float64 numpy.
    """
    d = np.sum(a * b, -1, keepdims=True)
    b = np.where(d < 0, -b, b)
    theta = np.arccos(np.clip(np.abs(d), 0.0, 1.0))
    s = np.sin(theta)
    w = np.asarray(t, np.float64).reshape(np.shape(t) + (1,) * (a.ndim - np.ndim(t)))
    small = s < 1e-9
    s_safe = np.where(small, 1.0, s)
    wa = np.where(small, 1 - w, np.sin((1 - w) * theta) / s_safe)
    wb = np.where(small, w, np.sin(w * theta) / s_safe)
    q = wa * a + wb * b
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def _complete_order(order: str) -> str:
    return order + "".join(a for a in "XYZ" if a not in order)


def quat_to_euler_np(q: np.ndarray, order: str, reference_deg: np.ndarray | None = None) -> np.ndarray:
    """wxyz quaternions ``(..., 4)`` to intrinsic Euler angles in degrees ``(..., len(order))``.

    A rotation has two Tait-Bryan solutions, each up to multiples of 360 degrees. With
    ``reference_deg`` (same shape as the result, or broadcastable) the solution nearest to it is
    returned, which makes read -> write -> read of a BVH file reproduce its channels; without it,
    the principal solution (middle angle in [-90, 90], others in (-180, 180]).
    For fewer than three axes the missing ones are taken last and dropped.

    Arguments:
        q: quaternions ``(..., 4)``.
        order: the axes, e.g. ``"ZXY"``.
        reference_deg: angles to stay near (no wraps), or None.

    Returns:
        Angles ``(..., len(order))``, degrees, float64 numpy.
    """
    full = _complete_order(order)
    i, j, k = (_AXIS[a] for a in full)
    s = 1.0 if (i, j, k) in ((0, 1, 2), (1, 2, 0), (2, 0, 1)) else -1.0
    M = quat_to_matrix_np(q)
    # atan2 rather than asin: accurate to the last bit right up to gimbal lock
    cb = np.hypot(M[..., i, i], M[..., i, j])
    b = np.arctan2(s * M[..., i, k], cb)
    a = np.arctan2(-s * M[..., j, k], M[..., k, k])
    c = np.arctan2(-s * M[..., i, j], M[..., i, i])
    ref = None
    if reference_deg is not None:
        ref = np.zeros(M.shape[:-2] + (3,))
        ref[..., : len(order)] = np.asarray(reference_deg, np.float64)
    # gimbal lock: only a combination of a and c is defined; take c from the reference (or 0)
    # and solve a from M R_k(c)^T = R_i(a) R_j(b)
    lock = cb < 1e-7
    if np.any(lock):
        c_l = np.deg2rad(ref[..., 2]) if ref is not None else np.zeros(M.shape[:-2])
        Rk = np.zeros(M.shape)
        cc, sc = np.cos(c_l), np.sin(c_l)
        Rk[..., k, k] = 1.0
        Rk[..., i, i] = cc
        Rk[..., j, j] = cc
        Rk[..., i, j] = -s * sc
        Rk[..., j, i] = s * sc
        Mp = M @ np.swapaxes(Rk, -1, -2)
        a = np.where(lock, np.arctan2(s * Mp[..., k, j], Mp[..., j, j]), a)
        c = np.where(lock, c_l, c)
    e1 = np.rad2deg(np.stack([a, b, c], axis=-1))
    if ref is not None:
        e2 = e1 + np.array([180.0, 0.0, 180.0])
        e2[..., 1] = 180.0 - e1[..., 1]
        cands = [e + 360.0 * np.round((ref - e) / 360.0) for e in (e1, e2)]
        d1 = np.sum((cands[0] - ref) ** 2, axis=-1, keepdims=True)
        d2 = np.sum((cands[1] - ref) ** 2, axis=-1, keepdims=True)
        e1 = np.where(d2 < d1, cands[1], cands[0])
    return e1[..., : len(order)]
