"""From the kinematic response to physics and back to the clip (Zordan et al. 2005, "Dynamic
response for motion capture animation").

:func:`simulate` starts the integrator ``lead_s`` before contact from the kinematic response's pose
and velocity, with the threat as a ball on its path; the servos track the kinematic response (the
defence, then its return). ``window_s`` after contact it picks the clip frame whose pose is closest
to the simulated one (root height and tilt, and every joint's rotation, with the heading and the
ground position aligned), and blends from simulation to the clip, moved to where the character lies
and turned to its heading, over ``blend_s`` (the simulation runs on under it). Pure JAX: ``vmap`` it
over responses, differentiate it.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from .. import quaternion as quat
from ..character import strip_metadata
from ..kinematics import foot_contact_points
from ..motion import Motion, Pose, sample
from ..threat import threat_position, threat_velocity
from .model import Model, make_model
from ..maths import lowest, smoothstep
from .physics import Ball, SimParams, joint_index_tables, hinge_angles, initial_state, local_pose, local_rates, rollout
from ..rig import needs_roles

__all__ = ["SimulatedResponse", "simulate", "pose_to_q", "pose_velocity"]


class SimulatedResponse(eqx.Module):
    """A response with its impact simulated.

    ``motion``: the whole motion (clip, anticipation, impact and recovery, clip), the clip's frames
    and rate; ``kinematic``: the kinematic :class:`~anticipax.Response` it started from; ``start_frame``,
    ``reentry_frame`` (the frame where the blend to the clip begins), ``clip_frame`` (the clip frame
    chosen to re-enter at); ``hit_time_s`` (``inf`` for a miss); ``impulse_ns (3,)`` the impulse the
    body gave the ball; ``ball_m (T, 3)`` the simulated ball per frame (the threat's path outside the
    simulation); ``simulated (T,)`` the frames the simulation drives (fully or in the blend);
    ``match_error`` the re-entry pose distance (rad^2 summed over joints, plus m^2 of height).
    """

    motion: Motion
    kinematic: object
    start_frame: Int[Array, ""]
    reentry_frame: Int[Array, ""]
    clip_frame: Int[Array, ""]
    hit_time_s: Float[Array, ""]
    impulse_ns: Float[Array, " 3"]
    ball_m: Float[Array, "T 3"]
    ball_end_mps: Float[Array, " 3"]
    simulated: Array
    match_error: Float[Array, ""]


def pose_to_q(model: Model, pose: Pose):
    """Generalized coordinates ``(nq,)`` of a pose (hinges take their rotation's angle about the axis).

    Arguments:
        model: the articulated-body :class:`Model` (:func:`make_model`).
        pose: a :class:`~anticipax.Pose`.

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


def _heading(q):
    """Angle about +Y of the root's local X axis on the ground."""
    x = quat.rotate(q, jnp.broadcast_to(jnp.asarray([1.0, 0.0, 0.0], q.dtype), q.shape[:-1] + (3,)))
    return jnp.arctan2(-x[..., 2], x[..., 0])


def _yaw(angle):
    up = jnp.broadcast_to(jnp.asarray([0.0, 1.0, 0.0], angle.dtype), angle.shape + (3,))
    return quat.from_axis_angle(up, angle)


@needs_roles
def simulate(character, clip: Motion, response, sim_params: SimParams | None = None, *, model: Model | None = None,
             lead_s: float = 0.1, window_s: float = 0.6, blend_s: float = 0.4) -> SimulatedResponse:
    """The ``response`` (a kinematic :class:`~anticipax.Response` of ``character`` to a threat while
    playing ``clip``) with its impact simulated (see the module docstring). ``lead_s``, ``window_s``
    and ``blend_s`` are static seconds: the simulation starts ``lead_s`` before contact and hands
    over to the clip ``window_s`` after it, over ``blend_s``. ``model`` defaults to
    :func:`~anticipax.dynamics.make_model` of the character (built from concrete numbers, before
    the compiled program). Compiled on its own: the character, clip, response, parameters and
    model are arguments.

    Arguments:
        character: the character the response was made for.
        clip: the clip the response was made on.
        response: the kinematic :class:`~anticipax.Response` (:func:`~anticipax.respond`).
        sim_params: the integrator's settings, :class:`~anticipax.dynamics.SimParams`.
        model: the articulated-body model (default: built from the character).
        lead_s: seconds simulated before contact.
        window_s: seconds simulated after contact before the hand-over to the clip.
        blend_s: seconds of the blend back to the clip.

    Returns:
        A :class:`~anticipax.dynamics.SimulatedResponse`: ``motion`` (the whole motion: clip,
        anticipation, impact, recovery, blend, clip), ``kinematic`` (the response it started from),
        the impact's time, impulse and the ball's path.
    """
    for name, v in (("lead_s", lead_s), ("window_s", window_s), ("blend_s", blend_s)):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ValueError(f"simulate: {name} must be a positive number of seconds; got {v!r}")
    stripped = strip_metadata(character)
    model = make_model(stripped) if model is None else model
    sim_params = SimParams() if sim_params is None else sim_params
    return _simulate_program(stripped, clip, response, sim_params, model, lead_s=float(lead_s),
                             window_s=float(window_s), blend_s=float(blend_s))


def _simulate_core(character, clip: Motion, response, sim_params: SimParams, model: Model, *, lead_s: float,
                   window_s: float, blend_s: float) -> SimulatedResponse:
    kin = response.motion
    dtype = jnp.result_type(kin.rotations)
    ft = kin.frame_time_s
    dt = sim_params.dt_s
    T = kin.num_frames
    t_c = jnp.asarray(response.timeline.contact_s, dtype)
    start = jnp.clip(jnp.floor((t_c - lead_s) / ft).astype(jnp.int32), 0, T - 2)
    t0 = start.astype(dtype) * ft
    n_frames = int(math.ceil((lead_s + window_s + blend_s) / ft)) + 2
    n_steps = int(math.ceil(n_frames * ft / dt))
    # the servos' targets: the kinematic response, sampled at every step
    t_steps = t0 + jnp.arange(n_steps, dtype=dtype) * dt
    targets = sample(kin, t_steps)
    nxt = sample(kin, t_steps + dt)
    target_w = local_rates(targets.rotations, nxt.rotations, dt)
    pose0 = sample(kin, t0)
    q0 = pose_to_q(model, pose0)
    qd0 = pose_velocity(model, pose0, sample(kin, t0 + ft), ft)
    threat = response.threat
    state = initial_state(model, q0, qd0, threat_position(threat, t0), threat_velocity(threat, t0), t0)
    ball = Ball(jnp.asarray(threat.radius_m, dtype), jnp.asarray(threat.mass_kg, dtype), jnp.asarray(threat.gravity, dtype))

    final, traj = rollout(model, sim_params, state, targets.rotations, target_w, ball)
    qs, balls = traj.q, traj.ball_pos_m
    # the simulated frames: the step nearest each frame time
    frames = start + jnp.arange(n_frames, dtype=jnp.int32)
    k = jnp.clip(jnp.round((frames.astype(dtype) * ft - t0) / dt).astype(jnp.int32) - 1, 0, n_steps - 1)
    sim_q = qs[k]
    welded = sample(kin, frames.astype(dtype) * ft).rotations
    sim_pose = jax.vmap(lambda q, w: local_pose(model, q, w))(sim_q, welded)
    sim_pose = Pose(jnp.where((frames == start)[:, None], pose0.root_position, sim_pose.root_position),
                    jnp.where((frames == start)[:, None, None], pose0.rotations, sim_pose.rotations))
    # re-entry: the clip frame nearest the simulated pose at the hand-over
    e_rel = int(round((lead_s + window_s) / ft))
    e_rel = min(e_rel, n_frames - 1)
    pe_root, pe_rot = sim_pose.root_position[e_rel], sim_pose.rotations[e_rel]
    c_rot = jnp.asarray(clip.rotations, dtype)
    c_root = jnp.asarray(clip.root_positions, dtype)
    yaw = _heading(pe_rot[0]) - _heading(c_rot[:, 0])
    aligned_root_rot = quat.multiply(_yaw(yaw), c_rot[:, 0])
    err_root = jnp.sum(quat.to_rotvec(quat.multiply(quat.conjugate(aligned_root_rot), pe_rot[0][None])) ** 2, -1)
    err_joints = jnp.sum(quat.to_rotvec(quat.multiply(quat.conjugate(c_rot[:, 1:]), pe_rot[None, 1:])) ** 2, (-1, -2))
    err = err_root + err_joints + (c_root[:, 1] - pe_root[1]) ** 2 / 0.01  # 10 cm of height ~ 1 rad
    cf = jnp.argmin(err).astype(jnp.int32)
    # the clip from there, turned by the heading difference and moved to the simulated root
    Tc = clip.num_frames
    out_frames = jnp.arange(T, dtype=jnp.int32)
    reentry = start + e_rel
    c_idx = jnp.clip(cf + (out_frames - reentry), 0, Tc - 1)
    turn = _yaw(yaw[cf])
    rel = c_root[c_idx] - c_root[cf][None]
    rel = quat.rotate(jnp.broadcast_to(turn, (T, 4)), rel)
    al_root = jnp.stack([pe_root[0] + rel[:, 0], c_root[c_idx][:, 1], pe_root[2] + rel[:, 2]], -1)
    al_rot = c_rot[c_idx].at[:, 0].set(quat.multiply(jnp.broadcast_to(turn, (T, 4)), c_rot[c_idx][:, 0]))
    # the simulated poses on the output frames (clamped to the simulated span)
    rel_f = jnp.clip(out_frames - start, 0, n_frames - 1)
    s_root, s_rot = sim_pose.root_position[rel_f], sim_pose.rotations[rel_f]
    u = smoothstep((out_frames - reentry).astype(dtype) * ft / blend_s)
    in_sim = (out_frames >= start) & (out_frames < start + n_frames)
    blend_root = s_root + u[:, None] * (al_root - s_root)
    blend_rot = quat.slerp(s_rot, al_rot, jnp.broadcast_to(u[:, None], s_rot.shape[:-1]))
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
    motion = Motion(root, rot, ft, kin.translations, None)
    ball_path = threat_position(threat, out_frames.astype(dtype) * ft)
    b_idx = jnp.clip(jnp.round((out_frames.astype(dtype) * ft - t0) / dt).astype(jnp.int32) - 1, 0, n_steps - 1)
    ball_m = jnp.where((in_sim & (out_frames > start))[:, None], balls[b_idx], ball_path)
    simulated = hit & (out_frames >= start) & (out_frames < reentry + int(math.ceil(blend_s / ft)))
    return SimulatedResponse(motion, response, start, reentry, cf, final.hit_time_s, final.impulse_ns, ball_m,
                             final.ball_vel_mps, simulated, err[cf])


_simulate_program = eqx.filter_jit(_simulate_core)
