"""Assertions for your own test suites: is a motion balanced, are its feet planted, does it stay
inside the joint limits, is it smooth, are gradients finite. Each takes a character and a
:class:`~anticipax.Motion` or a :class:`~anticipax.Response` (its motion; ``assert_balanced`` then
checks the frames the response holds both feet), computes what it checks from the motion with
:mod:`anticipax.kinematics`, and fails with an ``AssertionError`` that says which frame, which
joint or foot, and by how much::

    from anticipax.testing import assert_balanced, assert_feet_planted, assert_smooth

    def test_my_response(anticipax_default):          # fixture from the anticipax pytest plugin
        character, clip = anticipax_default
        r = ax.respond(character, ax.cycle(clip, 3.0), threat)
        assert_balanced(character, r)
        assert_feet_planted(character, r, tol_cm=1.0)
        assert_smooth(character, r, max_speed_rps=30.0)

Installing anticipax registers a pytest plugin with the fixtures ``anticipax_default`` (the
embedded humanoid3d character and walk clip), ``anticipax_character`` and ``anticipax_clip``.
"""

from __future__ import annotations

import functools

import numpy as np

from .kinematics import com_ground, foot_contact_points, signed_distance_to_support, support_from_soles
from .limits import limit_excess, with_clip_range
from .metrics import CONTACT_HEIGHT_M, sole_contacts
from .quaternion import angle_between, identity

__all__ = ["assert_balanced", "assert_feet_planted", "assert_within_limits", "assert_smooth",
           "assert_finite_gradients"]


@functools.cache
def _compiled_limit_excess():
    import jax

    return jax.jit(jax.vmap(limit_excess, in_axes=(None, 0, 0)))


def _frame_limit_excess(character, reference, rotations):
    """:func:`~anticipax.rules.limit_excess` frame by frame, one compiled program for every call
    (the character is an argument, not a closure)."""
    return _compiled_limit_excess()(character, reference, rotations)


def _motion(obj):
    """``(motion, response or None)`` of a Motion or a Response (one, not a batch)."""
    motion = getattr(obj, "motion", None)
    if motion is not None and hasattr(obj, "window_start"):
        if np.ndim(obj.window_start) != 0:
            raise ValueError("anticipax.testing: one response at a time (this one is batched; index it first)")
        return motion, obj
    if not hasattr(obj, "rotations") or not hasattr(obj, "frame_time_s"):
        raise TypeError(f"anticipax.testing: expected an anticipax Motion or Response, got {type(obj).__name__}")
    if np.ndim(obj.rotations) != 3:
        raise ValueError("anticipax.testing: one motion at a time (rotations must be (T, J, 4))")
    return obj, None


def _frames(selected, T) -> np.ndarray:
    if selected is None:
        return np.arange(T)
    idx = np.arange(T)[np.asarray(selected)] if np.asarray(selected).dtype == bool else np.asarray(selected, int)
    if idx.size and (idx.min() < -T or idx.max() >= T):
        raise ValueError(f"anticipax.testing: frames must lie in 0..{T - 1}")
    return np.sort(idx % T)


def _pairs(frames, T) -> np.ndarray:
    """Mask ``(T-1,)`` of the consecutive pairs ``(k, k+1)`` with both frames selected."""
    sel = np.zeros(T, bool)
    sel[_frames(frames, T)] = True
    return sel[:-1] & sel[1:]


def _list(frames, limit=8) -> str:
    frames = list(frames)
    more = f" and {len(frames) - limit} more" if len(frames) > limit else ""
    return ", ".join(map(str, frames[:limit])) + more


def _t(motion, k) -> str:
    return f"{k * motion.frame_time_s:.3f} s"


def assert_balanced(character, motion_or_response, frames=None, min_margin_m: float = 0.0) -> None:
    """The projected COM lies inside the support polygon (of the feet on the ground, within
    :data:`~anticipax.metrics.CONTACT_HEIGHT_M`) by at least ``min_margin_m`` in ``frames``
    (indices or a mask; default: every frame of a motion, and the frames where a response holds
    both feet). Frames where no foot is on the ground fail.

    Arguments:
        character: the character.
        motion_or_response: a :class:`~anticipax.Motion` or one :class:`~anticipax.Response`.
        frames: the frames to check (default: all, or the frames a response holds both feet).
        min_margin_m: the smallest margin allowed, metres.

    Returns:
        None; raises ``AssertionError`` naming the frame and the margin.
    """
    motion, response = _motion(motion_or_response)
    T = motion.num_frames
    soles = np.asarray(foot_contact_points(character, motion))  # (T, 2, P, 3)
    down = sole_contacts(soles)[1].any(axis=-1)  # (T, 2)
    if frames is None and response is not None:
        held = np.zeros(T, bool)
        w0, held_w = int(response.window_start), np.asarray(response.planted, bool)
        held[w0:w0 + len(held_w)] = held_w
        down[held] = True
        frames = held
    idx = _frames(frames, T)
    if idx.size == 0:
        raise AssertionError("assert_balanced: no frames to check (the response holds the feet in none)")
    sdf = np.asarray(signed_distance_to_support(com_ground(character, motion), support_from_soles(soles, down)))
    margin = np.where(np.isfinite(sdf), -sdf, -np.inf)[idx]
    bad = idx[margin < min_margin_m]
    if bad.size:
        k = int(idx[np.argmin(margin)])
        m = float(-sdf[k]) if np.isfinite(sdf[k]) else -np.inf
        where = ("no foot is on the ground" if not np.isfinite(m) else
                 f"the projected COM is {abs(m) * 100:.1f} cm {'outside' if m < 0 else 'inside'} the support polygon")
        raise AssertionError(f"assert_balanced: {bad.size} of {idx.size} frames below a margin of "
                             f"{min_margin_m * 100:.1f} cm; worst frame {k} ({_t(motion, k)}): {where}; "
                             f"frames {_list(bad)}")


def _window(response, T):
    """The frames a response made (those of its window it changes), as a mask."""
    mask = np.zeros(T, bool)
    w0, engaged = int(response.window_start), np.asarray(response.weights.engaged, bool)
    mask[w0:w0 + len(engaged)] = engaged
    return mask


def assert_feet_planted(character, motion_or_response, tol_cm: float = 1.0, frames=None,
                        height_m: float | None = None) -> None:
    """A sole point on the ground (within :data:`~anticipax.metrics.CONTACT_HEIGHT_M` of the
    floor in two consecutive frames) moves horizontally by at most ``tol_cm`` between them (a foot
    rolling onto its toes keeps its toes still). ``frames`` default: every frame of a motion, the
    frames a response changes; ``height_m`` default
    :data:`~anticipax.metrics.CONTACT_HEIGHT_M`.

    Arguments:
        character: the character.
        motion_or_response: a :class:`~anticipax.Motion` or one :class:`~anticipax.Response`.
        tol_cm: the most a foot on the ground may slide between frames, centimetres.
        frames: the frames to check.
        height_m: the height under which a sole point is on the ground.

    Returns:
        None; raises ``AssertionError`` naming the frame, the foot and the slide.
    """
    motion, response = _motion(motion_or_response)
    T = motion.num_frames
    if frames is None and response is not None:
        frames = _window(response, T)
    soles = np.asarray(foot_contact_points(character, motion))  # (T, 2, P, 3)
    _, down = sole_contacts(soles, CONTACT_HEIGHT_M if height_m is None else height_m)  # (T, 2, P)
    step = np.linalg.norm(np.diff(soles[..., [0, 2]], axis=0), axis=-1) * 100.0  # (T-1, 2, P) cm
    keep = _pairs(frames, T)
    slide = np.where(down[1:] & down[:-1] & keep[:, None, None], step, 0.0).max(axis=-1)  # (T-1, 2)
    if slide.max(initial=0.0) > tol_cm:
        k, s = np.unravel_index(np.argmax(slide), slide.shape)
        names = ("left", "right")
        n = int(np.sum(slide > tol_cm))
        raise AssertionError(f"assert_feet_planted: the {names[s]} foot slides {slide[k, s]:.2f} cm between frames "
                             f"{k} and {k + 1} ({_t(motion, k)}) while on the ground (allowed {tol_cm:.2f} cm); "
                             f"{n} such step{'s' if n != 1 else ''}")


def assert_within_limits(character, motion_or_response, tol_rad: float = 1e-6, reference=None, frames=None) -> None:
    """Every limited joint's rotation lies inside the character's limits (widened to include
    ``reference``, a motion of the same frames such as the clip a response was made from, frame by
    frame and by its whole range of motion: its own poses never count as past a limit; without
    one, widened only to include the rest pose), to ``tol_rad``.

    Arguments:
        character: the character.
        motion_or_response: a :class:`~anticipax.Motion` or one :class:`~anticipax.Response`.
        tol_rad: the excess allowed, radians.
        reference: the rotations the limits are widened to include (default the clip's).
        frames: the frames to check.

    Returns:
        None; raises ``AssertionError`` naming the frame, the joint and the excess.
    """
    import jax.numpy as jnp

    motion, _ = _motion(motion_or_response)
    rot = jnp.asarray(motion.rotations)  # a clip's numpy float64 in a float32 session too
    if reference is None:
        ref = identity(rot.shape[:-1], rot.dtype)
    else:
        ref = getattr(reference, "rotations", reference)
        if np.shape(ref) != np.shape(rot):
            raise ValueError(f"assert_within_limits: reference rotations have shape {np.shape(ref)}, "
                             f"the motion {np.shape(rot)}")
        character = with_clip_range(character, jnp.asarray(ref, rot.dtype))  # and the clip's own range
    excess = np.asarray(_frame_limit_excess(character, ref, rot)).max(axis=-1)  # (T, J)
    limited = np.asarray([t in ("ball", "hinge") for t in character.skeleton.joint_types])
    excess = np.where(limited[None], excess, 0.0)
    idx = _frames(frames, motion.num_frames)
    sub = excess[idx]
    if sub.max(initial=0.0) > tol_rad:
        i, j = np.unravel_index(np.argmax(sub), sub.shape)
        k = int(idx[i])
        n = int(np.sum(np.any(sub > tol_rad, axis=1)))
        raise AssertionError(f"assert_within_limits: joint {character.joint_names[j]!r} ({j}) is {sub[i, j]:.3f} rad "
                             f"({np.degrees(sub[i, j]):.1f} deg) past its limits at frame {k} ({_t(motion, k)}); "
                             f"{n} frame{'s' if n != 1 else ''} past a limit")


def assert_smooth(character, motion_or_response, max_speed_rps: float = 30.0, frames=None) -> None:
    """No joint turns faster than ``max_speed_rps`` (local rotation, between consecutive frames):
    a jump of a frame or two shows up as a speed no body reaches. ``frames`` default: every frame
    of a motion, the frames a response changes.

    Arguments:
        character: the character.
        motion_or_response: a :class:`~anticipax.Motion` or one :class:`~anticipax.Response`.
        max_speed_rps: the fastest a joint may turn, rad/s.
        frames: the frames to check.

    Returns:
        None; raises ``AssertionError`` naming the frame, the joint and the speed.
    """
    motion, response = _motion(motion_or_response)
    rot = motion.rotations
    speed = np.asarray(angle_between(rot[:-1], rot[1:])) / motion.frame_time_s  # (T-1, J)
    T = motion.num_frames
    if frames is None and response is not None:
        frames = _window(response, T)
    speed = np.where(_pairs(frames, T)[:, None], speed, 0.0)
    if speed.max(initial=0.0) > max_speed_rps:
        k, j = np.unravel_index(np.argmax(speed), speed.shape)
        raise AssertionError(f"assert_smooth: joint {character.joint_names[j]!r} ({j}) turns "
                             f"{speed[k, j] * motion.frame_time_s:.3f} rad between frames {k} and {k + 1} "
                             f"({_t(motion, k)}): {speed[k, j]:.1f} rad/s, allowed {max_speed_rps:.1f} rad/s")


def assert_finite_gradients(fn, *args, argnums=0) -> None:
    """``jax.grad(fn)`` (``fn`` returning a scalar) is finite for every leaf of the arguments in
    ``argnums``; a failure names the leaf (``args[0].hold_s``) and how many entries are NaN or
    infinite.

    Arguments:
        fn: a function returning a scalar.
        *args: its arguments.
        argnums: which arguments to differentiate.

    Returns:
        None; raises ``AssertionError`` naming the leaf that is not finite.
    """
    import jax

    nums = (argnums,) if isinstance(argnums, int) else tuple(argnums)
    out = jax.eval_shape(fn, *args)
    if getattr(out, "shape", None) != ():
        raise ValueError(f"assert_finite_gradients: fn must return a scalar; it returns shape {getattr(out, 'shape', out)}")
    grads = jax.grad(fn, argnums=nums)(*args)
    bad = []
    for n, g in zip(nums, grads):
        for path, leaf in jax.tree_util.tree_flatten_with_path(g)[0]:
            a = np.asarray(leaf)
            if not np.all(np.isfinite(a)):
                name = f"args[{n}]" + jax.tree_util.keystr(path)
                bad.append(f"{name}: {int(np.sum(~np.isfinite(a)))} of {a.size} not finite")
    if bad:
        raise AssertionError("assert_finite_gradients: " + "; ".join(bad))
