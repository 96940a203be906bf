"""A response as something to draw: per-frame world geometry in plain numpy, shared by the browser
viewer and the plots (one place decides what a picture shows).

Everything is computed from the response's own output motion with :mod:`anticipax.kinematics`, so
what is drawn is what was saved. Times are the clip's clock (s), positions world metres (Y up).
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..kinematics import (com_ground, end_site_positions, fk_transforms, foot_contact_points,
                          signed_distance_to_support, support_from_soles)
from ..metrics import sole_contacts, summary
from ..quaternion import angle_between
from ..dynamics.transition import SimulatedResponse
from ..respond import played_clip
from ..rig import helper_joints
from ..body import body_capsules, capsule_segments
from ..threat import threat_position

__all__ = ["Phase", "Scene", "make_scene", "motion_scene", "phases", "convex_hull"]

# A scene's arrays, each piece one compiled program: run one operation at a time outside jit,
# every operation would compile a program of its own (about 150 for the demo's three scenes, 30 ms
# apiece on 2 cores, each new process again)
_capsules = eqx.filter_jit(capsule_segments)
_radii = eqx.filter_jit(lambda character: body_capsules(character)[1])
_played = eqx.filter_jit(played_clip)
_offsets_deg = jax.jit(lambda a, b: jnp.degrees(angle_between(a, b)))
_ball_path = eqx.filter_jit(threat_position)


@eqx.filter_jit
def _support_sdf(com_xz, soles, planted):
    return signed_distance_to_support(com_xz, support_from_soles(soles, planted))


@dataclasses.dataclass(frozen=True)
class Phase:
    """A named stretch of the response on the clip's clock (``start_s == end_s`` for an instant)."""

    name: str
    start_s: float
    end_s: float


def phases(timeline) -> list[Phase]:
    """The phases to show for a timeline: appearance, startle (to the startle pose), sustained (to
    contact: the pose is reached at ``sustain_s`` and held), contact, hold, recovery (a miss has
    only its appearance).

    Arguments:
        timeline: a :class:`~anticipax.Timeline`.

    Returns:
        A list of :class:`Phase` (name, start, end).
    """
    tl = {k: float(getattr(timeline, k)) for k in ("appear_s", "startle_s", "sustain_s", "contact_s",
                                                     "release_s", "end_s")}
    out = [Phase("appearance", tl["appear_s"], tl["appear_s"])]
    if not bool(timeline.active):
        return out
    start = tl["appear_s"]
    if bool(timeline.startle_on):
        out.append(Phase("startle", start, tl["startle_s"]))
        start = tl["startle_s"]
    out += [Phase("sustained", start, max(start, tl["contact_s"])),
            Phase("contact", tl["contact_s"], tl["contact_s"]),
            Phase("hold", tl["contact_s"], tl["release_s"]),
            Phase("recovery", tl["release_s"], tl["end_s"])]
    return out


def convex_hull(points: np.ndarray) -> np.ndarray:
    """Convex hull of 2-D points ``(N, 2)``, counter-clockwise, without repeats (Andrew's monotone
    chain); fewer than three distinct points come back as they are.

    Arguments:
        points: 2-D points ``(N, 2)``.

    Returns:
        The hull's vertices ``(H, 2)``, counter-clockwise.
    """
    pts = np.unique(np.asarray(points, float), axis=0)
    if len(pts) < 3:
        return pts
    cross = lambda o, a, b: (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])
    lower, upper = [], []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    for p in pts[::-1]:
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    return np.asarray(lower[:-1] + upper[:-1])


@dataclasses.dataclass(frozen=True)
class Scene:
    """One response, frame by frame (``T`` frames of the whole output motion).

    ``joints (T, J, 3)`` and ``end_sites (T, E, 3)`` with ``parents (J,)`` and ``end_parents (E,)``;
    ``bone_drawn (J,)`` and ``end_drawn (E,)`` mark the bones drawn (from the parent to the joint or
    end site: not the root's, nor those of helper joints above the pelvis, such as a root at the
    floor); ``pelvis`` is the pelvis joint's index;
    ``capsules (T, C, 2, 3)`` with ``radii (C,)`` and ``sides (C,)`` (0 left, 1 right, -1 middle);
    ``ball (T, 3)`` (NaN while the object is not in flight), ``ball_radius``, ``after_contact (T,)``;
    ``floor_m`` the ground height under the feet, ``com (T, 2)`` the projected COM as ``(x, z)``,
    ``hulls`` the support polygon of every frame, ``margin_m (T,)`` (NaN where no foot bears weight), ``planted (T, 2)``; ``offsets_deg (T, J)``
    each joint's rotation away from the clip and ``ghost (T, C, 2, 3)`` the clip's own capsules
    (both None without the clip); ``key`` marks each frame
    ``0`` clip, ``1`` interpolated (inside the response), ``2`` the pose at impact.
    """

    label: str
    character: str
    names: tuple[str, ...]
    times_s: np.ndarray
    joints: np.ndarray
    parents: np.ndarray
    end_sites: np.ndarray
    end_parents: np.ndarray
    bone_drawn: np.ndarray
    end_drawn: np.ndarray
    pelvis: int
    capsules: np.ndarray
    radii: np.ndarray
    sides: np.ndarray
    ball: np.ndarray
    ball_radius: float
    after_contact: np.ndarray
    floor_m: float
    com: np.ndarray
    hulls: list
    margin_m: np.ndarray
    planted: np.ndarray
    offsets_deg: np.ndarray | None
    ghost: np.ndarray | None
    key: np.ndarray
    phases: list
    hit: bool
    metrics: dict

    @property
    def num_frames(self) -> int:
        return len(self.times_s)

    @property
    def stature_m(self) -> float:
        """Height of the highest joint over the floor in the whole motion."""
        return float(np.max(self.joints[..., 1]) - self.floor_m)

    @property
    def impact_frame(self) -> int | None:
        k = np.flatnonzero(self.key == 2)
        return int(k[0]) if k.size else None


def drawn_bones(character) -> tuple[np.ndarray, np.ndarray]:
    """``(bone_drawn (J,), end_drawn (E,))``: whether the bone from each joint's (end site's)
    parent to it is drawn: not the root's, nor any hanging from a helper joint above the pelvis
    (:func:`~anticipax._src.rig.helper_joints`)."""
    parents = np.asarray(character.skeleton.parents)
    helpers = sorted(helper_joints(parents, character.rig.pelvis))
    end_parents = np.asarray(character.skeleton.end_site_parents, int)
    return (parents >= 0) & ~np.isin(parents, helpers), ~np.isin(end_parents, helpers)


def _sides(character) -> np.ndarray:
    rig = character.rig
    chains = [(rig.upper_arms[s], rig.forearms[s], rig.hands[s], rig.thighs[s], rig.shins[s], rig.feet[s])
              for s in range(2)]
    ends, _, _ = eqx.filter_eval_shape(body_capsules, character)  # the structure only
    return np.asarray([next((s for s in range(2) if e[0][0] in chains[s]), -1) for e in ends])


def _ball(threat, times, tl, joints, floor, path=None) -> tuple[np.ndarray, np.ndarray]:
    """The object while it flies (on the threat's path, or on ``path``): from its appearance until
    it is as far from the body as it started, or goes below the ground, or the clip ends."""
    ball = np.array(_ball_path(threat, times) if path is None else path, float)
    appear = float(tl.appear_s)
    centre = joints.mean(axis=1)
    dist = np.linalg.norm(ball - centre, axis=-1)
    start = dist[np.argmin(np.abs(times - appear))]
    flying = times >= appear - 1e-9
    gone = flying & (((dist > start + 1e-6) & (times > appear + 0.1)) | (ball[:, 1] < floor - 0.05))
    if gone.any():
        flying &= times < times[np.argmax(gone)]
    ball[~flying] = np.nan
    after = bool(tl.active) & (times > float(tl.contact_s))
    return ball, after


def _one_dtype(tree):
    """Floating arrays in this session's default precision (an archive written in float32 drawn in
    a float64 session, or the other way round)."""
    dtype = jax.dtypes.canonicalize_dtype(jnp.float64)
    cast = lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) and x.dtype != dtype else x
    return jax.tree_util.tree_map(cast, tree)


def played(clip, end_s, delay_s, shift_m):
    """The clip as a response plays it (:func:`~anticipax._src.respond.played_clip`), in this
    session's default precision: what a scene's offsets and ghost are measured against."""
    return _played(*_one_dtype((clip, jnp.asarray(end_s), jnp.asarray(delay_s), jnp.asarray(shift_m))))


def make_scene(character, response, clip=None, label: str = "") -> Scene:
    """The scene of one (unbatched) response; ``clip``, the motion it was made from, adds the
    per-joint offsets and the clip's own bodies (drawn as a ghost). A
    :class:`~anticipax.dynamics.SimulatedResponse` is drawn with its simulated motion and ball.

    Arguments:
        character: the character.
        response: one :class:`~anticipax.Response` or :class:`~anticipax.dynamics.SimulatedResponse`.
        clip: the clip it was made on (adds the per-joint offsets and the ghost), or None.
        label: the scene's title.

    Returns:
        The :class:`Scene`: what is drawn, frame by frame.
    """
    motion, ball = response.motion, None
    if isinstance(response, SimulatedResponse):  # the kinematic response's timeline, the simulated ball
        response, ball = response.kinematic, response.ball_m
    if np.ndim(response.window_start) != 0:
        raise ValueError("make_scene: one response at a time (this one is batched)")
    if clip is not None:  # compared frame by frame with the clip as the response plays it
        clip = played(clip, response.timeline.end_s, response.resume_delay_s, response.root_shift_m)
    return motion_scene(character, motion, response.threat, response.timeline, response.window_start,
                        response.planted, response.metrics, clip=clip, label=label, ball_m=ball)


def motion_scene(character, motion, threat, timeline, window_start, planted, metrics, clip=None,
                 label: str = "", ball_m=None) -> Scene:
    """The scene of a whole output motion and what the response kept of it: the pieces of a
    :class:`~anticipax.Response` that a picture needs (a dataset sample has these and no more).

    Arguments:
        character: the character.
        motion: the whole output motion (the clip with the response in it).
        threat: the :class:`~anticipax.Threat`.
        timeline: the response's :class:`~anticipax.Timeline`.
        window_start: the response window's first frame.
        planted: ``(W,)`` the window's frames where the response holds both feet.
        metrics: the response's :class:`~anticipax.metrics.Metrics`.
        clip: the clip it was made on (adds the per-joint offsets and the ghost), or None.
        label: the scene's title.
        ball_m: the object's path ``(T, 3)`` (a simulated one), or None: the threat's.

    Returns:
        The :class:`Scene`.
    """
    if motion.rotations.shape[-2] != character.num_joints:
        raise ValueError(f"make_scene: the response has {motion.rotations.shape[-2]} joints, the character "
                         f"{character.name!r} {character.num_joints}: not the character it was made with")
    character, m, threat, tl, clip = _one_dtype((character, motion, threat, timeline, clip))
    T, dt = m.num_frames, m.frame_time_s
    times = np.arange(T) * dt
    q, p = fk_transforms(character, m)
    joints = np.asarray(p, float)
    ends = np.asarray(end_site_positions(character, m), float)
    caps = np.asarray(_capsules(character, q, p), float)
    radii = _radii(character)

    soles = np.asarray(foot_contact_points(character, m), float)  # (T, 2, P, 3)
    floor, on_ground = sole_contacts(soles)  # a foot outside the response bears weight where it touches
    planted_feet = on_ground.any(axis=-1)
    w0, held = int(window_start), np.asarray(planted, bool)
    planted_feet[w0:w0 + len(held)][held] = True  # the response holds both feet there
    sdf = np.asarray(_support_sdf(com_ground(character, m), soles, planted_feet))
    margin = np.where(np.isfinite(sdf), -sdf, np.nan)
    ground = soles[..., [0, 2]]
    hulls = [convex_hull(ground[t][planted_feet[t]].reshape(-1, 2)) for t in range(T)]

    key = np.zeros(T, np.int8)
    if bool(tl.active):
        key[(times > float(tl.appear_s)) & (times < float(tl.end_s))] = 1
        key[int(np.argmin(np.abs(times - float(tl.contact_s))))] = 2
    offsets = ghost = None
    if clip is not None:
        if clip.rotations.shape != m.rotations.shape:
            raise ValueError(f"make_scene: the clip has shape {tuple(clip.rotations.shape)}, the response "
                             f"{tuple(m.rotations.shape)}: not the clip it was made from")
        offsets = np.asarray(_offsets_deg(m.rotations, clip.rotations), float)
        ghost = np.asarray(_capsules(character, *fk_transforms(character, clip)), float)
    ball, after = _ball(threat, times, tl, joints, floor, ball_m)
    parents = np.asarray(character.skeleton.parents)
    end_parents = np.asarray(character.skeleton.end_site_parents, int)
    bone_drawn, end_drawn = drawn_bones(character)
    return Scene(
        label=label, character=character.name, names=tuple(character.joint_names), times_s=times,
        joints=joints, parents=parents, end_sites=ends, end_parents=end_parents, bone_drawn=bone_drawn,
        end_drawn=end_drawn, pelvis=int(character.rig.pelvis), capsules=caps, radii=np.asarray(radii),
        sides=_sides(character), ball=ball, ball_radius=float(threat.radius_m), after_contact=after,
        floor_m=floor, com=np.asarray(com_ground(character, m), float), hulls=hulls, margin_m=margin,
        planted=planted_feet, offsets_deg=offsets, ghost=ghost, key=key, phases=phases(tl), hit=bool(tl.active),
        metrics=summary(metrics))
