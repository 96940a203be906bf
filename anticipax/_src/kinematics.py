"""Forward kinematics, centre of mass, foot contacts and the support polygon (pure JAX).

Every function works on one pose or on any leading batch axes of a :class:`~anticipax.Pose` or
:class:`~anticipax.Motion` (they broadcast; ``vmap`` also works). The tree is walked level by
level: written out for shallow trees, a ``fori_loop`` over the levels for deep ones, so any
skeleton compiles in seconds. World frame: Y up,
metres, ground plane ``y = 0``.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from . import quaternion as quat
from .maths import lowest
from .rig import needs_roles

__all__ = [
    "fk",
    "fk_transforms",
    "end_site_positions",
    "segment_coms",
    "segment_coms_at",
    "com",
    "com_at",
    "com_ground",
    "foot_contact_points",
    "sole_points",
    "SupportPolygon",
    "support_polygon",
    "support_from_soles",
    "signed_distance_to_support",
    "ground",
]


def ground(p: Float[Array, "... 3"]) -> Float[Array, "... 2"]:
    """Projection of world points on the ground plane, as ``(x, z)``."""
    return jnp.stack([p[..., 0], p[..., 2]], axis=-1)


def _skeleton(obj):
    return getattr(obj, "skeleton", obj)


def _as_pose_arrays(poses):
    root = getattr(poses, "root_position", None)
    if root is None:
        root = poses.root_positions
    return jnp.asarray(root), jnp.asarray(poses.rotations), poses.translations


@eqx.filter_jit
def fk_transforms(character, poses) -> tuple[Float[Array, "... J 4"], Float[Array, "... J 3"]]:
    """World rotations (wxyz) and positions (m) of every joint: ``((..., J, 4), (..., J, 3))``.

    Level by level: each step of a ``fori_loop`` composes one level's joints, all at once, with
    their parents' world transforms, so the program is the same size for any depth (written out
    level by level, a humanoid's forward kinematics made a tenth of the tuning program's lines).

    Arguments:
        character: the character.
        poses: a :class:`~anticipax.Pose` or :class:`~anticipax.Motion` (any leading batch axes).

    Returns:
        ``(q, p)``: the joints' world rotations ``(..., J, 4)`` and positions ``(..., J, 3)``.
    """
    skel = _skeleton(character)
    root, rot, trans = _as_pose_arrays(poses)
    dtype = jnp.result_type(rot, root)
    J = skel.num_joints
    if rot.shape[-2] != J:
        raise ValueError(f"pose has {rot.shape[-2]} joints, the skeleton has {J}")
    batch = rot.shape[:-2]
    if trans is None:
        t_loc = jnp.broadcast_to(jnp.asarray(skel.offsets_m, dtype), (*batch, J, 3))
    else:
        t_loc = jnp.asarray(trans, dtype)
    t_loc = jnp.concatenate([root.astype(dtype)[..., None, :], t_loc[..., 1:, :]], axis=-2)
    if skel.levels.num_levels == 0:  # a root alone: its world transform is its local one
        return rot.astype(dtype), t_loc
    return _fk_loop(skel.levels, rot.astype(dtype), t_loc)


def _fk_loop(lv, q_loc, t_loc):
    """The level walk as a ``fori_loop``: the joint axis first and a spare row (identity, zero)
    that padded level slots read and write, so a level's parents are gathered as whole rows."""
    batch, dtype = q_loc.shape[:-2], q_loc.dtype
    J = q_loc.shape[-2]
    q = jnp.concatenate([jnp.moveaxis(q_loc, -2, 0), quat.identity((1, *batch), dtype)], axis=0)
    t = jnp.concatenate([jnp.moveaxis(t_loc, -2, 0), jnp.zeros((1, *batch, 3), dtype)], axis=0)
    joints, parents = jnp.asarray(lv.joints), jnp.asarray(lv.parents)

    def level(k, qp):
        qw, pw = qp
        j, par = joints[k], parents[k]
        q_par = qw[par]
        return qw.at[j].set(quat.multiply(q_par, q[j])), pw.at[j].set(pw[par] + quat.rotate(q_par, t[j]))

    q_w, p_w = jax.lax.fori_loop(0, lv.num_levels, level, (q, t))
    return jnp.moveaxis(q_w[:J], 0, -2), jnp.moveaxis(p_w[:J], 0, -2)


@eqx.filter_jit
def fk(character, poses) -> Float[Array, "... J 3"]:
    """World positions of every joint, ``(..., J, 3)`` metres.

    Arguments:
        character: the character.
        poses: a :class:`~anticipax.Pose` or :class:`~anticipax.Motion` (any leading batch axes).

    Returns:
        The joints' world positions ``(..., J, 3)``, metres.
    """
    return fk_transforms(character, poses)[1]


@eqx.filter_jit
def end_site_positions(character, poses) -> Float[Array, "... E 3"]:
    """World positions of the BVH End Sites, ``(..., E, 3)``.

    Arguments:
        character: the character.
        poses: a :class:`~anticipax.Pose` or :class:`~anticipax.Motion` (any leading batch axes).

    Returns:
        The End Sites' world positions ``(..., E, 3)``.
    """
    skel = _skeleton(character)
    q, p = fk_transforms(character, poses)
    idx = jnp.asarray(skel.end_site_parents, jnp.int32)
    ends = jnp.broadcast_to(jnp.asarray(skel.end_offsets_m, q.dtype), (*q.shape[:-2], len(skel.end_site_parents), 3))
    return p[..., idx, :] + quat.rotate(q[..., idx, :], ends)


@eqx.filter_jit
def segment_coms(character, poses) -> Float[Array, "... J 3"]:
    """World centre of mass of each joint's segment, ``(..., J, 3)``.

    Arguments:
        character: the character.
        poses: a :class:`~anticipax.Pose` or :class:`~anticipax.Motion` (any leading batch axes).

    Returns:
        Each joint's segment centre of mass ``(..., J, 3)`` in the world.
    """
    return segment_coms_at(character, *fk_transforms(character, poses))


def segment_coms_at(character, q_world, p_world) -> Float[Array, "... J 3"]:
    """:func:`segment_coms` from world transforms already computed (no forward kinematics)."""
    local = jnp.broadcast_to(jnp.asarray(character.body.com_local_m, q_world.dtype), p_world.shape)
    return p_world + quat.rotate(q_world, local)


@eqx.filter_jit
def com(character, poses) -> Float[Array, "... 3"]:
    """Whole-body centre of mass, ``(..., 3)`` metres: the mass-weighted mean of segment COMs.

    Arguments:
        character: the character.
        poses: a :class:`~anticipax.Pose` or :class:`~anticipax.Motion` (any leading batch axes).

    Returns:
        The centre of mass ``(..., 3)``, metres.
    """
    return com_at(character, *fk_transforms(character, poses))


def com_at(character, q_world, p_world) -> Float[Array, "... 3"]:
    """:func:`com` from world transforms already computed (no forward kinematics)."""
    c = segment_coms_at(character, q_world, p_world)
    m = jnp.asarray(character.body.masses_kg, c.dtype)
    return jnp.einsum("...jk,j->...k", c, m) / jnp.sum(m)


@eqx.filter_jit
def com_ground(character, poses) -> Float[Array, "... 2"]:
    """Whole-body COM projected on the ground plane, ``(..., 2)`` as ``(x, z)``.

    Arguments:
        character: the character.
        poses: a :class:`~anticipax.Pose` or :class:`~anticipax.Motion` (any leading batch axes).

    Returns:
        The centre of mass projected on the ground, ``(..., 2)`` as ``(x, z)``.
    """
    return ground(com(character, poses))


def sole_points(character, foot_rotations: Float[Array, "... 2 4"], foot_positions: Float[Array, "... 2 3"]) -> Float[Array, "... 2 P 3"]:
    """Sole contact points ``(..., 2, P, 3)`` of feet with the given world transforms."""
    local = jnp.asarray(character.body.foot_contacts_local_m, foot_positions.dtype)
    shape = (*foot_positions.shape[:-2], *local.shape)
    q = jnp.broadcast_to(foot_rotations[..., :, None, :], (*shape[:-1], 4))
    return jnp.broadcast_to(foot_positions[..., :, None, :], shape) + quat.rotate(q, jnp.broadcast_to(local, shape))


@needs_roles
@eqx.filter_jit
def foot_contact_points(character, poses) -> Float[Array, "... 2 P 3"]:
    """World positions of each foot's sole contact points, ``(..., 2, P, 3)``, feet (left, right).

    Arguments:
        character: the character.
        poses: a :class:`~anticipax.Pose` or :class:`~anticipax.Motion` (any leading batch axes).

    Returns:
        Each foot's sole points ``(..., 2, P, 3)`` in the world (left, right).
    """
    q, p = fk_transforms(character, poses)
    feet = jnp.asarray(character.rig.feet, jnp.int32)
    return sole_points(character, q[..., feet, :], p[..., feet, :])


class SupportPolygon(eqx.Module):
    """Ground contact points ``points (..., N, 2)`` as ``(x, z)`` and which of them bear weight.

    The support polygon is the convex hull of the points with ``mask`` set; it is never built
    explicitly, so its size is static and it vmaps.
    """

    points: Float[Array, "*batch N 2"]
    mask: Bool[Array, "*batch N"]

    @property
    def centre(self) -> Float[Array, "*batch 2"]:
        """Centre of support: the mean of the bearing contact points."""
        w = self.mask.astype(self.points.dtype)
        return jnp.sum(self.points * w[..., None], axis=-2) / jnp.maximum(jnp.sum(w, -1), 1.0)[..., None]


@needs_roles
@eqx.filter_jit
def support_polygon(character, poses, planted: Bool[Array, "... 2"] | None = None) -> SupportPolygon:
    """Support polygon of a pose: the sole points of the ``planted`` feet (default both).

    Arguments:
        character: the character.
        poses: a :class:`~anticipax.Pose` or :class:`~anticipax.Motion` (any leading batch axes).
        planted: which feet bear weight ``(..., 2)`` (default both).

    Returns:
        The :class:`SupportPolygon` of their sole points.
    """
    return support_from_soles(foot_contact_points(character, poses), planted)


def support_from_soles(pts: Float[Array, "... 2 P 3"], planted: Bool[Array, "... 2"] | None = None) -> SupportPolygon:
    """Support polygon of sole points ``(..., 2, P, 3)`` (left, right): those of the ``planted``
    feet (default both) bear weight."""
    batch, P = pts.shape[:-3], pts.shape[-2]
    if planted is None:
        planted = jnp.ones((*batch, 2), bool)
    mask = jnp.broadcast_to(jnp.asarray(planted)[..., :, None], (*batch, 2, P))
    return SupportPolygon(ground(pts).reshape(*batch, 2 * P, 2), mask.reshape(*batch, 2 * P))


def _cross(a, b):
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


@eqx.filter_jit
def signed_distance_to_support(point: Float[Array, "... 2"], support: SupportPolygon) -> Float[Array, "..."]:
    """Signed distance (m) from ground points ``(x, z)`` to the support polygon's boundary.

    Negative inside, positive outside (the usual SDF sign; the balance *margin* is its negative).
    Hull edges are the ordered pairs of bearing points with every other bearing point on their left,
    so the polygon needs no explicit hull; the result is differentiable wherever the nearest edge is
    unique. With one bearing point it is the distance to that point; with none, ``+inf``.

    Arguments:
        point: ground points ``(..., 2)`` as ``(x, z)``.
        support: a :class:`SupportPolygon`.

    Returns:
        The signed distance ``(...)`` to the polygon's boundary, metres: negative inside.
    """
    return jnp.vectorize(_sdf_one, signature="(2),(n,2),(n)->()")(point, support.points, support.mask)


def _sdf_one(point, pts, mask):
    n = pts.shape[-2]
    a = pts[..., :, None, :]  # edge start i
    b = pts[..., None, :, :]  # edge end j
    ab = b - a  # (..., n, n, 2)
    ap = point[..., None, None, :] - a
    # side of every point k relative to edge (i, j): (..., n, n, n)
    ak = pts[..., None, None, :, :] - a[..., None, :]
    side = _cross(ab[..., None, :], ak)
    scale = jnp.max(jnp.abs(pts)) + 1.0
    tol = 1e-9 * scale * scale
    others_ok = (side >= -tol) | ~mask[..., None, None, :]
    pair_ok = mask[..., :, None] & mask[..., None, :] & ~jnp.eye(n, dtype=bool)
    len2 = jnp.sum(ab * ab, -1)
    is_edge = pair_ok & jnp.all(others_ok, axis=-1) & (len2 > tol)
    # distance to each segment
    len2_safe = jnp.where(len2 > 0, len2, 1.0)
    t = jnp.clip(jnp.sum(ap * ab, -1) / len2_safe, 0.0, 1.0)
    d_vec = ap - t[..., None] * ab
    d2 = jnp.sum(d_vec * d_vec, -1)
    big = jnp.asarray(jnp.inf, pts.dtype)
    d2_edges = lowest(jnp.where(is_edge, d2, big), axis=(-1, -2))
    # distance to single points covers hulls with no edge (one bearing point, or all coincident)
    pd = point[..., None, :] - pts
    d2_pts = lowest(jnp.where(mask, jnp.sum(pd * pd, -1), big), axis=-1)
    has_edge = jnp.any(is_edge, axis=(-1, -2))
    d2_min = jnp.where(has_edge, d2_edges, d2_pts)
    ok = jnp.isfinite(d2_min) & (d2_min > 0)
    dist = jnp.where(ok, jnp.sqrt(jnp.where(ok, d2_min, 1.0)), jnp.where(jnp.isfinite(d2_min), 0.0, big))
    cross_p = _cross(ab, ap)
    inside = has_edge & jnp.all(jnp.where(is_edge, cross_p >= 0, True), axis=(-1, -2))
    return jnp.where(inside, -dist, dist)
