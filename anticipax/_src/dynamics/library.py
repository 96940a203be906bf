"""A motion library to return to after an impact (Zordan, Majkowska, Chiu and Fast 2005, "Dynamic
response for motion capture animation", section 4: the search for the clip and frame that best
continue the simulated motion).

:class:`MotionLibrary` holds clips of one character, resampled to one frame time and stacked
(shorter clips padded with their last frame), and a feature index of every frame built once: the
pelvis's height, the root's rotation with its heading factored out, every joint's local rotation,
the pelvis's velocity in its heading frame and every joint's local angular velocity. The clips are
held with the body's placement on the root (:func:`~anticipax.fold_to_root`), so that the root
turns with the pelvis on every rig.
:meth:`MotionLibrary.match` finds the frame nearest a simulated state: a sum of squared rotation
angles (radians), height differences in units of :data:`HEIGHT_SCALE_M` and velocity differences
as the pose differences they make over ``velocity_s`` seconds. Heading and ground position play no
part: the match is turned and moved onto the body it continues. Pure JAX: the library is an
argument of the programs that search it (a new library of the same shape does not recompile), and
the search runs under ``vmap`` over responses.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from .. import quaternion as quat
from ..data import default_clips, load_default, pybullet_data_path
from ..motion import Motion, Pose, cycle, fold_to_root, on_frames, placement_chain, sample
from .physics import local_rates

__all__ = ["MotionLibrary", "Match", "embedded_clip", "heading", "yaw_rotation", "HEIGHT_SCALE_M", "DEFAULT_VELOCITY_S"]

#: a root height difference of this many metres costs as much as one radian of rotation
HEIGHT_SCALE_M = 0.1
#: a velocity difference costs the pose difference it makes over this many seconds
DEFAULT_VELOCITY_S = 0.1
#: library frames whose costs differ by less than this (relative) tie in a search: a cycle's
#: repeated frames differ by rounding alone (1e-14 relative in float64 between the dataset's
#: batched search and a single response's), float32's rounding is about 1e-7
TIE = 1e-6


def heading(q):
    """The heading of rotations ``q (..., 4)``: the angle about +Y of their twist about +Y (the
    swing-twist decomposition; defined for every rotation but a half turn about a horizontal axis,
    so a body lying on its back or front has a heading as well as a standing one)."""
    return 2.0 * jnp.arctan2(q[..., 2], q[..., 0])


def yaw_rotation(angle):
    """Rotations ``(..., 4)`` by ``angle (...)`` radians about +Y."""
    angle = jnp.asarray(angle)
    up = jnp.broadcast_to(jnp.asarray([0.0, 1.0, 0.0], angle.dtype), angle.shape + (3,))
    return quat.from_axis_angle(up, angle)


def pelvis_from_root(root_rotations, root, pelvis_offset):
    """Where the pelvis is ``(..., 3)``, for roots at ``root (..., 3)`` turned by ``root_rotations
    (..., 4)``, in a clip with the placement on the root (:func:`~anticipax.fold_to_root`): the root
    plus ``pelvis_offset`` turned by it (None: the pelvis is the root)."""
    if pelvis_offset is None:
        return root
    return root + quat.rotate(root_rotations, jnp.broadcast_to(pelvis_offset, root.shape))


def root_from_pelvis(root_rotations, pelvis, pelvis_offset):
    """The inverse of :func:`pelvis_from_root`: where the roots are for the pelvis at ``pelvis``."""
    if pelvis_offset is None:
        return pelvis
    return pelvis - quat.rotate(root_rotations, jnp.broadcast_to(pelvis_offset, pelvis.shape))


def _features(rotations, root, previous_rotations, previous_root, dt, pelvis_offset=None):
    """Heading-free rotations ``(..., J, 4)`` (the root's heading removed), pelvis heights ``(...)``,
    pelvis velocities in the heading frame ``(..., 3)`` and local angular velocities ``(..., J, 3)``
    of poses reached from the previous ones in ``dt`` seconds (the pelvis sits ``pelvis_offset``
    from the root, in its frame)."""
    h = heading(rotations[..., 0, :])
    unturn = yaw_rotation(-h)
    free = rotations.at[..., 0, :].set(quat.multiply(unturn, rotations[..., 0, :]))
    at = pelvis_from_root(rotations[..., 0, :], root, pelvis_offset)
    before = pelvis_from_root(previous_rotations[..., 0, :], previous_root, pelvis_offset)
    velocity = quat.rotate(unturn, (at - before) / dt)
    rates = local_rates(previous_rotations, rotations, dt)
    return free, at[..., 1], velocity, rates


def embedded_clip(name: str, cycle_s: float = 4.0) -> Motion:
    """The embedded humanoid3d clip ``name`` (:func:`~anticipax.default_clips`), repeated to
    ``cycle_s`` seconds where its file marks it as looping (``"Loop": "wrap"``: the walk, the run),
    so that every frame of a cycle has a continuation to return into."""
    known = default_clips()
    if name not in known:
        raise ValueError(f"no humanoid3d clip named {name!r}; pybullet_data has {', '.join(known)}")
    motion = load_default(name)[1]
    with open(os.path.join(pybullet_data_path(), "data", "motions", f"humanoid3d_{name}.txt")) as f:
        loops = json.load(f).get("Loop") == "wrap"
    return cycle(motion, cycle_s) if loops and motion.duration_s < cycle_s else motion


class Match(eqx.Module):
    """The library frame nearest a state: ``clip`` (index into :attr:`MotionLibrary.names`),
    ``frame`` (the clip's frame at the library's frame time), ``cost`` (the feature distance,
    rad^2), and ``yaw_rad``, the turn about +Y that takes the clip's heading at that frame to the
    state's."""

    clip: Int[Array, ""]
    frame: Int[Array, ""]
    cost: Float[Array, ""]
    yaw_rad: Float[Array, ""]


class MotionLibrary(eqx.Module):
    """Clips of one character to return to after an impact, with a feature index of their frames.

    Build it with :meth:`from_clips` (any clips of the character: its BVH files, the embedded
    DeepMimic clips) or :meth:`embedded` (the humanoid3d clips shipped with pybullet). The clips
    are held as the simulation's model takes them, with the body's placement on the root
    (:func:`~anticipax.fold_to_root`: the same world poses, with no position channels
    below the root). Arrays:
    ``rotations (C, T, J, 4)`` and ``root_positions (C, T, 3)`` at ``frame_time_s`` (a clip shorter
    than the longest holds its last frame); ``lengths (C,)`` frames per clip; the index:
    ``free_rotations (C, T, J, 4)`` (the root's heading removed), ``heights (C, T)`` (the
    pelvis's), ``root_velocities (C, T, 3)`` (the pelvis's, m/s, heading frame) and
    ``rates (C, T, J, 3)`` (rad/s, each joint's frame); ``velocity_s`` weighs velocities against
    poses (:data:`DEFAULT_VELOCITY_S`); ``pelvis_offset_m (3,)``, where the pelvis sits in the
    root's frame for a pelvis below the root (:func:`~anticipax.placement_chain`; None where the
    pelvis is the root).
    ``names`` and ``frame_time_s`` are static.
    """

    rotations: Float[Array, "C T J 4"]
    root_positions: Float[Array, "C T 3"]
    lengths: Int[Array, " C"]
    free_rotations: Float[Array, "C T J 4"]
    heights: Float[Array, "C T"]
    root_velocities: Float[Array, "C T 3"]
    rates: Float[Array, "C T J 3"]
    velocity_s: Float[Array, ""]
    names: tuple[str, ...] = eqx.field(static=True)
    frame_time_s: float = eqx.field(static=True)
    pelvis_offset_m: Float[Array, "3"] | None = None

    @classmethod
    def from_clips(cls, character, clips: Mapping[str, Motion], *, frame_time_s: float | None = None,
                   velocity_s: float = DEFAULT_VELOCITY_S) -> "MotionLibrary":
        """A library of ``clips`` (name to :class:`~anticipax.Motion`) of ``character``.

        Arguments:
            character: the character every clip animates (its joint count is checked).
            clips: the clips by name, in the order the library numbers them.
            frame_time_s: the library's frame time (default: the first clip's); clips at
                another rate are resampled (root lerped, rotations slerped).
            velocity_s: seconds over which a velocity difference counts as a pose difference.

        Returns:
            The :class:`MotionLibrary`. Pure JAX: the clips may be traced values.
        """
        if not isinstance(clips, Mapping) or not clips:
            raise ValueError("MotionLibrary: clips must be a non-empty mapping of names to Motions")
        J = character.skeleton.num_joints
        for name, clip in clips.items():
            if not isinstance(name, str) or not name:
                raise ValueError(f"MotionLibrary: clip names must be non-empty strings; got {name!r}")
            if not isinstance(clip, Motion):
                raise ValueError(f"MotionLibrary: clip {name!r} must be a Motion; got {type(clip).__name__}")
            if clip.num_joints != J:
                raise ValueError(f"MotionLibrary: clip {name!r} has {clip.num_joints} joints; the character has {J}")
            if clip.num_frames < 2:
                raise ValueError(f"MotionLibrary: clip {name!r} has {clip.num_frames} frame(s); a clip to return "
                                 "to needs at least 2")
        ft = float(next(iter(clips.values())).frame_time_s if frame_time_s is None else frame_time_s)
        if not (math.isfinite(ft) and ft > 0):
            raise ValueError(f"MotionLibrary: frame_time_s must be a positive number of seconds; got {frame_time_s!r}")
        if not (isinstance(velocity_s, (int, float)) and math.isfinite(velocity_s) and velocity_s >= 0):
            raise ValueError(f"MotionLibrary: velocity_s must be a number of seconds >= 0; got {velocity_s!r}")
        dtype = jnp.result_type(*[c.rotations for c in clips.values()])
        # frames at the library's rate: the same frames where the rate is the clip's own
        lengths = [c.num_frames if abs(c.frame_time_s - ft) <= 1e-9 * ft
                   else int(math.floor(c.duration_s / ft + 1e-9)) + 1 for c in clips.values()]
        T = max(lengths)
        rot, root = [], []
        for clip, n in zip(clips.values(), lengths):
            clip = fold_to_root(character, clip)  # (the model's form: the placement on the root)
            if n == clip.num_frames and abs(clip.frame_time_s - ft) <= 1e-9 * ft:
                r, p = jnp.asarray(clip.rotations, dtype), jnp.asarray(clip.root_positions, dtype)
            else:
                pose = sample(clip, jnp.arange(n, dtype=dtype) * ft)
                r, p = pose.rotations.astype(dtype), pose.root_position.astype(dtype)
            pad = T - n
            rot.append(jnp.concatenate([r, jnp.broadcast_to(r[-1:], (pad,) + r.shape[1:])], 0))
            root.append(jnp.concatenate([p, jnp.broadcast_to(p[-1:], (pad, 3))], 0))
        rot, root = jnp.stack(rot), jnp.stack(root)
        # velocities: from the frame before (the first frame: to the one after, as if it came first)
        prev = jnp.concatenate([rot[:, :1], rot[:, :-1]], 1)
        prev_root = jnp.concatenate([2 * root[:, :1] - root[:, 1:2], root[:, :-1]], 1)
        prev = prev.at[:, 0].set(quat.multiply(rot[:, 0], quat.multiply(quat.conjugate(rot[:, 1]), rot[:, 0])))
        chain = placement_chain(character)
        offset = jnp.sum(jnp.asarray(character.skeleton.offsets_m, dtype)[np.asarray(chain)], axis=0) if chain else None
        free, heights, velocities, rates = _features(rot, root, prev, prev_root, ft, offset)
        return cls(rot, root, jnp.asarray(lengths, jnp.int32), free, heights, velocities, rates,
                   jnp.asarray(velocity_s, dtype), tuple(clips), ft, offset)

    @classmethod
    def embedded(cls, names=("walk", "run", "getup_faceup", "getup_facedown"), *, frame_time_s: float = 1.0 / 30.0,
                 cycle_s: float = 4.0, velocity_s: float = DEFAULT_VELOCITY_S) -> "MotionLibrary":
        """A library of the humanoid3d clips shipped with pybullet (:func:`~anticipax.default_clips`
        names them) for the embedded character (:func:`~anticipax.load_default`): by default a walk,
        a run and the two get-ups, at 30 Hz. Clips the files mark as looping (``"Loop": "wrap"``:
        the walk, the run) are repeated to ``cycle_s`` seconds, so that every frame of a cycle has a
        continuation to return into."""
        if not names:
            raise ValueError("MotionLibrary.embedded: name at least one clip")
        clips = {n: embedded_clip(n, cycle_s) for n in names}
        character = load_default(names[0])[0]
        return cls.from_clips(character, clips, frame_time_s=frame_time_s, velocity_s=velocity_s)

    @property
    def num_clips(self) -> int:
        return self.rotations.shape[-4]

    @property
    def num_joints(self) -> int:
        return self.rotations.shape[-2]

    def clip(self, name_or_index) -> Motion:
        """One clip of the library as a :class:`~anticipax.Motion` (at the library's frame time)."""
        i = self.names.index(name_or_index) if isinstance(name_or_index, str) else int(name_or_index)
        n = int(self.lengths[i])
        return Motion(self.root_positions[i, :n], self.rotations[i, :n], self.frame_time_s)

    def costs(self, previous: Pose, current: Pose, dt) -> Float[Array, "C T"]:
        """The feature distance of every library frame to the state that went from ``previous`` to
        ``current`` in ``dt`` seconds (rad^2; padded frames included: mask them with
        :meth:`frames_left`)."""
        free, height, velocity, rates = _features(current.rotations, current.root_position, previous.rotations,
                                                  previous.root_position, dt, self.pelvis_offset_m)
        lead = (None, None)  # the query against every clip and frame
        rot = quat.to_rotvec(quat.multiply(quat.conjugate(self.free_rotations), jnp.broadcast_to(free, self.free_rotations.shape)))
        pose = jnp.sum(rot * rot, (-1, -2))
        dh = (self.heights - height) / HEIGHT_SCALE_M
        dv = (self.root_velocities - velocity[lead]) * (self.velocity_s / HEIGHT_SCALE_M)
        dw = (self.rates - rates[lead]) * self.velocity_s
        return pose + dh * dh + jnp.sum(dv * dv, -1) + jnp.sum(dw * dw, (-1, -2))

    def frames_left(self) -> Float[Array, "C T"]:
        """Seconds of its clip left after each library frame (negative on padded frames)."""
        frame = jnp.arange(self.rotations.shape[-3], dtype=self.lengths.dtype)
        return (self.lengths[:, None] - 1 - frame[None, :]).astype(self.heights.dtype) * self.frame_time_s

    def match(self, previous: Pose, current: Pose, dt, *, min_left_s: float = 0.0) -> Match:
        """The library frame nearest the state that went from ``previous`` to ``current`` in ``dt``
        seconds, among the frames with at least ``min_left_s`` seconds of their clip after them
        (all frames where none has: the clips are too short). Frames within ``TIE`` (relative) of
        the best cost tie, and the first of them is taken (the earliest frame of the first clip: of
        a clip that repeats a cycle, the one with the most left to play), so that rounding does not
        choose among a repeated cycle's copies of a frame.

        Arguments:
            previous: the pose ``dt`` before (root position, local rotations).
            current: the pose now.
            dt: seconds between them.
            min_left_s: seconds of clip the match must leave to play (static).

        Returns:
            A :class:`Match`.
        """
        cost = self.costs(previous, current, dt)
        left = self.frames_left()
        ok = left >= min_left_s - 1e-9
        ok = jnp.where(jnp.any(ok), ok, left >= 0)
        masked = jnp.where(ok, cost, jnp.inf).reshape(-1)
        best = jnp.min(masked)
        flat = jnp.argmax(masked <= best + TIE * (1.0 + best)).astype(jnp.int32)
        T = self.rotations.shape[-3]
        c, f = flat // T, flat % T
        yaw = heading(current.rotations[0]) - heading(self.rotations[c, f, 0])
        return Match(c, f, cost[c, f], jnp.arctan2(jnp.sin(yaw), jnp.cos(yaw)))

    def sample(self, clip, t_s) -> Pose:
        """Clip ``clip``'s pose at times ``t_s`` (seconds from its first frame; interpolated, held at
        its ends)."""
        n = self.lengths[clip]
        f = jnp.clip(jnp.asarray(t_s, self.heights.dtype) / self.frame_time_s, 0.0, (n - 1).astype(self.heights.dtype))
        f = on_frames(f)  # a time on a frame is that frame, in every fused loop that computes it
        i0 = jnp.clip(jnp.floor(f).astype(jnp.int32), 0, jnp.maximum(n - 2, 0))
        i1 = jnp.minimum(i0 + 1, n - 1)
        u = f - i0.astype(f.dtype)
        r0, r1 = self.root_positions[clip, i0], self.root_positions[clip, i1]
        q0, q1 = self.rotations[clip, i0], self.rotations[clip, i1]
        return Pose(r0 + u[..., None] * (r1 - r0), quat.slerp(q0, q1, jnp.broadcast_to(u[..., None], q0.shape[:-1])))
