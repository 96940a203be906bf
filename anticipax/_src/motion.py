"""Poses and motions: root position plus local joint rotations (wxyz), over time at a frame rate."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import quaternion as quat
from .kinematics import fk_transforms
from .maths import minimum_jerk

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
        r, p = getattr(self.rotations, "shape", None), getattr(self.root_positions, "shape", None)
        if r is None or p is None:  # a tree transformation's placeholder leaves
            return
        r, p = tuple(r), tuple(p)
        t = tuple(getattr(self.translations, "shape", r[:-1] + (3,)))
        if len(r) < 3 or r[-1] != 4 or p != r[:-2] + (3,) or t != r[:-1] + (3,):
            raise ValueError(f"Motion: rotations must be (T, J, 4), root_positions (T, 3) and translations "
                             f"(T, J, 3) over the same frames; got {r}, {p} and "
                             f"{t if self.translations is not None else None}")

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


def on_frames(f):
    """Fractional frame indices ``f`` with those within a few last bits of a whole frame set to it.
    A sampler takes the frame below ``f`` and the fraction past it; XLA may compute ``f`` in more
    than one fused loop, and copies a last bit apart on either side of a whole frame would take the
    frame below from one and the fraction from the other: a frame skipped or repeated."""
    whole = jnp.round(f)
    tol = 16 * jnp.finfo(f.dtype).eps * jnp.maximum(1.0, jnp.abs(f))
    return jnp.where(jnp.abs(f - whole) <= tol, whole, f)


def sample(motion: Motion, t_s) -> Pose:
    """The clip's pose at time ``t_s`` (seconds, any float, traced or not): root position lerped,
    rotations slerped between the two nearest frames; times outside the clip hold its first or
    last frame. Pure JAX; ``t_s`` may carry batch axes.

    Arguments:
        motion: the clip.
        t_s: the time(s), seconds; may carry batch axes.

    Returns:
        The :class:`Pose` (with the batch axes of ``t_s``).
    """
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


#: The most frames :func:`cycle` makes (a day at 24 fps); more is a mistake, not a clip.
MAX_CYCLE_FRAMES = 2_000_000


def cycle(motion: Motion, duration_s: float) -> Motion:
    """A cyclic clip (a walk, a run: its last frame is meant to be its first, one cycle on)
    repeated until it lasts at least ``duration_s``.

    The cycle is first closed: each joint's mismatch between the last and first frames is spread
    evenly over the cycle, so repeats join without a jump. Each repeat starts where the last one
    ended on the ground (the root's horizontal displacement over a cycle accumulates; the height
    and the heading do not drift). Numpy, at the edge; the result has no Euler reference.

    Arguments:
        motion: the clip to repeat.
        duration_s: the length wanted, in seconds.

    Returns:
        A :class:`Motion` of at least ``duration_s`` seconds.
    """
    duration_s = float(duration_s)
    if not (np.isfinite(duration_s) and duration_s >= 0):
        raise ValueError(f"cycle: duration_s must be a non-negative number of seconds; got {duration_s!r}")
    if motion.num_frames < 3:
        raise ValueError(f"cycle: a cycle needs at least 3 frames; the clip has {motion.num_frames}")
    if duration_s / motion.frame_time_s > MAX_CYCLE_FRAMES:
        raise ValueError(f"cycle: duration_s {duration_s:g} s is {duration_s / motion.frame_time_s:.3g} frames, more "
                         f"than {MAX_CYCLE_FRAMES:,} (a response needs seconds of clip)")
    root = np.asarray(motion.root_positions, np.float64)
    rot = np.asarray(motion.rotations, np.float64)
    T = motion.num_frames
    # close the cycle: q'_k = slerp(1, conj(delta), k / (T-1)) * q_k with delta = q_{T-1} conj(q_0)
    delta = quat.multiply_np(rot[-1], rot[0] * np.array([1.0, -1.0, -1.0, -1.0]))
    inv = delta * np.array([1.0, -1.0, -1.0, -1.0])
    ident = np.broadcast_to(np.array([1.0, 0.0, 0.0, 0.0]), (T, *inv.shape))
    u = np.broadcast_to(np.linspace(0.0, 1.0, T)[:, None], (T, inv.shape[0]))
    fix = quat.slerp_np(ident, np.broadcast_to(inv, ident.shape), u)
    closed = quat.multiply_np(fix, rot)
    closed /= np.linalg.norm(closed, axis=-1, keepdims=True)
    step = root[-1] - root[0]
    step[1] = 0.0
    drift = np.linspace(0.0, 1.0, T)[:, None] * np.array([0.0, root[-1, 1] - root[0, 1], 0.0])
    base = root - drift
    n = max(1, int(np.ceil(duration_s / motion.duration_s - 1e-9))) if motion.duration_s > 0 else 1
    roots = [base] + [base[1:] + k * step for k in range(1, n)]
    rots = [closed] + [closed[1:]] * (n - 1)
    tr = None
    if motion.translations is not None:
        t = np.asarray(motion.translations, np.float64)
        tr = jnp.asarray(np.concatenate([t] + [t[1:]] * (n - 1)), jnp.result_type(motion.rotations))
    dtype = jnp.result_type(motion.rotations)
    return Motion(jnp.asarray(np.concatenate(roots), dtype), jnp.asarray(np.concatenate(rots), dtype),
                  motion.frame_time_s, tr, None)


def travel_path(character, motion: Motion) -> Float[Array, "T 3"]:
    """Where the character travels: its pelvis's world positions ``(T, 3)`` over the clip. The
    root's positions where the pelvis is the root (or the rig has no roles); through forward
    kinematics where the pelvis sits below a helper root that does not carry the travel (a
    ground-level root whose hips hold the position channels, as Bandai Namco and Unity exports
    have it)."""
    root = jnp.asarray(motion.root_positions)
    pelvis = getattr(getattr(character, "rig", None), "pelvis", -1)
    if pelvis <= 0:
        return root
    return fk_transforms(character, motion)[1][:, pelvis].astype(root.dtype)


def halt(character, motion: Motion, t_s, over_s) -> Motion:
    """The clip with its travel stopped: from ``t_s`` the pelvis's horizontal motion in the world
    (:func:`travel_path`) fades out over ``over_s`` seconds (a minimum-jerk ramp) and stays
    stopped; the joints keep playing and the pelvis keeps its height. A character that stops to
    face a threat. The travel is taken off the root (a shift of the whole body on the ground),
    wherever in the tree the clip carries it. Pure JAX (``t_s`` traced).

    Arguments:
        character: the character (its rig's pelvis is where the travel is measured).
        motion: the clip.
        t_s: when the travel starts to stop, seconds (may be traced).
        over_s: how long it takes to stop, seconds.

    Returns:
        A :class:`Motion` of the same frames.
    """
    root = jnp.asarray(motion.root_positions)
    path = travel_path(character, motion)
    dtype = root.dtype
    t = jnp.arange(motion.num_frames, dtype=dtype) * motion.frame_time_s
    t0 = jnp.asarray(t_s, dtype)
    stop = minimum_jerk((t - t0) / jnp.maximum(jnp.asarray(over_s, dtype), 1e-9))
    step = (path[1:] - path[:-1]).at[:, 1].set(0.0)
    held = jnp.cumsum(jnp.broadcast_to(0.5 * (stop[1:] + stop[:-1])[:, None], step.shape) * step, axis=0)
    new_root = root - jnp.concatenate([jnp.zeros((1, 3), dtype), held], axis=0)
    return Motion(new_root, motion.rotations, motion.frame_time_s, motion.translations, motion.euler_reference_deg)


def placement_chain(character) -> tuple[int, ...]:
    """The joints between the root and the pelvis, the pelvis included (``()`` where the pelvis is
    the root or the rig has no roles): the helper joints a ground-level root places the body
    through (Bandai Namco and Unity exports move the hips by position channels below a fixed root;
    the CMU/iClone rig hangs its hips below ``RL_BoneRoot``).

    Arguments:
        character: the character (its rig's pelvis and its skeleton's parents).

    Returns:
        The joints' indices, from the root's child down to the pelvis.
    """
    pelvis = getattr(getattr(character, "rig", None), "pelvis", -1)
    parents = character.skeleton.parents
    chain = []
    j = pelvis
    while j > 0:
        chain.append(j)
        j = parents[j]
    return tuple(reversed(chain))


def fold_to_root(character, motion: Motion) -> Motion:
    """The clip with the body's placement carried by the root, for a model that has only the
    skeleton's offsets: each frame's root takes the pelvis's world rotation and the position that
    puts the pelvis where the clip has it, the joints between them (:func:`placement_chain`) turn
    by nothing, and every joint below sits at its skeleton offset (``translations`` None). The
    pelvis and everything below it are where the clip has them, wherever in the tree the clip
    carries the travel; a clip whose position channels move joints below the pelvis (stretching
    bones) keeps only their offsets. A clip whose pelvis is its root and that has no position
    channels below it comes back as it is. Pure JAX.

    Arguments:
        character: the character (its rig's pelvis; its skeleton's offsets).
        motion: the clip.

    Returns:
        A :class:`Motion` of the same frames, with no translations and no Euler reference.
    """
    chain = placement_chain(character)
    if not chain and motion.translations is None:
        return motion
    root, rot = jnp.asarray(motion.root_positions), jnp.asarray(motion.rotations)
    if not chain:
        return Motion(root, rot, motion.frame_time_s, None, None)
    qw, pw = fk_transforms(character, motion)
    pelvis = chain[-1]
    # with the chain unturned, the pelvis sits at the root plus the chain's offsets, turned by the root
    along = jnp.sum(jnp.asarray(character.skeleton.offsets_m, rot.dtype)[np.asarray(chain)], axis=0)
    q_root = qw[..., pelvis, :].astype(rot.dtype)
    new_root = pw[..., pelvis, :].astype(root.dtype) - quat.rotate(q_root, jnp.broadcast_to(along, root.shape))
    idx = list(chain)
    new_rot = rot.at[..., 0, :].set(q_root).at[..., idx, :].set(quat.identity((*rot.shape[:-2], len(idx)), rot.dtype))
    return Motion(new_root, new_rot, motion.frame_time_s, None, None)
