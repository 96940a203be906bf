"""Forward kinematics, centre of mass, foot contacts and the support polygon (pure JAX).

Every function works on one pose or on any leading batch axes of a :class:`~anticipax.Pose` or
:class:`~anticipax.Motion` (they broadcast; ``vmap`` also works). The tree is walked level by level
(one batched quaternion product per depth), so compile time grows with the depth of the skeleton,
not with its number of joints. World frame: Y up, metres, ground plane ``y = 0``.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from . import quaternion as quat

__all__ = [
    "fk",
    "fk_transforms",
    "end_site_positions",
    "segment_coms",
    "com",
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
    """World rotations (wxyz) and positions (m) of every joint: ``((..., J, 4), (..., J, 3))``."""
    skel = _skeleton(character)
    root, rot, trans = _as_pose_arrays(poses)
    dtype = jnp.result_type(rot, root)
    batch = rot.shape[:-2]
    if rot.shape[-2] != skel.num_joints:
        raise ValueError(f"pose has {rot.shape[-2]} joints, the skeleton has {skel.num_joints}")
    lv = skel.levels
    q_loc = rot[..., lv.order, :]
    # local translations in breadth-first order: the root's position, then the offsets (the root
    # is joint 0 and alone on level 0, so no scatter is needed)
    if trans is None:
        rest = jnp.broadcast_to(jnp.asarray(skel.offsets_m, dtype)[lv.order[1:]], (*batch, skel.num_joints - 1, 3))
    else:
        rest = jnp.asarray(trans, dtype)[..., lv.order[1:], :]
    t_loc = jnp.concatenate([root.astype(dtype)[..., None, :], rest], axis=-2)
    qs = [q_loc[..., lv.starts[0] : lv.starts[1], :]]
    ps = [t_loc[..., lv.starts[0] : lv.starts[1], :]]
    for lvl in range(1, lv.num_levels):
        s, e = lv.starts[lvl], lv.starts[lvl + 1]
        slot = lv.parent_slot[lvl]
        q_par = qs[-1][..., slot, :]
        p_par = ps[-1][..., slot, :]
        qs.append(quat.multiply(q_par, q_loc[..., s:e, :]))
        ps.append(p_par + quat.rotate(q_par, t_loc[..., s:e, :]))
    q_world = jnp.concatenate(qs, axis=-2)[..., lv.inverse, :]
    p_world = jnp.concatenate(ps, axis=-2)[..., lv.inverse, :]
    return q_world, p_world


@eqx.filter_jit
def fk(character, poses) -> Float[Array, "... J 3"]:
    """World positions of every joint, ``(..., J, 3)`` metres."""
    return fk_transforms(character, poses)[1]


@eqx.filter_jit
def end_site_positions(character, poses) -> Float[Array, "... E 3"]:
    """World positions of the BVH End Sites, ``(..., E, 3)``."""
    skel = _skeleton(character)
    q, p = fk_transforms(character, poses)
    idx = jnp.asarray(skel.end_site_parents, jnp.int32)
    ends = jnp.broadcast_to(jnp.asarray(skel.end_offsets_m, q.dtype), (*q.shape[:-2], len(skel.end_site_parents), 3))
    return p[..., idx, :] + quat.rotate(q[..., idx, :], ends)


@eqx.filter_jit
def segment_coms(character, poses) -> Float[Array, "... J 3"]:
    """World centre of mass of each joint's segment, ``(..., J, 3)``."""
    q, p = fk_transforms(character, poses)
    return p + quat.rotate(q, jnp.broadcast_to(jnp.asarray(character.body.com_local_m, q.dtype), p.shape))


@eqx.filter_jit
def com(character, poses) -> Float[Array, "... 3"]:
    """Whole-body centre of mass, ``(..., 3)`` metres: the mass-weighted mean of segment COMs."""
    c = segment_coms(character, poses)
    m = jnp.asarray(character.body.masses_kg, c.dtype)
    return jnp.einsum("...jk,j->...k", c, m) / jnp.sum(m)


@eqx.filter_jit
def com_ground(character, poses) -> Float[Array, "... 2"]:
    """Whole-body COM projected on the ground plane, ``(..., 2)`` as ``(x, z)``."""
    return ground(com(character, poses))


def sole_points(character, foot_rotations: Float[Array, "... 2 4"], foot_positions: Float[Array, "... 2 3"]) -> Float[Array, "... 2 P 3"]:
    """Sole contact points ``(..., 2, P, 3)`` of feet with the given world transforms."""
    local = jnp.asarray(character.body.foot_contacts_local_m, foot_positions.dtype)
    shape = (*foot_positions.shape[:-2], *local.shape)
    q = jnp.broadcast_to(foot_rotations[..., :, None, :], (*shape[:-1], 4))
    return jnp.broadcast_to(foot_positions[..., :, None, :], shape) + quat.rotate(q, jnp.broadcast_to(local, shape))


@eqx.filter_jit
def foot_contact_points(character, poses) -> Float[Array, "... 2 P 3"]:
    """World positions of each foot's sole contact points, ``(..., 2, P, 3)``, feet (left, right)."""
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


@eqx.filter_jit
def support_polygon(character, poses, planted: Bool[Array, "... 2"] | None = None) -> SupportPolygon:
    """Support polygon of a pose: the sole points of the ``planted`` feet (default both)."""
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
    d2_edges = jnp.min(jnp.where(is_edge, d2, big), axis=(-1, -2))
    # distance to single points covers hulls with no edge (one bearing point, or all coincident)
    pd = point[..., None, :] - pts
    d2_pts = jnp.min(jnp.where(mask, jnp.sum(pd * pd, -1), big), axis=-1)
    has_edge = jnp.any(is_edge, axis=(-1, -2))
    d2_min = jnp.where(has_edge, d2_edges, d2_pts)
    ok = jnp.isfinite(d2_min) & (d2_min > 0)
    dist = jnp.where(ok, jnp.sqrt(jnp.where(ok, d2_min, 1.0)), jnp.where(jnp.isfinite(d2_min), 0.0, big))
    cross_p = _cross(ab, ap)
    inside = has_edge & jnp.all(jnp.where(is_edge, cross_p >= 0, True), axis=(-1, -2))
    return jnp.where(inside, -dist, dist)
