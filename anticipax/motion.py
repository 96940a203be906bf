"""Poses and motions: root position plus local joint rotations (wxyz), over time at a frame rate."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import quaternion as quat

__all__ = ["Pose", "Motion"]


class Pose(eqx.Module):
    """One pose (or a batch, with leading axes).

    ``root_position (..., 3)`` metres, the root joint's translation in the world;
    ``rotations (..., J, 4)`` local joint rotations, wxyz unit quaternions (the root's is its world
    rotation); ``translations (..., J, 3)`` optional local translations that replace the skeleton
    offsets, present only for files with position channels below the root.
    """

    root_position: Float[Array, "*batch 3"]
    rotations: Float[Array, "*batch J 4"]
    translations: Float[Array, "*batch J 3"] | None = None


class Motion(eqx.Module):
    """Poses over time: ``root_positions (T, 3)`` m, ``rotations (T, J, 4)`` wxyz, at ``fps``.

    ``frame_time_s`` is kept exactly as read so files write back unchanged. ``euler_reference_deg
    (T, J, 3)``, when present, holds the Euler angles the file had (per joint in its channel
    order); the BVH writer picks, among the equivalent Euler solutions of each rotation, the one
    nearest to it, so unmodified clips round-trip channel for channel and edited ones stay on the
    same angle branches as the source.
    """

    root_positions: Float[Array, "T 3"]
    rotations: Float[Array, "T J 4"]
    frame_time_s: float = eqx.field(static=True)
    translations: Float[Array, "T J 3"] | None = None
    euler_reference_deg: Float[Array, "T J 3"] | None = None

    def __check_init__(self):
        if not (np.isfinite(self.frame_time_s) and self.frame_time_s > 0):
            raise ValueError(f"Motion: frame_time_s must be a positive number, got {self.frame_time_s!r}")

    @property
    def fps(self) -> float:
        return 1.0 / self.frame_time_s

    @property
    def num_frames(self) -> int:
        return self.rotations.shape[-3]

    @property
    def num_joints(self) -> int:
        return self.rotations.shape[-2]

    @property
    def duration_s(self) -> float:
        return (self.num_frames - 1) * self.frame_time_s

    @property
    def poses(self) -> Pose:
        """All frames as one batched Pose (leading axis T)."""
        return Pose(self.root_positions, self.rotations, self.translations)

    def pose(self, frame: int) -> Pose:
        """The pose at integer ``frame``."""
        if not -self.num_frames <= frame < self.num_frames:
            raise IndexError(f"frame {frame} out of range for a motion of {self.num_frames} frames")
        t = None if self.translations is None else self.translations[frame]
        return Pose(self.root_positions[frame], self.rotations[frame], t)

    def slice(self, start: int | None = None, stop: int | None = None) -> "Motion":
        """Frames ``start:stop`` as a new Motion (all per-frame arrays sliced together)."""
        s = slice(start, stop)
        return Motion(
            self.root_positions[s],
            self.rotations[s],
            self.frame_time_s,
            None if self.translations is None else self.translations[s],
            None if self.euler_reference_deg is None else self.euler_reference_deg[s],
        )


def sample(motion: Motion, t_s) -> Pose:
    """The clip's pose at time ``t_s`` (seconds, any float, traced or not): root position lerped,
    rotations slerped between the two nearest frames; times outside the clip hold its first or
    last frame. Pure JAX; ``t_s`` may carry batch axes."""
    T = motion.num_frames
    f = jnp.clip(jnp.asarray(t_s, jnp.result_type(motion.rotations)) / motion.frame_time_s, 0.0, T - 1.0)
    i0 = jnp.clip(jnp.floor(f).astype(jnp.int32), 0, max(T - 2, 0))
    i1 = jnp.minimum(i0 + 1, T - 1)
    u = (f - i0.astype(f.dtype)).astype(jnp.result_type(motion.rotations))
    root = jnp.asarray(motion.root_positions)
    rot = jnp.asarray(motion.rotations)
    r = root[i0] + u[..., None] * (root[i1] - root[i0])
    q = quat.slerp(rot[i0], rot[i1], jnp.broadcast_to(u[..., None], rot[i0].shape[:-1]))
    tr = None
    if motion.translations is not None:
        tt = jnp.asarray(motion.translations)
        tr = tt[i0] + u[..., None, None] * (tt[i1] - tt[i0])
    return Pose(r, q, tr)
