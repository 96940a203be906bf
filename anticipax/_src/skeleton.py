"""Skeleton: static topology (names, parents, BVH channels, joint types) plus offsets as arrays."""

from __future__ import annotations

import functools

import equinox as eqx
import numpy as np
from jaxtyping import Array, Float

from .quaternion import multiply_np, quat_to_matrix_np

__all__ = ["Skeleton", "JOINT_TYPES", "ROTATION_CHANNELS", "POSITION_CHANNELS"]

JOINT_TYPES = ("free", "ball", "hinge", "fixed")
ROTATION_CHANNELS = ("Xrotation", "Yrotation", "Zrotation")
POSITION_CHANNELS = ("Xposition", "Yposition", "Zposition")


class Skeleton(eqx.Module):
    """Joint hierarchy in topological order (every parent before its children).

    Static (hashable, part of the compiled program): ``names``, ``parents`` (-1 for the root, which
    is joint 0), ``channels`` (each joint's BVH channel names in file order), ``joint_types``
    (``"free"`` for the root, ``"ball"``, ``"hinge"`` or ``"fixed"``) and ``end_site_parents``
    (the joint each BVH End Site hangs from). Arrays (pytree leaves): ``offsets_m (J, 3)``, the
    joint's position in its parent's frame at rest; ``end_offsets_m (E, 3)``; ``hinge_axes (J, 3)``,
    the local axis of hinge joints (zero for others).
    """

    names: tuple[str, ...] = eqx.field(static=True)
    parents: tuple[int, ...] = eqx.field(static=True)
    channels: tuple[tuple[str, ...], ...] = eqx.field(static=True)
    joint_types: tuple[str, ...] = eqx.field(static=True)
    end_site_parents: tuple[int, ...] = eqx.field(static=True)
    offsets_m: Float[Array, "J 3"]
    end_offsets_m: Float[Array, "E 3"]
    hinge_axes: Float[Array, "J 3"]

    def __check_init__(self):
        J = len(self.names)
        if len(self.parents) != J or len(self.channels) != J or len(self.joint_types) != J:
            raise ValueError("Skeleton: names, parents, channels and joint_types must have one entry per joint")
        if J == 0 or self.parents[0] != -1:
            raise ValueError("Skeleton: joint 0 must be the root (parent -1)")
        for j, p in enumerate(self.parents[1:], start=1):
            if not 0 <= p < j:
                raise ValueError(f"Skeleton: joint {j} ({self.names[j]!r}) has parent {p}; parents must come first")
        if len(set(self.names)) != J:
            raise ValueError("Skeleton: joint names must be unique")
        for t in self.joint_types:
            if t not in JOINT_TYPES:
                raise ValueError(f"Skeleton: unknown joint type {t!r}; expected one of {JOINT_TYPES}")

    @property
    def num_joints(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        """Index of the joint called ``name`` (``KeyError`` listing close names otherwise)."""
        try:
            return self.names.index(name)
        except ValueError:
            import difflib

            close = difflib.get_close_matches(name, self.names, n=3)
            raise KeyError(f"no joint named {name!r}" + (f"; did you mean {close}?" if close else "")) from None

    def children(self, j: int) -> tuple[int, ...]:
        return tuple(i for i, p in enumerate(self.parents) if p == j)

    @property
    def levels(self) -> "Levels":
        return _levels(self.parents)

    def world_np(self, rotations=None, root_position=None, translations=None):
        """Float64 numpy FK of one pose for edge code: world rotations ``(J, 4)``, joint positions
        ``(J, 3)`` and End Site positions ``(E, 3)``; identity rotations by default."""
        J = self.num_joints
        rot = np.tile([1.0, 0, 0, 0], (J, 1)) if rotations is None else np.asarray(rotations, np.float64)
        off = np.asarray(self.offsets_m if translations is None else translations, np.float64).copy()
        if root_position is not None:
            off[0] = np.asarray(root_position, np.float64)
        q = np.zeros((J, 4))
        p = np.zeros((J, 3))
        for j, par in enumerate(self.parents):
            if par < 0:
                q[j], p[j] = rot[j], off[j]
            else:
                q[j] = multiply_np(q[par], rot[j])
                p[j] = p[par] + quat_to_matrix_np(q[par]) @ off[j]
        ends = np.asarray(self.end_offsets_m, np.float64).reshape(-1, 3)
        e = np.array([p[par] + quat_to_matrix_np(q[par]) @ o for par, o in zip(self.end_site_parents, ends)]).reshape(-1, 3)
        return q, p, e

    def rest_positions_np(self) -> np.ndarray:
        """World positions ``(J, 3)`` with every rotation at identity and the root at its offset."""
        return self.world_np()[1]

    def rest_end_positions_np(self) -> np.ndarray:
        """End Site positions ``(E, 3)`` in that rest pose."""
        return self.world_np()[2]

    def descendants(self, j: int) -> list[int]:
        out, stack = [], list(self.children(j))
        while stack:
            c = stack.pop()
            out.append(c)
            stack.extend(self.children(c))
        return out


class Levels:
    """Joints grouped by depth, for tree walks that loop over levels (static numpy tables).

    ``joints (L, w)`` and ``parents (L, w)``: row ``k`` lists the joints at depth ``k + 1`` and
    their parents, padded to the widest level with ``J`` (a spare slot); ``L`` is the depth of
    the deepest joint (the root alone is depth 0). ``depth (J,)`` each joint's depth.
    """

    def __init__(self, parents: tuple[int, ...]):
        J = len(parents)
        depth = np.zeros(J, int)
        for j, p in enumerate(parents):
            depth[j] = depth[p] + 1 if p >= 0 else 0
        self.depth = depth
        rows = [np.flatnonzero(depth == d) for d in range(1, int(depth.max()) + 1)]
        width = max((len(r) for r in rows), default=1)
        self.joints = np.full((len(rows), width), J, np.int32)
        self.parents = np.full((len(rows), width), J, np.int32)
        for k, r in enumerate(rows):
            self.joints[k, :len(r)] = r
            self.parents[k, :len(r)] = np.asarray(parents)[r]

    @property
    def num_levels(self) -> int:
        """Loop steps of a walk: the levels below the root."""
        return self.joints.shape[0]


@functools.lru_cache(maxsize=256)
def _levels(parents: tuple[int, ...]) -> Levels:
    return Levels(parents)


def make_skeleton(names, parents, offsets_m, channels=None, joint_types=None, end_site_parents=(),
                  end_offsets_m=None, hinge_axes=None) -> Skeleton:
    """Build a Skeleton from plain Python/numpy data (the edge constructor).

    Arrays are stored as float64 numpy; JAX converts them to its default float type when traced.

    Arguments:
        names: the joint names.
        parents: every joint's parent index (``-1`` for the root), parents first.
        offsets_m: each joint's offset from its parent ``(J, 3)``, metres.
        channels: each joint's BVH channels (for writing back), or None.
        joint_types: ``"free"``, ``"ball"``, ``"hinge"`` or ``"fixed"`` per joint (default: free root,
            ball joints).
        end_site_parents: the joint of every End Site.
        end_offsets_m: the End Sites' offsets ``(E, 3)``, metres.
        hinge_axes: each hinge's axis in its parent's frame ``(J, 3)``.

    Returns:
        The :class:`Skeleton`.
    """
    J = len(names)
    if channels is None:
        channels = tuple(
            (POSITION_CHANNELS + ("Zrotation", "Yrotation", "Xrotation")) if j == 0 else ("Zrotation", "Yrotation", "Xrotation")
            for j in range(J)
        )
    if joint_types is None:
        joint_types = tuple("free" if j == 0 else "ball" for j in range(J))
    ends = np.zeros((0, 3)) if end_offsets_m is None else np.asarray(end_offsets_m, float).reshape(-1, 3)
    axes = np.zeros((J, 3)) if hinge_axes is None else np.asarray(hinge_axes, float)
    return Skeleton(
        names=tuple(names),
        parents=tuple(int(p) for p in parents),
        channels=tuple(tuple(c) for c in channels),
        joint_types=tuple(joint_types),
        end_site_parents=tuple(int(p) for p in end_site_parents),
        offsets_m=np.asarray(offsets_m, np.float64),
        end_offsets_m=ends,
        hinge_axes=axes,
    )
