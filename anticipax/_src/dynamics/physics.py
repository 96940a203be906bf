"""Forward dynamics of a :class:`~anticipax.dynamics.Model`: mass matrix, bias forces, contact, PD
servos and the time step.

Spatial vectors are ``[angular; linear]`` 6-vectors, all expressed in the world frame about the
world origin (Featherstone 2008, "Rigid Body Dynamics Algorithms", sec. 2 and 7). In that frame a
body's velocity is the sum of its ancestors' joint axes times their rates, so velocities, bias
accelerations and the composite-rigid-body mass matrix are dense products with static masks, with no
sequential walk down the tree (the only walk is the forward kinematics, level by level):

- ``v_b = sum_k A[b, k] S_k qd_k``, ``A`` the static "DOF k moves body b" mask;
- bias accelerations ``a_b = a_g + sum_k A[b, k] (v_par(k) x S_k qd_k)`` (the axis of a joint moves
  with the body it hangs from; ``a_g`` is gravity as an upward base acceleration);
- ``C = S^T sum_b A[b] (I_b a_b + v_b x* I_b v_b)`` (recursive Newton-Euler at ``qdd = 0``);
- ``M_kl = S_k^T Ic(deeper of k, l) S_l`` with composite inertias ``Ic`` (CRBA), solved by the
  tree-sparse ``L^T L`` factorisation (:func:`tree_solve`).

Joint damping is integrated implicitly (``(M + dt D) qdd = f``, as MuJoCo's Euler integrator does),
and the step is semi-implicit Euler: velocities first, then positions with the new velocities,
quaternions through the exponential map in the child's frame (MuJoCo's ``mj_integratePos``).
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .. import quaternion as quat
from ..kinematics import fk_transforms
from ..motion import Pose
from ..maths import point_segment
from .model import Model

__all__ = ["SimParams", "SimState", "Ball", "Forces", "step", "rollout", "initial_state", "mass_matrix", "bias_forces",
           "joint_frames", "tree_solve", "hinge_angles", "lowest_points", "SOLVERS", "local_pose", "spatial_inertias", "momentum", "energy", "integrate_positions", "no_ball",
           "local_rates", "ground_points", "ground_points_at",
           "DEFAULT_DT_S"]

#: The integrator's default time step (s): 600 Hz, 20 steps per 30 Hz clip frame.
DEFAULT_DT_S = 1.0 / 600.0


#: The linear solves of a step: ``"tree"``, the tree-sparse factorisation (:func:`tree_solve`; the
#: fastest in batches: 1.1-1.5 us per system at batch 1024, against 6.6 for Cholesky, but a long
#: chain of tiny operations for one system, 200 us, and about 5 s more compile time), or
#: ``"cholesky"`` (dense; for one character at a time).
SOLVERS = ("tree", "cholesky")


class SimParams(eqx.Module):
    """Simulation parameters (every field but ``dt_s`` differentiable).

    PD servos: ``stiffness_per_s2`` is a joint's stiffness per unit of the inertia it drives
    (``kp = stiffness * gain_inertia``; its square root is the servo's natural frequency, rad/s), and
    ``damping_ratio`` gives ``kd = 2 damping_ratio sqrt(stiffness) gain_inertia``. The servos are
    stable PD (Tan et al. 2011: implicit in the step), their torques clipped to the joints' limits
    (one active-set iteration: a servo whose torque, implicit share included, passes its limit is
    held at the limit in a second solve of the step). At the first
    contact with the ball the stiffness drops to ``impact_drop`` of itself for ``impact_hold_s``, then
    returns linearly over ``impact_restore_s`` (Zordan and Hodgins 2002). ``limit_stiffness`` is the
    joint-limit spring, as a multiple of the servo stiffness (0: no limits).

    Ground: a spring (``ground_stiffness_npm``, N/m per contact point; 3e5: at 1e6 a falling body
    can bounce into the air with most servos at their limits and go unstable) and damper
    (``ground_damping_nspm``) along the normal, both taken implicitly in the step while the contact
    pushes, and a tangential spring (the same stiffness) and damper (``friction_damping_nspm``) to
    an anchor that slides when the force passes ``friction`` times the normal force (static and
    kinetic Coulomb friction; implicit while it sticks). Ball: a spring ``ball_stiffness_npm`` with
    the damping that gives the coefficient of restitution ``restitution`` for the ball's mass, and
    Coulomb friction ``ball_friction``; on the ground, the ground's spring with that damping,
    implicit.
    """

    stiffness_per_s2: Float[Array, ""] = eqx.field(default=900.0, converter=jnp.asarray)
    damping_ratio: Float[Array, ""] = eqx.field(default=1.0, converter=jnp.asarray)
    impact_drop: Float[Array, ""] = eqx.field(default=0.3, converter=jnp.asarray)
    impact_hold_s: Float[Array, ""] = eqx.field(default=0.1, converter=jnp.asarray)
    impact_restore_s: Float[Array, ""] = eqx.field(default=0.3, converter=jnp.asarray)
    limit_stiffness: Float[Array, ""] = eqx.field(default=4.0, converter=jnp.asarray)
    ground_stiffness_npm: Float[Array, ""] = eqx.field(default=3.0e5, converter=jnp.asarray)
    ground_damping_nspm: Float[Array, ""] = eqx.field(default=1000.0, converter=jnp.asarray)
    friction: Float[Array, ""] = eqx.field(default=0.9, converter=jnp.asarray)
    friction_damping_nspm: Float[Array, ""] = eqx.field(default=200.0, converter=jnp.asarray)
    ball_stiffness_npm: Float[Array, ""] = eqx.field(default=2.0e4, converter=jnp.asarray)
    restitution: Float[Array, ""] = eqx.field(default=0.5, converter=jnp.asarray)
    ball_friction: Float[Array, ""] = eqx.field(default=0.3, converter=jnp.asarray)
    gravity_mps2: Float[Array, ""] = eqx.field(default=9.81, converter=jnp.asarray)
    dt_s: float = eqx.field(static=True, default=DEFAULT_DT_S)
    solver: str = eqx.field(static=True, default="tree")

    def __check_init__(self):
        if not (isinstance(self.dt_s, float) and 0 < self.dt_s <= 0.02):
            raise ValueError(f"SimParams.dt_s must be a time step in seconds in (0, 0.02]; got {self.dt_s!r}")
        if self.solver not in SOLVERS:
            raise ValueError(f"SimParams.solver must be one of {SOLVERS}; got {self.solver!r}")


class Ball(eqx.Module):
    """The threat as a rigid sphere: ``radius_m``, ``mass_kg`` and ``gravity`` (1 ballistic, 0
    straight)."""

    radius_m: Float[Array, ""] = eqx.field(converter=jnp.asarray)
    mass_kg: Float[Array, ""] = eqx.field(converter=jnp.asarray)
    gravity: Float[Array, ""] = eqx.field(converter=jnp.asarray)


class SimState(eqx.Module):
    """``q (nq,)``, ``qd (nv,)``; ``anchor_m (P, 3)`` the friction anchors of the ground contacts;
    the ball's ``ball_pos_m (3,)`` and ``ball_vel_mps (3,)``; the time ``t_s``; ``hit_time_s`` the
    first contact with the ball (``inf`` before); ``impulse_ns (3,)`` the impulse the body has given
    the ball so far (the body received its negative)."""

    q: Float[Array, " Q"]
    qd: Float[Array, " V"]
    anchor_m: Float[Array, "P 3"]
    ball_pos_m: Float[Array, " 3"]
    ball_vel_mps: Float[Array, " 3"]
    t_s: Float[Array, ""]
    hit_time_s: Float[Array, ""]
    impulse_ns: Float[Array, " 3"]


class Forces(eqx.Module):
    """What one step applied: PD torques ``tau_pd (nv,)``, ground normal forces ``ground_n (P,)``,
    the force on the ball ``ball_force_n (3,)``, the stiffness scale ``gain_scale``; and
    ``ground_depth_m (P,)``, how deep each contact point was in the ground at the step's start
    (negative above it; zeros without contact)."""

    tau_pd: Float[Array, " V"]
    ground_n: Float[Array, " P"]
    ball_force_n: Float[Array, " 3"]
    gain_scale: Float[Array, ""]
    ground_depth_m: Float[Array, " P"]


# --- coordinates --------------------------------------------------------------------------------

def joint_index_tables(model: Model):
    """Static index arrays of the joint kinds (numpy)."""
    t = model.joint_types
    ball = np.array([j for j, k in enumerate(t) if k == "ball"], int)
    hinge = np.array([j for j, k in enumerate(t) if k == "hinge"], int)
    qs, vs = np.asarray(model.q_start, int), np.asarray(model.v_start, int)
    welded = np.array([j for j, k in enumerate(t) if k == "fixed" and model.skeleton.joint_types[j] != "fixed" and j > 0], int)
    return ball, hinge, qs, vs, welded


def _unit_axes(model: Model, dtype):
    ax = jnp.asarray(model.hinge_axes, dtype)
    return ax / jnp.maximum(jnp.linalg.norm(ax, axis=-1, keepdims=True), 1e-12)


def hinge_angles(model: Model, rotations):
    """The angles (rad) about their axes of the hinge joints' local rotations ``rotations (J, 4)``
    (the rotation's part about the axis), in the order of the model's hinges."""
    _, hinge, _, _, _ = joint_index_tables(model)
    r = rotations[hinge]
    ax = _unit_axes(model, rotations.dtype)[hinge]
    return 2.0 * jnp.arctan2(jnp.sum(r[:, 1:] * ax, -1), r[:, 0])


def local_pose(model: Model, q, welded_rotations=None) -> Pose:
    """The pose (root position, local rotations ``(J, 4)``) of coordinates ``q``. Welded joints
    take ``welded_rotations (J, 4)`` where given (they are massless: any rotation is free), else
    the identity.

    Arguments:
        model: the articulated-body :class:`Model` (:func:`make_model`).
        q: generalized coordinates ``(nq,)``.
        welded_rotations: local rotations of welded joints ``(J, 4)``, or None.

    Returns:
        The :class:`~anticipax.Pose`.
    """
    ball, hinge, qs, _, welded = joint_index_tables(model)
    dtype = q.dtype
    J = model.num_joints
    rot = quat.identity((J,), dtype)
    if welded_rotations is not None and len(welded):
        rot = rot.at[welded].set(welded_rotations[welded])
    if len(ball):
        rot = rot.at[ball].set(quat.normalize(q[qs[ball][:, None] + np.arange(4)]))
    if len(hinge):
        rot = rot.at[hinge].set(quat.from_axis_angle(_unit_axes(model, dtype)[hinge], q[qs[hinge]]))
    if model.joint_types[0] == "free":
        root = q[0:3]
        rot = rot.at[0].set(quat.normalize(q[3:7]))
    else:
        root = jnp.asarray(model.skeleton.offsets_m, dtype)[0]
    return Pose(root, rot)


def joint_frames(model: Model, q, welded_rotations=None):
    """World rotations ``(J, 4)`` and positions ``(J, 3)`` of the joints at ``q``.

    Arguments:
        model: the articulated-body :class:`Model` (:func:`make_model`).
        q: generalized coordinates ``(nq,)``.
        welded_rotations: local rotations of welded joints ``(J, 4)``, or None.

    Returns:
        ``(rotations (J, 4), positions (J, 3))`` in the world.
    """
    return fk_transforms(model, local_pose(model, q, welded_rotations))


def _dof_axes(model: Model, qw, pw):
    """World spatial axes ``S (nv, 6)`` of the degrees of freedom."""
    tb = model.tables
    dj = np.asarray(model.dof_joint, int)
    dtype = pw.dtype
    local = np.zeros((model.nv, 3))
    local[np.arange(model.nv), tb.dof_local % 3] = 1.0
    is_hinge = np.array([model.joint_types[j] == "hinge" for j in dj], bool)
    axis_local = jnp.where(is_hinge[:, None], _unit_axes(model, dtype)[dj], jnp.asarray(local, dtype))
    R = quat.to_matrix(qw)[dj]
    a = jnp.einsum("kab,kb->ka", R, axis_local)
    trans = (tb.dof_kind == 0)[:, None]
    ang = jnp.where(trans, 0.0, a)
    lin = jnp.where(trans, jnp.asarray(local, dtype), jnp.cross(pw[dj], a))
    return jnp.concatenate([ang, lin], axis=-1)


def _cross_motion(v, u):
    w, vo = v[..., :3], v[..., 3:]
    return jnp.concatenate([jnp.cross(w, u[..., :3]), jnp.cross(w, u[..., 3:]) + jnp.cross(vo, u[..., :3])], -1)


def _cross_force(v, f):
    w, vo = v[..., :3], v[..., 3:]
    return jnp.concatenate([jnp.cross(w, f[..., :3]) + jnp.cross(vo, f[..., 3:]), jnp.cross(w, f[..., 3:])], -1)


def _skew(c):
    z = jnp.zeros_like(c[..., 0])
    x, y, w = c[..., 0], c[..., 1], c[..., 2]
    return jnp.stack([jnp.stack([z, -w, y], -1), jnp.stack([w, z, -x], -1), jnp.stack([-y, x, z], -1)], -2)


def spatial_inertias(model: Model, qw, pw):
    """Spatial inertias ``(J, 6, 6)`` of the segments about the world origin, and their world COMs."""
    dtype = pw.dtype
    m = jnp.asarray(model.masses_kg, dtype)
    R = quat.to_matrix(qw)
    c = pw + jnp.einsum("jab,jb->ja", R, jnp.asarray(model.com_local_m, dtype))
    Ic = jnp.einsum("jab,jbc,jdc->jad", R, jnp.asarray(model.inertia_local, dtype), R)
    cx = _skew(c)
    eye = jnp.broadcast_to(jnp.eye(3, dtype=dtype), cx.shape)
    top = jnp.concatenate([Ic - m[:, None, None] * (cx @ cx), m[:, None, None] * cx], -1)
    bot = jnp.concatenate([-m[:, None, None] * cx, m[:, None, None] * eye], -1)
    return jnp.concatenate([top, bot], -2), c


class _Kin(eqx.Module):
    qw: Array
    pw: Array
    S: Array
    I: Array
    com: Array
    V: Array  # body spatial velocities (J, 6)


def _kinematics(model: Model, q, qd, welded_rotations=None) -> _Kin:
    qw, pw = joint_frames(model, q, welded_rotations)
    S = _dof_axes(model, qw, pw)
    I, c = spatial_inertias(model, qw, pw)
    A = jnp.asarray(model.tables.body_dof, q.dtype)
    V = A @ (S * qd[:, None])
    return _Kin(qw, pw, S, I, c, V)


def _mass_matrix(model: Model, k: _Kin, extra=None):
    """CRBA; ``extra (J, 6, 6)`` is added to the bodies' inertias (the implicit contact damping)."""
    tb = model.tables
    dj = np.asarray(model.dof_joint, int)
    I = k.I if extra is None else k.I + extra
    Icomp = jnp.einsum("ab,bij->aij", jnp.asarray(tb.descendant, k.I.dtype), I)
    Q = jnp.einsum("kij,kj->ki", Icomp[dj], k.S)
    R = Q @ k.S.T  # R[k, l] = S_l . Ic(joint k) S_k
    M = jnp.where(tb.dof_dof, R, 0.0) + jnp.where(tb.dof_dof.T & ~tb.same, R.T, 0.0)
    return M + jnp.diag(jnp.asarray(model.armature, M.dtype))


def _bias(model: Model, k: _Kin, qd, gravity, f_ext=None):
    """RNEA at ``qdd = 0``, less the generalized forces of the bodies' external spatial forces
    ``f_ext (J, 6)`` (about the origin)."""
    tb = model.tables
    dtype = qd.dtype
    Sq = k.S * qd[:, None]
    J = model.num_joints
    root_trans = jnp.sum(jnp.where((tb.dof_kind == 0)[:, None], Sq, 0.0), axis=0)
    ext = jnp.concatenate([k.V, jnp.zeros((1, 6), dtype), root_trans[None]], 0)
    par = np.where(tb.dof_parent == -1, J, np.where(tb.dof_parent == -2, J + 1, tb.dof_parent))
    c = _cross_motion(ext[par], Sq)
    A = jnp.asarray(tb.body_dof, dtype)
    a_g = jnp.zeros(6, dtype).at[4].set(gravity)
    acc = A @ c + a_g[None]
    h = jnp.einsum("jab,jb->ja", k.I, k.V)
    F = jnp.einsum("jab,jb->ja", k.I, acc) + _cross_force(k.V, h)
    if f_ext is not None:
        F = F - f_ext
    return jnp.sum(A * (F @ k.S.T), axis=0)


def tree_solve(model: Model, M, b):
    """``M^{-1} b`` for a mass matrix with the sparsity of the model's tree (entry ``k, l`` nonzero
    only where one DOF is above the other), by the sparse ``L^T L`` factorisation of Featherstone
    (2008, sec. 6.5): ``sum over DOFs of depth^2`` operations instead of the dense ``n^3 / 3``,
    unrolled over the static tree (on humanoid3d, 1.5 us per system at batch 1024 against 6.6 us
    for ``cho_factor`` + ``cho_solve``, for about 4.6 s more compile time). Its derivative is
    the solve's own (``db = M^{-1} dx``, ``dM = -db x^T``), not the unrolled steps'.

    Arguments:
        model: the articulated-body :class:`Model` (:func:`make_model`).
        M: the mass matrix ``(nv, nv)``.
        b: the right-hand side ``(nv,)``.

    Returns:
        ``M^{-1} b``.
    """
    return _tree_solve(model.tables.dof_ancestors, M, b)


def _ltl_solve(anc, M, b):
    n = len(anc)
    H = {}
    for k in range(n):
        H[k, k] = M[k, k]
        for i in anc[k]:
            H[k, i] = M[k, i]
    for k in reversed(range(n)):
        H[k, k] = jnp.sqrt(H[k, k])
        for i in anc[k]:
            H[k, i] = H[k, i] / H[k, k]
        for i in anc[k]:
            for j in (i,) + anc[i]:
                H[i, j] = H[i, j] - H[k, i] * H[k, j]
    x = [b[k] for k in range(n)]
    for k in reversed(range(n)):  # L^T y = b
        x[k] = x[k] / H[k, k]
        for i in anc[k]:
            x[i] = x[i] - H[k, i] * x[k]
    for k in range(n):  # L x = y
        for i in anc[k]:
            x[k] = x[k] - H[k, i] * x[i]
        x[k] = x[k] / H[k, k]
    return jnp.stack(x)


@functools.partial(jax.custom_vjp, nondiff_argnums=(0,))
def _tree_solve(anc, M, b):
    return _ltl_solve(anc, M, b)


def _tree_solve_fwd(anc, M, b):
    x = _ltl_solve(anc, M, b)
    return x, (M, x)


def _tree_solve_bwd(anc, res, x_bar):
    M, x = res
    b_bar = _ltl_solve(anc, M, x_bar)  # M is symmetric
    return -jnp.outer(b_bar, x), b_bar


_tree_solve.defvjp(_tree_solve_fwd, _tree_solve_bwd)


def mass_matrix(model: Model, q):
    """The joint-space mass matrix ``(nv, nv)`` at ``q`` (armature included).

    Arguments:
        model: the articulated-body :class:`Model` (:func:`make_model`).
        q: generalized coordinates ``(nq,)``.

    Returns:
        ``M (nv, nv)``.
    """
    return _mass_matrix(model, _kinematics(model, q, jnp.zeros(model.nv, q.dtype)))


def bias_forces(model: Model, q, qd, gravity_mps2=9.81):
    """Coriolis, centrifugal and gravity forces ``C(q, qd) (nv,)``: ``M qdd + C = tau``.

    Arguments:
        model: the articulated-body :class:`Model` (:func:`make_model`).
        q: generalized coordinates ``(nq,)``.
        qd: velocities ``(nv,)``.
        gravity_mps2: gravity, m/s^2.

    Returns:
        ``C (nv,)``.
    """
    return _bias(model, _kinematics(model, q, qd), qd, jnp.asarray(gravity_mps2, q.dtype))


def momentum(model: Model, q, qd):
    """Whole-body spatial momentum about the world origin: ``(angular (3,), linear (3,))``.

    Arguments:
        model: the articulated-body :class:`Model` (:func:`make_model`).
        q: generalized coordinates ``(nq,)``.
        qd: velocities ``(nv,)``.

    Returns:
        ``(angular (3,), linear (3,))``.
    """
    k = _kinematics(model, q, qd)
    h = jnp.sum(jnp.einsum("jab,jb->ja", k.I, k.V), axis=0)
    return h[:3], h[3:]


def energy(model: Model, q, qd, gravity_mps2=9.81):
    """Kinetic and potential energy (J): ``0.5 qd^T M qd`` (without armature) and ``sum m g y``.

    Arguments:
        model: the articulated-body :class:`Model` (:func:`make_model`).
        q: generalized coordinates ``(nq,)``.
        qd: velocities ``(nv,)``.
        gravity_mps2: gravity, m/s^2.

    Returns:
        ``(kinetic, potential)``, joules.
    """
    k = _kinematics(model, q, qd)
    ke = 0.5 * jnp.sum(k.V * jnp.einsum("jab,jb->ja", k.I, k.V))
    pe = jnp.sum(jnp.asarray(model.masses_kg, q.dtype) * gravity_mps2 * k.com[:, 1])
    return ke, pe


def integrate_positions(model: Model, q, qd, dt):
    """``q`` advanced by velocities ``qd`` over ``dt`` (quaternions by the exponential map).

    Arguments:
        model: the articulated-body :class:`Model` (:func:`make_model`).
        q: generalized coordinates ``(nq,)``.
        qd: velocities ``(nv,)``.
        dt: seconds.

    Returns:
        The advanced coordinates ``(nq,)``.
    """
    ball, hinge, qs, vs, _ = joint_index_tables(model)
    out = q
    if model.joint_types[0] == "free":
        out = out.at[0:3].add(dt * qd[0:3])
        out = out.at[3:7].set(quat.normalize(quat.multiply(q[3:7], quat.from_rotvec(dt * qd[3:6]))))
    if len(ball):
        qi = qs[ball][:, None] + np.arange(4)
        qb = quat.multiply(q[qi], quat.from_rotvec(dt * qd[vs[ball][:, None] + np.arange(3)]))
        out = out.at[qi].set(quat.normalize(qb))
    if len(hinge):
        out = out.at[qs[hinge]].add(dt * qd[vs[hinge]])
    return out


# --- contact -------------------------------------------------------------------------------------

def local_rates(q0, q1, dt):
    """Angular velocities in the child's frame ``(..., 3)`` that turn local rotations ``q0`` into
    ``q1`` in ``dt`` seconds."""
    return quat.to_rotvec(quat.multiply(quat.conjugate(q0), q1)) / dt


def _point_velocity(V, x):
    """Velocity of world points ``x`` on bodies of spatial velocity ``V`` (about the origin)."""
    return V[..., 3:] + jnp.cross(V[..., :3], x)


def _by_body(model: Model, joints, dtype):
    """The constant 0/1 matrix ``(J, N)`` that sums ``N`` entries carried by ``joints`` by body."""
    onehot = np.zeros((model.num_joints, len(joints)))
    onehot[np.asarray(joints, int), np.arange(len(joints))] = 1.0
    return jnp.asarray(onehot, dtype)


def _on_bodies(model: Model, joints, x, f, dtype):
    """Spatial forces ``(J, 6)`` about the origin on the bodies of world forces ``f (N, 3)`` at
    points ``x (N, 3)`` carried by ``joints (N,)``."""
    return _by_body(model, joints, dtype) @ jnp.concatenate([jnp.cross(x, f), f], -1)


def _contact_centres(model: Model, qw, pw):
    """World centres ``(..., P, 3)`` of the ground-contact spheres at joint frames ``qw, pw``."""
    pj = np.asarray(model.point_joint, int)
    at = pw[..., pj, :]
    return at + quat.rotate(qw[..., pj, :], jnp.broadcast_to(jnp.asarray(model.point_local_m, pw.dtype), at.shape))


def ground_points(model: Model, q, welded_rotations=None):
    """The contact spheres' lowest points ``(P, 3)`` at ``q`` (a height below 0: in the ground).

    Arguments:
        model: the articulated-body :class:`Model` (:func:`make_model`).
        q: generalized coordinates ``(nq,)``.
        welded_rotations: local rotations of welded joints ``(J, 4)``, or None.

    Returns:
        Points ``(P, 3)``, metres.
    """
    return ground_points_at(model, *joint_frames(model, q, welded_rotations))


def ground_points_at(model: Model, qw, pw):
    """The contact spheres' lowest points ``(..., P, 3)`` at the joints' world rotations ``qw (..., J,
    4)`` and positions ``pw (..., J, 3)`` (of a pose: :func:`~anticipax.fk_transforms`)."""
    centres = _contact_centres(model, qw, pw)
    down = jnp.asarray(model.point_radius_m, pw.dtype)[:, None] * jnp.array([[0.0, 1.0, 0.0]], pw.dtype)
    return centres - jnp.broadcast_to(down, centres.shape)


def lowest_points(model: Model, q):
    """Heights ``(P,)`` of the contact spheres' lowest points at ``q`` (below 0: in the ground).

    Arguments:
        model: the articulated-body :class:`Model` (:func:`make_model`).
        q: generalized coordinates ``(nq,)``.

    Returns:
        Heights ``(P,)``, metres.
    """
    return ground_points(model, q)[:, 1]


def _ground(model: Model, p: SimParams, k: _Kin, anchor):
    """Ground forces ``(P, 3)`` at the contact points ``x (P, 3)``, the normal forces, the new
    friction anchors, and the extra body inertias ``(J, 6, 6)`` of the normal damping that the step
    takes implicitly."""
    pj = np.asarray(model.point_joint, int)
    dtype = k.pw.dtype
    x = ground_points_at(model, k.qw, k.pw)
    v = _point_velocity(k.V[pj], x)
    depth = -x[:, 1]
    # the spring and the damper are both implicit (linearly implicit Euler): the spring pushes
    # from the depth the step ends at, k (depth - dt v_y), and both act on the step's velocity
    # through the extra inertias below, so a stiff ground does not ring at the step's rate
    spring = p.ground_stiffness_npm * (depth - p.dt_s * v[:, 1])
    # pressing: the spring beats the damper's pull, so the contact pushes
    active = (depth > 0) & (spring - p.ground_damping_nspm * v[:, 1] > 0)
    fn = jnp.where(active, spring - p.ground_damping_nspm * v[:, 1], 0.0)
    touching = depth > 0
    flat = jnp.array([[1.0, 0.0, 1.0]], dtype)
    # the friction spring to the anchor, implicit as the normal one while the contact sticks
    trial = -(p.ground_stiffness_npm * (x - anchor + p.dt_s * v) + p.friction_damping_nspm * v) * flat
    mag = quat.safe_norm(trial)
    cap = p.friction * fn
    slipping = mag > cap
    scale = jnp.where(slipping, cap / jnp.where(mag > 0, mag, 1.0), 1.0)
    ft = jnp.where(touching[:, None], trial * scale[:, None], 0.0)
    # a sliding contact's anchor moves to where the spring alone gives the friction it has; a
    # sticking one's stays; off the ground it follows the point
    new_anchor = jnp.where(touching[:, None], jnp.where(slipping[:, None], x + ft / p.ground_stiffness_npm, anchor), x)
    new_anchor = new_anchor * flat
    force = ft + fn[:, None] * jnp.array([[0.0, 1.0, 0.0]], dtype)
    # the normal spring and damping, implicit: a point's vertical velocity is v_y = (A[b] S) . w
    # with the spatial vector w = [x cross e_y; e_y], so dt sum_p (c + dt k) J_y^T J_y is the CRBA
    # of the extra body "inertias" dt sum_{p on b} (c + dt k) w w^T
    # (and likewise along x and z for the friction springs of the contacts that stick)
    def extra(axis, c):
        e = jnp.broadcast_to(jnp.eye(3, dtype=dtype)[axis][None], x.shape)
        w = jnp.concatenate([jnp.cross(x, e), e], -1)
        return c[:, None] * (w[:, :, None] * w[:, None, :]).reshape(-1, 36)

    stiff = p.dt_s * p.ground_stiffness_npm
    c_n = jnp.where(active, p.ground_damping_nspm + stiff, 0.0)
    c_t = jnp.where(touching & ~slipping, p.friction_damping_nspm + stiff, 0.0)
    per_point = extra(1, c_n) + extra(0, c_t) + extra(2, c_t)
    W = (_by_body(model, pj, dtype) @ per_point).reshape(-1, 6, 6)
    return force, x, fn, new_anchor, p.dt_s * W


def _closest_on_shapes(model: Model, k: _Kin, b):
    """Closest point of each collision shape to point ``b``, and the shapes' radii."""
    sh = model.shapes
    sj = np.asarray(sh.joint, int)
    dtype = k.pw.dtype
    b = jnp.broadcast_to(b, (len(sj), 3))
    R = quat.to_matrix(k.qw[sj])
    centre = k.pw[sj] + jnp.einsum("sab,sb->sa", R, jnp.asarray(sh.center_local_m, dtype))
    size = jnp.asarray(sh.size_m, dtype)
    axis = jnp.einsum("sab,sb->sa", R, jnp.asarray(sh.axis_local, dtype))
    # capsule: the closest point of its segment
    on_seg, _ = point_segment(b, centre - axis * size[:, 1:2], centre + axis * size[:, 1:2])
    # box: the point clamped into it, in its (the joint's) frame
    local = jnp.einsum("sba,sb->sa", R, b - centre)
    on_box = centre + jnp.einsum("sab,sb->sa", R, jnp.clip(local, -size, size))
    kind = np.array([{"sphere": 0, "capsule": 1, "box": 2}[x] for x in sh.kind])
    cp = jnp.where((kind == 1)[:, None], on_seg, jnp.where((kind == 2)[:, None], on_box, centre))
    radius = jnp.where(kind == 2, 0.0, size[:, 0])
    return cp, radius


def _ball_contact(model: Model, p: SimParams, k: _Kin, ball: Ball, bpos, bvel):
    dtype = bpos.dtype
    cp, rs = _closest_on_shapes(model, k, bpos)
    d_vec = bpos[None] - cp
    d = quat.safe_norm(d_vec)
    n = d_vec / jnp.maximum(d, 1e-9)[:, None]
    depth = ball.radius_m + rs - d
    x = cp + n * rs[:, None]
    sj = np.asarray(model.shapes.joint, int)
    v_rel = bvel[None] - _point_velocity(k.V[sj], x)
    vn = jnp.sum(v_rel * n, -1)
    ln_e = jnp.log(jnp.clip(p.restitution, 1e-3, 1.0))
    zeta = -ln_e / jnp.sqrt(jnp.pi**2 + ln_e**2)
    c = 2.0 * zeta * jnp.sqrt(p.ball_stiffness_npm * ball.mass_kg)
    touching = depth > 0
    fn = jnp.where(touching, jnp.maximum(p.ball_stiffness_npm * depth - c * vn, 0.0), 0.0)
    vt = v_rel - vn[:, None] * n
    vt_n = quat.safe_norm(vt)
    # Coulomb friction, capped so it cannot reverse the sliding in one step (a stiff viscous limit)
    ft_mag = jnp.minimum(p.ball_friction * fn, 0.5 * ball.mass_kg / p.dt_s * vt_n)
    ft = -ft_mag[:, None] * vt / jnp.maximum(vt_n, 1e-9)[:, None]
    f_ball = fn[:, None] * n + ft  # on the ball, from each shape
    return f_ball, x, c, jnp.any(touching)


def _ball_velocity(p: SimParams, ball: Ball, bpos, bvel, on_ball, damping):
    """The ball's velocity after the step: the body's forces ``on_ball`` and gravity, and the
    ground as a normal spring-damper (stiffness ``ground_stiffness_npm``, ``damping``; None: no
    ground), implicit like the body's ground contacts (a light ball on a stiff ground would ring)."""
    dtype = bpos.dtype
    dt, m, k = p.dt_s, ball.mass_kg, p.ground_stiffness_npm
    g = jnp.array([0.0, -1.0, 0.0], dtype) * p.gravity_mps2 * ball.gravity
    free = bvel + dt * (on_ball / m + g)
    if damping is None:
        return free
    depth = ball.radius_m - bpos[1]
    # m v' = m v_free + dt (k (depth - dt v') - c v'): solved for v'
    vy = (m * free[1] + dt * k * depth) / (m + dt * damping + dt * dt * k)
    pushes = (depth > 0) & (k * (depth - dt * vy) - damping * vy > 0)
    return free.at[1].set(jnp.where(pushes, vy, free[1]))


# --- control -------------------------------------------------------------------------------------

def _pd(model: Model, p: SimParams, q, qd, target_q, target_w, gain_scale):
    """PD torques ``(nv,)`` toward local rotations ``target_q (J, 4)`` at local angular velocities
    ``target_w (J, 3)`` (child frame), and the joint-limit springs."""
    ball, hinge, qs, vs, _ = joint_index_tables(model)
    dtype = q.dtype
    err = jnp.zeros(model.nv, dtype)
    rate = jnp.zeros(model.nv, dtype)
    excess = jnp.zeros(model.nv, dtype)
    lo, hi = jnp.asarray(model.limit_lo, dtype), jnp.asarray(model.limit_hi, dtype)
    if len(ball):
        vi = vs[ball][:, None] + np.arange(3)
        qb = quat.normalize(q[qs[ball][:, None] + np.arange(4)])
        e = quat.to_rotvec(quat.multiply(quat.conjugate(qb), target_q[ball]))
        err = err.at[vi].set(e)
        rate = rate.at[vi].set(target_w[ball])
        if model.limit_centre is not None:  # the limits bound the rotation from their centre
            qb = quat.multiply(quat.conjugate(quat.from_rotvec(jnp.asarray(model.limit_centre, dtype)[ball])), qb)
        rv = quat.to_rotvec(qb)
        excess = excess.at[vi].set(jnp.maximum(rv - hi[ball], 0.0) + jnp.minimum(rv - lo[ball], 0.0))
    if len(hinge):
        ax = _unit_axes(model, dtype)[hinge]
        theta_t = hinge_angles(model, target_q)
        theta = q[qs[hinge]]
        e = jnp.arctan2(jnp.sin(theta_t - theta), jnp.cos(theta_t - theta))
        err = err.at[vs[hinge]].set(e)
        rate = rate.at[vs[hinge]].set(jnp.sum(target_w[hinge] * ax, -1))
        w2 = ax * ax
        h_lo, h_hi = jnp.sum(lo[hinge] * w2, -1), jnp.sum(hi[hinge] * w2, -1)
        excess = excess.at[vs[hinge]].set(jnp.maximum(theta - h_hi, 0.0) + jnp.minimum(theta - h_lo, 0.0))
    gi = jnp.asarray(model.gain_inertia, dtype)
    dt = p.dt_s
    kp = p.stiffness_per_s2 * gain_scale * gi
    kd = 2.0 * p.damping_ratio * jnp.sqrt(p.stiffness_per_s2 * gain_scale) * gi
    # stable PD (Tan, Liu and Turk 2011): the servo acts on the state at the end of the step, so
    # its explicit part is kp (e - dt qd) + kd (rate - qd) and dt kd + dt^2 kp joins the mass
    # matrix's diagonal (the step clips the torque this gives to the joint's limit)
    explicit = kp * (err - dt * qd) + kd * (rate - qd)
    k_lim = p.limit_stiffness * p.stiffness_per_s2 * gi
    tau_limit = -k_lim * jnp.where(excess != 0, excess + dt * qd, 0.0)
    return explicit, dt * kd + dt * dt * kp, tau_limit, jnp.where(excess != 0, dt * dt * k_lim, 0.0)


def _gain_scale(p: SimParams, t, hit_time):
    # before the hit (hit_time is +inf) the ramp reads 0 s: the infinite time would make its
    # gradient with respect to impact_restore_s 0 * inf = NaN
    hit = jnp.isfinite(hit_time)
    since = jnp.where(hit, t - hit_time, 0.0)
    ramp = jnp.clip((since - p.impact_hold_s) / jnp.maximum(p.impact_restore_s, 1e-6), 0.0, 1.0)
    dropped = jnp.where(hit & (since >= 0), 1.0 - ramp, 0.0)
    return 1.0 - (1.0 - p.impact_drop) * dropped


def _cast(tree, dtype):
    return jax.tree.map(lambda x: jnp.asarray(x, dtype), tree)


# --- the step ------------------------------------------------------------------------------------

def initial_state(model: Model, q, qd=None, ball_pos=None, ball_vel=None, t_s=0.0) -> SimState:
    """A state at ``q`` (velocities ``qd``, default zero) with friction anchors under the contact
    points and the ball at ``ball_pos``/``ball_vel`` (default far above, at rest).

    Arguments:
        model: the articulated-body :class:`Model` (:func:`make_model`).
        q: generalized coordinates ``(nq,)``.
        qd: velocities ``(nv,)`` (default zero).
        ball_pos: the ball's position ``(3,)``.
        ball_vel: its velocity ``(3,)``.
        t_s: the state's time, seconds.

    Returns:
        The :class:`SimState`.
    """
    q = jnp.asarray(q)
    dtype = q.dtype
    qd = jnp.zeros(model.nv, dtype) if qd is None else jnp.asarray(qd, dtype)
    qw, pw = joint_frames(model, q)
    anchor = _contact_centres(model, qw, pw) * jnp.array([[1.0, 0.0, 1.0]], dtype)
    bp = jnp.array([0.0, 1e3, 0.0], dtype) if ball_pos is None else jnp.asarray(ball_pos, dtype)
    bv = jnp.zeros(3, dtype) if ball_vel is None else jnp.asarray(ball_vel, dtype)
    t = jnp.asarray(t_s, dtype)
    return SimState(q, qd, anchor, bp, bv, t, jnp.asarray(jnp.inf, dtype), jnp.zeros(3, dtype))


def no_ball(dtype=jnp.float32) -> Ball:
    """A ball that never arrives (for rollouts without a threat).

    Arguments:
        dtype: the float type.

    Returns:
        A :class:`Ball` far away and at rest.
    """
    return Ball(jnp.asarray(0.0, dtype), jnp.asarray(1.0, dtype), jnp.asarray(0.0, dtype))


def step(model: Model, params: SimParams, state: SimState, target_q, target_w, ball: Ball, *,
         contact: bool = True, push_n=None) -> tuple[SimState, Forces]:
    """One time step of ``params.dt_s``: PD torques toward ``target_q (J, 4)`` (local rotations;
    welded joints take them as they are) at rates ``target_w (J, 3)``, ground and ball contact
    (``contact=False``: neither, for free flight), gravity, joint damping and limits, and
    ``push_n (J, 3)``, world forces on the bodies at their centres of mass (MuJoCo's
    ``xfrc_applied`` forces; a welded joint's goes to the body it is welded into).

    Arguments:
        model: the articulated-body :class:`Model` (:func:`make_model`).
        params: the :class:`SimParams`.
        state: the :class:`SimState`.
        target_q: the servos' target local rotations ``(J, 4)``.
        target_w: their target rates ``(J, 3)``.
        ball: the :class:`Ball`.
        contact: include ground contact.
        push_n: external forces ``(J, 3)``, newtons, at the bodies' centres of mass, or None.

    Returns:
        ``(state, forces)``: the next :class:`SimState` and the step's :class:`Forces`.
    """
    dt = params.dt_s
    dtype = state.q.dtype
    params, ball = _cast(params, dtype), _cast(ball, dtype)
    q, qd = state.q, state.qd
    k = _kinematics(model, q, qd, target_q)
    scale = _gain_scale(params, state.t_s, state.hit_time_s)
    tau_explicit, pd_implicit, tau_lim, lim_implicit = _pd(model, params, q, qd, target_q, target_w, scale)
    damping = jnp.asarray(model.damping, dtype)
    bvel = state.ball_vel_mps
    if contact:
        g_force, g_x, g_n, anchor, W = _ground(model, params, k, state.anchor_m)
        f_ball, b_x, ball_damping, hit = _ball_contact(model, params, k, ball, state.ball_pos_m, bvel)
        f_ext = (_on_bodies(model, model.point_joint, g_x, g_force, dtype)
                 - _on_bodies(model, model.shapes.joint, b_x, f_ball, dtype))
        on_ball = jnp.sum(f_ball, 0)
    else:
        anchor, g_n, f_ext, W = state.anchor_m, jnp.zeros(len(model.point_joint), dtype), None, None
        on_ball, hit, ball_damping = jnp.zeros(3, dtype), jnp.asarray(False), None
    if push_n is not None:
        push_n = jnp.asarray(push_n, dtype)
        f_push = jnp.concatenate([jnp.cross(k.com, push_n), push_n], -1)  # about the origin, as _on_bodies
        f_ext = f_push if f_ext is None else f_ext + f_push
    M = _mass_matrix(model, k, W)
    C = _bias(model, k, qd, params.gravity_mps2, f_ext)
    passive = tau_lim - C - damping * qd

    def solve(tau, implicit):
        Md = M + jnp.diag(dt * damping + lim_implicit + implicit)
        if params.solver == "tree":
            return tree_solve(model, Md, tau + passive)
        return jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(Md, lower=True), tau + passive)

    # the torque limits: the step is solved with every servo free, and the servos whose torque
    # (their explicit part less the implicit part's share of the acceleration) passes the limit are
    # then held at it, a constant torque, in a second solve (one active-set iteration: judged on
    # the explicit part alone, a servo whose implicit part would keep it inside its limit was taken
    # as saturated, and an ankle on a stiff ground chattered between the two)
    lim = jnp.asarray(model.torque_limit, dtype)
    free_tau = tau_explicit - pd_implicit * solve(tau_explicit, pd_implicit)
    saturated = jnp.abs(free_tau) >= lim
    tau_pd = jnp.where(saturated, jnp.clip(free_tau, -lim, lim), tau_explicit)
    qdd = solve(tau_pd, jnp.where(saturated, 0.0, pd_implicit))
    qd_new = qd + dt * qdd
    q_new = integrate_positions(model, q, qd_new, dt)
    bvel_new = _ball_velocity(params, ball, state.ball_pos_m, bvel, on_ball, ball_damping)
    bpos_new = state.ball_pos_m + dt * bvel_new
    t_new = state.t_s + dt
    hit_time = jnp.where(hit & jnp.isinf(state.hit_time_s), state.t_s, state.hit_time_s)
    new = SimState(q_new, qd_new, anchor, bpos_new, bvel_new, t_new, hit_time, state.impulse_ns + dt * on_ball)
    depth = -g_x[:, 1] if contact else jnp.zeros(len(model.point_joint), dtype)
    return new, Forces(tau_pd, g_n, on_ball, scale, depth)


def rollout(model: Model, params: SimParams, state: SimState, target_q, target_w=None, ball: Ball | None = None,
            *, contact: bool = True, push_n=None):
    """``N`` steps under ``lax.scan``, with per-step targets ``target_q (N, J, 4)`` and rates
    ``target_w (N, J, 3)`` (default: the targets' own finite-difference rates). Returns the final
    state and the trajectory as a :class:`SimState` with a leading ``N`` axis (the state after each
    step).

    Arguments:
        model: the articulated-body :class:`Model` (:func:`make_model`).
        params: the :class:`SimParams`.
        state: the start :class:`SimState`.
        target_q: per-step targets ``(N, J, 4)``.
        target_w: per-step rates ``(N, J, 3)`` (default the targets' own).
        ball: the :class:`Ball` (default none).
        contact: include ground contact.
        push_n: per-step external forces ``(N, J, 3)`` at the bodies' centres of mass
            (:func:`step`), or None.

    Returns:
        ``(final state, trajectory)``: the :class:`SimState` after the last step, and the states
        after each step with a leading ``N`` axis.
    """
    dtype = state.q.dtype
    target_q = jnp.asarray(target_q, dtype)
    if target_w is None:
        target_w = local_rates(target_q, jnp.concatenate([target_q[1:], target_q[-1:]], 0), params.dt_s)
    ball = no_ball(dtype) if ball is None else ball

    def body(s, xs):
        tq, tw, push = xs
        s2, _ = step(model, params, s, tq, tw, ball, contact=contact, push_n=push)
        return s2, s2

    push = None if push_n is None else jnp.asarray(push_n, dtype)
    return jax.lax.scan(body, state, (target_q, jnp.asarray(target_w, dtype), push))
