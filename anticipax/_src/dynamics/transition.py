"""From the kinematic response to physics and back to motion capture (Zordan, Majkowska, Chiu and
Fast 2005, "Dynamic response for motion capture animation").

:func:`simulate` starts the integrator ``lead_s`` before contact from the kinematic response's pose
and velocity, with the threat as a ball on its path. A first simulation, whose servos track the
kinematic response (the defence), runs through the impact to ``search_s`` after contact. Its state
there (pose and velocity, heading and ground position factored out) is searched for in a
:class:`~anticipax.MotionLibrary` (by default the clip alone) for the clip and frame to return to,
among the frames that leave the clip playing past the blend. A second simulation continues from
that state with servo targets that move from the simulated pose to the library clip, played on from
the frame found, by ``window_s`` after contact. There the library is searched again (a body that
fell is nearer a get-up than the walk it was tracking), and the motion blends from the simulation
(still running, its servos tracking the clip found) to that clip, turned to the body's heading and
moved to where it stands, over ``blend_s``. Pure JAX: ``vmap`` it over responses, differentiate it.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from .. import quaternion as quat
from ..character import strip_metadata
from ..kinematics import fk_transforms, foot_contact_points
from ..motion import Motion, Pose, fold_to_root, sample
from ..threat import threat_position, threat_velocity
from .library import Match, MotionLibrary, pelvis_from_root, root_from_pelvis, yaw_rotation
from .model import Model, make_model
from ..maths import lowest, smoothstep
from .physics import (Ball, SimParams, ground_points_at, hinge_angles, initial_state, joint_index_tables,
                      local_pose, local_rates, step)
from ..rig import needs_roles

__all__ = ["SimulatedResponse", "simulate", "pose_to_q", "pose_velocity"]


#: :func:`simulate`'s default timings (s): the lead before contact, the first simulation after it,
#: the hand-over to the library clip, and the blend to it.
LEAD_S, SEARCH_S, WINDOW_S, BLEND_S = 0.1, 0.2, 0.6, 0.4


class SimulatedResponse(eqx.Module):
    """A response with its impact simulated.

    ``motion``: the whole motion (clip, anticipation, impact and recovery, library clip), the
    clip's frames and rate, with the body's placement on the root and no position channels below
    it (:func:`~anticipax.fold_to_root`: the world poses of the clip's own form, for a rig
    whose hips hang below a ground-level root); ``kinematic``: the kinematic :class:`~anticipax.Response` it started
    from; ``start_frame``, ``search_frame`` (where the first simulation hands over to the second,
    searched for in the library), ``reentry_frame`` (where the blend to the library clip begins);
    ``tracked_clip`` and ``tracked_frame`` (the library clip, by its index in the library's
    ``names``, and its frame found at the search, which the second simulation tracks);
    ``library_clip`` and ``clip_frame`` (the clip and frame found at re-entry, which the motion
    blends to and plays on); frames of library clips are at the library's frame time;
    ``hit_time_s`` (``inf`` for a miss); ``impulse_ns (3,)`` the impulse the body gave the ball;
    ``ball_m (T, 3)`` the simulated ball per frame (the threat's path outside the simulation);
    ``simulated (T,)`` the frames the simulation drives (fully or in the blend); ``match_error``
    the re-entry search's feature distance (rad^2, :meth:`~anticipax.MotionLibrary.costs`).

    The simulated body on the ground (at the clip's floor, :func:`clip_floor`), up to the re-entry (from there the motion blends to the
    library clip; 0 for a miss): ``penetration_m``, the deepest any contact point went into the
    ground over the steps; per simulated frame (the first is the kinematic pose the simulation
    starts from), the feet's contact points in the
    ground (where the ground pushes them): ``foot_skate_cm``, the
    largest horizontal move of one between two frames it touches in, and ``steps``, how often a
    foot came down (none of its points touching, then one); ``fell``: the head went below half its
    height at the simulation's start.
    """

    motion: Motion
    kinematic: object
    start_frame: Int[Array, ""]
    search_frame: Int[Array, ""]
    reentry_frame: Int[Array, ""]
    tracked_clip: Int[Array, ""]
    tracked_frame: Int[Array, ""]
    library_clip: Int[Array, ""]
    clip_frame: Int[Array, ""]
    hit_time_s: Float[Array, ""]
    impulse_ns: Float[Array, " 3"]
    ball_m: Float[Array, "T 3"]
    ball_end_mps: Float[Array, " 3"]
    simulated: Array
    match_error: Float[Array, ""]
    penetration_m: Float[Array, ""]
    foot_skate_cm: Float[Array, ""]
    steps: Int[Array, ""]
    fell: Bool[Array, ""]


def pose_to_q(model: Model, pose: Pose):
    """Generalized coordinates ``(nq,)`` of a pose (hinges take their rotation's angle about the axis).
    The model has the skeleton's offsets only: a pose's ``translations`` play no part, so a clip
    whose position channels below the root move (hips carrying the travel below a ground-level
    root) is given as :func:`~anticipax.fold_to_root` makes it, as :func:`simulate` does.

    Arguments:
        model: the articulated-body :class:`Model` (:func:`make_model`).
        pose: a :class:`~anticipax.Pose` (its root carrying the body's placement).

    Returns:
        Generalized coordinates ``(nq,)``.
    """
    ball, hinge, qs, _, _ = joint_index_tables(model)
    dtype = pose.rotations.dtype
    q = jnp.zeros(model.nq, dtype)
    if model.joint_types[0] == "free":
        q = q.at[0:3].set(pose.root_position).at[3:7].set(pose.rotations[0])
    if len(ball):
        q = q.at[qs[ball][:, None] + np.arange(4)].set(pose.rotations[ball])
    if len(hinge):
        q = q.at[qs[hinge]].set(hinge_angles(model, pose.rotations))
    return q


def pose_velocity(model: Model, pose0: Pose, pose1: Pose, dt):
    """Generalized velocities ``(nv,)`` that take ``pose0`` to ``pose1`` in ``dt`` seconds.

    Arguments:
        model: the articulated-body :class:`Model` (:func:`make_model`).
        pose0: the pose at the start.
        pose1: the pose ``dt`` later.
        dt: seconds.

    Returns:
        Generalized velocities ``(nv,)``.
    """
    ball, hinge, _, vs, _ = joint_index_tables(model)
    dtype = pose0.rotations.dtype
    qd = jnp.zeros(model.nv, dtype)
    if model.joint_types[0] == "free":
        qd = qd.at[0:3].set((pose1.root_position - pose0.root_position) / dt)
        qd = qd.at[3:6].set(local_rates(pose0.rotations[0], pose1.rotations[0], dt))
    if len(ball):
        qd = qd.at[vs[ball][:, None] + np.arange(3)].set(local_rates(pose0.rotations[ball], pose1.rotations[ball], dt))
    if len(hinge):
        d = hinge_angles(model, pose1.rotations) - hinge_angles(model, pose0.rotations)
        qd = qd.at[vs[hinge]].set(jnp.arctan2(jnp.sin(d), jnp.cos(d)) / dt)
    return qd


@needs_roles
def simulate(character, clip: Motion, response, sim_params: SimParams | None = None, *, model: Model | None = None,
             library: MotionLibrary | None = None, lead_s: float = LEAD_S, search_s: float = SEARCH_S,
             window_s: float = WINDOW_S, blend_s: float = BLEND_S) -> SimulatedResponse:
    """The ``response`` (a kinematic :class:`~anticipax.Response` of ``character`` to a threat while
    playing ``clip``) with its impact simulated (see the module docstring). ``lead_s``,
    ``search_s``, ``window_s`` and ``blend_s`` are static seconds: the simulation starts ``lead_s``
    before contact; ``search_s`` after contact the library is searched for a clip to track; the
    servos then track it, and ``window_s`` after contact the library is searched again for where to
    return, and the motion blends to that clip over ``blend_s``. ``model`` defaults to
    :func:`~anticipax.dynamics.make_model` of the character (built from concrete numbers, before
    the compiled program). Compiled on its own: the character, clip, response, parameters, model
    and library are arguments.

    Arguments:
        character: the character the response was made for.
        clip: the clip the response was made on.
        response: the kinematic :class:`~anticipax.Response` (:func:`~anticipax.respond`).
        sim_params: the integrator's settings, :class:`~anticipax.dynamics.SimParams`.
        model: the articulated-body model (default: built from the character).
        library: the :class:`~anticipax.MotionLibrary` of clips of the character to return to
            (default: ``clip`` alone).
        lead_s: seconds simulated before contact.
        search_s: seconds of the first simulation after contact, before the library search.
        window_s: seconds simulated after contact before the blend to the clip found.
        blend_s: seconds of the blend back to the clip.

    Returns:
        A :class:`~anticipax.dynamics.SimulatedResponse`: ``motion`` (the whole motion: clip,
        anticipation, impact, recovery, blend, library clip), ``kinematic`` (the response it started
        from), the impact's time and impulse, the ball's path, and the library clip and frames
        returned to.
    """
    for name, v in (("lead_s", lead_s), ("search_s", search_s), ("window_s", window_s), ("blend_s", blend_s)):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ValueError(f"simulate: {name} must be a positive number of seconds; got {v!r}")
    if search_s >= window_s:
        raise ValueError(f"simulate: search_s ({search_s!r} s) must be shorter than window_s ({window_s!r} s): the "
                         "library is searched before the blend to the clip it finds")
    stripped = strip_metadata(character)
    if library is not None:
        if not isinstance(library, MotionLibrary):
            raise ValueError(f"simulate: library must be a MotionLibrary; got {type(library).__name__}")
        if library.num_joints != stripped.skeleton.num_joints:
            raise ValueError(f"simulate: the library's clips have {library.num_joints} joints; the character has "
                             f"{stripped.skeleton.num_joints}")
    model = make_model(stripped) if model is None else model
    sim_params = SimParams() if sim_params is None else sim_params
    return _simulate_program(stripped, clip, response, sim_params, model, library, lead_s=float(lead_s),
                             search_s=float(search_s), window_s=float(window_s), blend_s=float(blend_s))


def simulate_core(character, clip: Motion, response, sim_params: SimParams, model: Model, library, *, lead_s: float,
                   search_s: float, window_s: float, blend_s: float) -> SimulatedResponse:
    # the model has the skeleton's offsets only: the response as it takes it, placed by the root
    kin = fold_to_root(character, response.motion)
    dtype = jnp.result_type(kin.rotations)
    if library is None:
        library = MotionLibrary.from_clips(character, {"clip": clip})
    ft = kin.frame_time_s
    dt = sim_params.dt_s
    T = kin.num_frames
    t_c = jnp.asarray(response.timeline.contact_s, dtype)
    start = jnp.clip(jnp.floor((t_c - lead_s) / ft).astype(jnp.int32), 0, T - 2)
    t0 = start.astype(dtype) * ft
    n_frames = int(math.ceil((lead_s + window_s + blend_s) / ft)) + 2
    n_steps = int(math.ceil(n_frames * ft / dt))
    # the hand-overs, in frames from the start: the library search, then the blend to its clip
    e_rel = min(max(int(round((lead_s + window_s) / ft)), 2), n_frames - 1)
    s_rel = min(max(int(round((lead_s + search_s) / ft)), 1), e_rel - 1)
    n_first = min(max(int(round(s_rel * ft / dt)), 1), n_steps - 1)
    step_of = lambda rel: jnp.clip(jnp.round(jnp.asarray(rel).astype(dtype) * ft / dt).astype(jnp.int32) - 1, 0,
                                   n_steps - 1)
    threat = response.threat
    ball = Ball(jnp.asarray(threat.radius_m, dtype), jnp.asarray(threat.mass_kg, dtype), jnp.asarray(threat.gravity, dtype))

    # one simulation in three parts, in one scan: until search_s after contact the servos track
    # the kinematic response (the defence); there the library is searched for the pose and
    # velocity simulated (a cond on the step's number, which no batch carries, so it runs once) and
    # the servos track the clip found, reached from the simulated pose by the hand-over; at the
    # hand-over the library is searched again (a body that fell is nearer a get-up than the walk
    # it was tracking) and the servos track that clip through the blend to it
    t_steps = t0 + jnp.arange(n_steps, dtype=dtype) * dt
    kin_q = sample(kin, t_steps).rotations
    kin_w = local_rates(kin_q, sample(kin, t_steps + dt).rotations, dt)
    pose0 = sample(kin, t0)
    # the ground is the clip's floor (a clip's soles may sit centimetres above y = 0, or dip below
    # it): the simulation runs in a world moved down by it, and its poses and ball come back up
    up = jnp.array([0.0, 1.0, 0.0], dtype) * clip_floor(character, model, clip)
    q0 = pose_to_q(model, Pose(pose0.root_position - up, pose0.rotations))
    qd0 = pose_velocity(model, pose0, sample(kin, t0 + ft), ft)
    state = initial_state(model, q0, qd0, threat_position(threat, t0) - up, threat_velocity(threat, t0), t0)
    t_s, t_e = t0 + s_rel * ft, t0 + e_rel * ft
    n_entry = min(max(int(round(e_rel * ft / dt)), n_first + 1), n_steps - 1)
    # the steps that start a frame before each search
    before_s = int(np.clip(round((s_rel - 1) * ft / dt), 1, n_first))
    before_e = int(np.clip(round((e_rel - 1) * ft / dt), 1, n_entry))

    def tracked(t, plan):
        """Targets at times ``t``: the plan's clip from its frame on, reached from the pose it
        started at over its ramp."""
        start_rot, found, t_from, ramp_s = plan
        u = smoothstep((t - t_from) / ramp_s)
        lib = library.sample(found.clip, found.frame.astype(dtype) * library.frame_time_s + (t - t_from)).rotations
        return quat.slerp(jnp.broadcast_to(start_rot, lib.shape), lib, jnp.broadcast_to(u[..., None], lib.shape[:-1]))

    def search(q_now, q_before, welded_now, welded_before, t, min_left_s, ramp_s):
        def world(q, welded):  # (the library's clips stand on their own floors, as the clip does)
            p = local_pose(model, q, welded)
            return Pose(p.root_position + up, p.rotations)

        now = world(q_now, welded_now)
        found = library.match(world(q_before, welded_before), now, ft, min_left_s=min_left_s)
        return now.rotations, found, t, jnp.asarray(ramp_s, dtype)

    def body(carry, xs):
        s, q_s, q_e, plan_s, plan_e, pen = carry
        k, t, tq, tw = xs
        q_s = jnp.where(k == before_s, s.q, q_s)
        q_e = jnp.where(k == before_e, s.q, q_e)
        plan_s = jax.lax.cond(
            k == n_first, lambda: search(s.q, q_s, sample(kin, t_s).rotations, sample(kin, t_s - ft).rotations, t_s,
                                         (e_rel - s_rel) * ft + blend_s, (e_rel - s_rel) * ft), lambda: plan_s)
        plan_e = jax.lax.cond(
            k == n_entry, lambda: search(s.q, q_e, tracked(t_e, plan_s), tracked(t_e - ft, plan_s), t_e, blend_s,
                                         blend_s), lambda: plan_e)
        def library_targets():
            plan = jax.tree.map(lambda a, b: jnp.where(k >= n_entry, b, a), plan_s, plan_e)
            lib_q = tracked(t, plan)
            return lib_q, local_rates(lib_q, tracked(t + dt, plan), dt)

        # (a cond on the step's number again: the first simulation's steps skip the library)
        tq, tw = jax.lax.cond(k >= n_first, library_targets, lambda: (tq, tw))
        s2, forces = step(model, sim_params, s, tq, tw, ball)
        pen = jnp.where(k <= n_entry, jnp.maximum(pen, jnp.max(forces.ground_depth_m)), pen)
        return (s2, q_s, q_e, plan_s, plan_e, pen), s2

    J = model.num_joints
    unplanned = (quat.identity((J,), dtype), Match(jnp.asarray(0, jnp.int32), jnp.asarray(0, jnp.int32),
                                                   jnp.asarray(jnp.inf, dtype), jnp.asarray(0.0, dtype)),
                 jnp.asarray(0.0, dtype), jnp.asarray(1.0, dtype))
    xs = (jnp.arange(n_steps, dtype=jnp.int32), t_steps, kin_q, kin_w)
    carry0 = (state, q0, q0, unplanned, unplanned, jnp.asarray(0.0, dtype))
    (final, _, _, plan_s, plan_e, penetration), traj = jax.lax.scan(body, carry0, xs)
    tracked_first, found = plan_s[1], plan_e[1]
    c = found.clip
    qs, balls = traj.q, traj.ball_pos_m + up[None]

    # the simulated frames: the step nearest each frame time (welded joints as their targets)
    rel = jnp.arange(n_frames, dtype=jnp.int32)
    frames = start + rel
    t_frames = frames.astype(dtype) * ft
    welded = jnp.where((rel <= s_rel)[:, None, None], sample(kin, t_frames).rotations,
                       jnp.where((rel <= e_rel)[:, None, None], tracked(t_frames, plan_s), tracked(t_frames, plan_e)))
    sim_pose = jax.vmap(lambda q, w: local_pose(model, q, w))(qs[step_of(rel)], welded)
    sim_pose = Pose(jnp.where((rel == 0)[:, None], pose0.root_position, sim_pose.root_position + up[None]),
                    jnp.where((rel == 0)[:, None, None], pose0.rotations, sim_pose.rotations))
    # re-entry: the clip found at the hand-over, turned by the heading difference and moved to the
    # simulated pelvis there (the pelvis, not the root: on a rig whose root sits below the hips
    # the two differ, and the body turns and travels about its pelvis)
    pelvis_at = lambda rot, root: pelvis_from_root(rot[..., 0, :], root, library.pelvis_offset_m)
    pe = pelvis_at(sim_pose.rotations[e_rel], sim_pose.root_position[e_rel])
    tau_e = found.frame.astype(dtype) * library.frame_time_s
    entry = library.sample(c, tau_e)
    out_frames = jnp.arange(T, dtype=jnp.int32)
    reentry = start + e_rel
    played = library.sample(c, tau_e + (out_frames - reentry).astype(dtype) * ft)
    played_p = pelvis_at(played.rotations, played.root_position)
    turn = jnp.broadcast_to(yaw_rotation(found.yaw_rad), (T, 4))
    moved = quat.rotate(turn, played_p - pelvis_at(entry.rotations, entry.root_position)[None])
    al_pelvis = jnp.stack([pe[0] + moved[:, 0], played_p[:, 1], pe[2] + moved[:, 2]], -1)
    al_rot = played.rotations.at[:, 0].set(quat.multiply(turn, played.rotations[:, 0]))
    al_root = root_from_pelvis(al_rot[:, 0], al_pelvis, library.pelvis_offset_m)
    # the simulated poses on the output frames (clamped to the simulated span)
    rel_f = jnp.clip(out_frames - start, 0, n_frames - 1)
    s_root, s_rot = sim_pose.root_position[rel_f], sim_pose.rotations[rel_f]
    u = smoothstep((out_frames - reentry).astype(dtype) * ft / blend_s)
    in_sim = (out_frames >= start) & (out_frames < start + n_frames)
    blend_rot = quat.slerp(s_rot, al_rot, jnp.broadcast_to(u[:, None], s_rot.shape[:-1]))
    s_pelvis = pelvis_at(s_rot, s_root)
    blend_root = root_from_pelvis(blend_rot[:, 0], s_pelvis + u[:, None] * (al_pelvis - s_pelvis), library.pelvis_offset_m)
    # the blend keeps the soles where the two poses have them: its lowest sole point is lifted or
    # lowered to the blend of theirs (a crouched body blending up to a standing clip would
    # otherwise push its feet through the ground)
    low = lambda r, q: lowest(foot_contact_points(character, Pose(r, q))[..., 1], axis=(-1, -2))
    want = low(s_root, s_rot) + u * (low(al_root, al_rot) - low(s_root, s_rot))
    blend_root = blend_root.at[:, 1].add(want - low(blend_root, blend_rot))
    use_blend = in_sim & (out_frames < reentry + int(math.ceil(blend_s / ft)))
    after = out_frames >= reentry + int(math.ceil(blend_s / ft))
    kin_root, kin_rot = jnp.asarray(kin.root_positions, dtype), jnp.asarray(kin.rotations, dtype)
    root = jnp.where(use_blend[:, None], blend_root, jnp.where(after[:, None], al_root, kin_root))
    rot = jnp.where(use_blend[:, None, None], blend_rot, jnp.where(after[:, None, None], al_rot, kin_rot))
    # a miss is left as the kinematic response
    hit = jnp.isfinite(final.hit_time_s) & jnp.asarray(response.timeline.active)
    root = jnp.where(hit, root, kin_root)
    rot = jnp.where(hit, rot, kin_rot)
    motion = Motion(root, rot, ft, None, None)
    ball_path = threat_position(threat, out_frames.astype(dtype) * ft)
    b_idx = jnp.clip(jnp.round((out_frames.astype(dtype) * ft - t0) / dt).astype(jnp.int32) - 1, 0, n_steps - 1)
    ball_m = jnp.where((in_sim & (out_frames > start))[:, None], balls[b_idx], ball_path)
    simulated = hit & (out_frames >= start) & (out_frames < reentry + int(math.ceil(blend_s / ft)))
    skate, steps, fell = _on_the_ground(character, model, jax.tree.map(lambda x: x[:e_rel + 1], sim_pose), up[1])
    zero = lambda x: jnp.where(hit, x, jnp.zeros_like(x))
    return SimulatedResponse(motion, response, start, start + s_rel, reentry, tracked_first.clip, tracked_first.frame,
                             c, found.frame, final.hit_time_s, final.impulse_ns, ball_m, final.ball_vel_mps, simulated,
                             found.cost, zero(jnp.maximum(penetration, 0.0)), zero(skate), zero(steps), hit & fell)


def _foot_points(character, model: Model) -> np.ndarray:
    """Which foot ``(P,)`` (0, 1; -1 none) carries each of the model's contact points: the points
    on a foot or a joint below it (toes)."""
    side = np.full(character.num_joints, -1, np.int32)
    for k, foot in enumerate(character.rig.feet):
        side[[foot, *character.skeleton.descendants(foot)]] = k
    return side[np.asarray(model.point_joint, int)]


def clip_floor(character, model: Model, clip: Motion):
    """The height of the ground under ``clip``: the lowest of the model's foot contact points (its
    spheres' lowest points, on a foot or below it) over the clip's frames."""
    qw, pw = fk_transforms(character, clip)
    side = _foot_points(character, model)
    return jnp.min(ground_points_at(model, qw, pw)[..., np.flatnonzero(side >= 0), 1])


def _on_the_ground(character, model: Model, frames: Pose, floor):
    """The simulated frames' foot skate (cm), touch-downs and fall (see :class:`SimulatedResponse`),
    on the ground at ``floor``."""
    side = _foot_points(character, model)
    qw, pw = fk_transforms(model, frames)
    pts = ground_points_at(model, qw, pw)  # (F, P, 3)
    on_foot = jnp.asarray(side >= 0)
    touch = (pts[..., 1] <= floor) & on_foot[None]  # in contact: the ground pushes
    both = touch[1:] & touch[:-1]
    move = quat.safe_norm(pts[1:, :, ::2] - pts[:-1, :, ::2], axis=-1)
    skate = 100.0 * jnp.max(jnp.where(both, move, 0.0))
    feet = jnp.asarray(side[None, :] == np.arange(2)[:, None])  # (2, P)
    down = jnp.any(touch[:, None, :] & feet[None], axis=-1)  # (F, 2)
    steps = jnp.sum((down[1:] & ~down[:-1]).astype(jnp.int32))
    head = pw[:, character.rig.head, 1]
    return skate, steps, jnp.min(head) < 0.5 * head[0]


_simulate_program = eqx.filter_jit(simulate_core)
