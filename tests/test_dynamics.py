"""The integrator against MuJoCo (the ``mujoco`` package) on the exported MJCF of the same
character, in float64: mass matrix and bias forces, free flight, a swinging chain's energy, bodies
coming to rest on the ground; momentum exchange with the ball; 1000 random impacts; a ragdoll that
falls; gradients through 240 steps against finite differences."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import anticipax as ax
from anticipax import dynamics as dyn
from anticipax._src.dynamics import physics

mujoco = pytest.importorskip("mujoco", reason="the dynamics tests compare with MuJoCo: pip install -e .[test]")

DT = dyn.DEFAULT_DT_S


@pytest.fixture(scope="module")
def humanoid(default_character):
    character, clip = default_character
    return character, clip, dyn.make_model(character)


def _mj(xml):
    mm = mujoco.MjModel.from_xml_string(xml)
    return mm, mujoco.MjData(mm)


def _rest_q(model, height=0.0):
    q = np.zeros(model.nq)
    for j, t in enumerate(model.joint_types):
        s = model.q_start[j]
        if t == "free":
            q[s + 1] = height
            q[s + 3] = 1.0
        elif t == "ball":
            q[s] = 1.0
    return q


def _random_q(model, rng, height=1.0, spread=0.4):
    q = _rest_q(model, height)
    for j, t in enumerate(model.joint_types):
        s = model.q_start[j]
        if t == "free":
            r = rng.normal(size=4)
            q[s + 3:s + 7] = r / np.linalg.norm(r)
        elif t == "ball":
            r = np.r_[1.0, spread * rng.normal(size=3)]
            q[s:s + 4] = r / np.linalg.norm(r)
        elif t == "hinge":
            q[s] = spread * rng.normal()
    return q


def _lowest_jax(model, q):
    """Height of the lowest point of the collision shapes' contact spheres."""
    return jnp.min(physics.lowest_points(model, q))


def _lowest(model, q):
    return float(_lowest_jax(model, jnp.asarray(q)))


def _hold(model, q, n):
    """Targets that hold the pose of ``q`` for ``n`` steps."""
    tq = dyn.local_pose(model, jnp.asarray(q)).rotations
    return jnp.broadcast_to(tq, (n, model.num_joints, 4)), jnp.zeros((n, model.num_joints, 3))


def test_mjcf_export_is_the_same_body(humanoid):
    character, _, model = humanoid
    mm, _ = _mj(dyn.to_mjcf(character, ball=(0.1, 0.5)))
    assert mm.nv == model.nv + 6 and mm.nq == model.nq + 7  # the ball is a free body
    ids = [mujoco.mj_name2id(mm, mujoco.mjtObj.mjOBJ_BODY, n) for n in model.names]
    assert min(ids) > 0
    np.testing.assert_allclose(mm.body_mass[ids], np.asarray(character.body.masses_kg), rtol=1e-9)
    np.testing.assert_allclose(mm.body_ipos[ids], np.asarray(character.body.com_local_m), atol=1e-9)
    # principal moments of each segment's inertia
    for j, b in enumerate(ids):
        if character.body.masses_kg[j] > 0:
            np.testing.assert_allclose(np.sort(mm.body_inertia[b]), np.linalg.eigvalsh(np.asarray(character.body.inertia_local[j])),
                                       rtol=1e-7)
    kinds = {"sphere": mujoco.mjtGeom.mjGEOM_SPHERE, "capsule": mujoco.mjtGeom.mjGEOM_CAPSULE, "box": mujoco.mjtGeom.mjGEOM_BOX}
    body_geoms = [g for g in range(mm.ngeom) if mm.geom_bodyid[g] in ids]
    assert sorted(int(t) for t in mm.geom_type[body_geoms]) == sorted(int(kinds[k]) for k in model.shapes.kind)
    jt = {"free": mujoco.mjtJoint.mjJNT_FREE, "ball": mujoco.mjtJoint.mjJNT_BALL, "hinge": mujoco.mjtJoint.mjJNT_HINGE}
    for j, t in enumerate(model.joint_types):
        jid = mujoco.mj_name2id(mm, mujoco.mjtObj.mjOBJ_JOINT, model.names[j])
        assert (jid < 0) if t == "fixed" else (mm.jnt_type[jid] == jt[t])
    # the knee's range is the character file's (radians)
    knee = mujoco.mj_name2id(mm, mujoco.mjtObj.mjOBJ_JOINT, "right_knee")
    np.testing.assert_allclose(mm.jnt_range[knee], [-3.14, 0.0])


def test_bad_arguments_are_named(humanoid):
    character, _, _ = humanoid
    with pytest.raises(ValueError, match="ball must be"):
        dyn.to_mjcf(character, ball=(0.0, 1.0))
    with pytest.raises(ValueError, match="armature_kgm2"):
        dyn.make_model(character, armature_kgm2=-1.0)
    with pytest.raises(ValueError, match="dt_s"):
        dyn.SimParams(dt_s=0.5)
    with pytest.raises(ValueError, match="solver must be one of"):
        dyn.SimParams(solver="lu")


def test_mass_matrix_and_bias_forces_match_mujoco(humanoid, rng):
    """M and C equal MuJoCo's (mj_fullM, qfrc_bias) to 1e-10 of their size in random states, and
    the tree-sparse solve of M x = C equals LAPACK's to 1e-9."""
    character, _, model = humanoid
    mm, md = _mj(dyn.to_mjcf(character, limits=False, ground=False))
    qi, vi = dyn.mujoco_indices(model, mm)
    M_fn = jax.jit(lambda q: dyn.mass_matrix(model, q))
    C_fn = jax.jit(lambda q, qd: dyn.bias_forces(model, q, qd))
    solve = jax.jit(lambda M, b: physics.tree_solve(model, M, b))
    for _ in range(4):
        q, qd = _random_q(model, rng, spread=0.6), rng.normal(size=model.nv)
        dyn.to_mujoco_state(model, mm, md, q, qd)
        mujoco.mj_forward(mm, md)
        M_mj = np.zeros((mm.nv, mm.nv))
        mujoco.mj_fullM(mm, md, M_mj)
        M = np.asarray(M_fn(jnp.asarray(q)))
        np.testing.assert_allclose(M, M_mj[np.ix_(vi, vi)], atol=1e-10 * np.abs(M).max())
        C = np.asarray(C_fn(jnp.asarray(q), jnp.asarray(qd)))
        np.testing.assert_allclose(C, md.qfrc_bias[vi], atol=1e-10 * np.abs(C).max())
        # the tree-sparse solve against LAPACK on the same matrix
        x = np.asarray(solve(jnp.asarray(M), jnp.asarray(C)))
        np.testing.assert_allclose(x, np.linalg.solve(M, C), rtol=1e-9, atol=1e-9 * np.abs(x).max())


def _mj_rollout(model, mm, md, n):
    out = []
    for _ in range(n):
        mujoco.mj_step(mm, md)
        out.append(dyn.from_mujoco_state(model, mm, md))
    return np.array([o[0] for o in out]), np.array([o[1] for o in out])


def test_free_flight_matches_mujoco_and_conserves_momentum(humanoid, rng):
    """1 s of tumbling without gravity or contact (the default tree-sparse solve and the dense one):
    joint trajectories agree with MuJoCo to 1e-7,
    and linear and angular momentum stay within 0.5 % of their size in both (semi-implicit Euler
    in joint coordinates conserves them only to O(dt): 0.2 % here)."""
    character, _, model = humanoid
    mm, md = _mj(dyn.to_mjcf(character, limits=False, ground=False, gravity_mps2=0.0))
    q0, qd0 = _random_q(model, rng, height=5.0), 2.0 * rng.normal(size=model.nv)
    dyn.to_mujoco_state(model, mm, md, q0, qd0)
    n = int(round(1.0 / DT))
    q_mj, qd_mj = _mj_rollout(model, mm, md, n)
    tq, tw = _hold(model, q0, n)
    for solver in ("tree", "cholesky"):  # the default tree-sparse solve and the dense one
        params = dyn.SimParams(stiffness_per_s2=0.0, limit_stiffness=0.0, gravity_mps2=0.0, solver=solver)
        _, traj = jax.jit(lambda s: dyn.rollout(model, params, s, tq, tw, contact=False))(
            dyn.initial_state(model, jnp.asarray(q0), jnp.asarray(qd0)))
        q = np.asarray(traj.q)
        assert np.abs(q - q_mj).max() < 1e-7, (solver, np.abs(q - q_mj).max())
    mom = jax.jit(jax.vmap(lambda q, qd: jnp.concatenate(dyn.momentum(model, q, qd))))
    h0 = np.asarray(jnp.concatenate(dyn.momentum(model, jnp.asarray(q0), jnp.asarray(qd0))))
    for h in (np.asarray(mom(traj.q, traj.qd)), np.asarray(mom(jnp.asarray(q_mj), jnp.asarray(qd_mj)))):
        assert np.abs(h[:, :3] - h0[:3]).max() < 5e-3 * np.linalg.norm(h0[:3])  # angular, about the origin
        assert np.abs(h[:, 3:] - h0[3:]).max() < 5e-3 * np.linalg.norm(h0[3:])  # linear


def test_pushes_on_bodies_match_mujocos_xfrc_applied(humanoid, rng):
    """0.5 s of free flight (no gravity, no contact) with constant world forces (20-60 N) at the
    centres of mass of three bodies, one of them welded (a hand), and a push that starts halfway:
    the joint trajectories agree with MuJoCo's, the same forces in ``xfrc_applied``, to 1e-7."""
    character, _, model = humanoid
    mm, md = _mj(dyn.to_mjcf(character, limits=False, ground=False, gravity_mps2=0.0))
    q0, qd0 = _random_q(model, rng, height=5.0), 0.5 * rng.normal(size=model.nv)
    dyn.to_mujoco_state(model, mm, md, q0, qd0)
    n = int(round(0.5 / DT))
    welded = [j for j, t in enumerate(model.joint_types) if t == "fixed"]
    bodies = [2, int(rng.integers(3, model.num_joints)), welded[0]]
    push = np.zeros((n, model.num_joints, 3))
    for b in bodies:
        push[:, b] = rng.normal(size=3) * rng.uniform(20.0, 60.0) / np.sqrt(3.0)
    push[: n // 2, bodies[1]] = 0.0  # it starts halfway
    ids = [mujoco.mj_name2id(mm, mujoco.mjtObj.mjOBJ_BODY, model.names[j]) for j in range(model.num_joints)]
    out = []
    for i in range(n):
        md.xfrc_applied[:] = 0.0
        md.xfrc_applied[ids, :3] = push[i]
        mujoco.mj_step(mm, md)
        out.append(dyn.from_mujoco_state(model, mm, md)[0])
    params = dyn.SimParams(stiffness_per_s2=0.0, limit_stiffness=0.0, gravity_mps2=0.0)
    tq, tw = _hold(model, q0, n)
    s0 = dyn.initial_state(model, jnp.asarray(q0), jnp.asarray(qd0))
    _, traj = jax.jit(lambda s, f: dyn.rollout(model, params, s, tq, tw, contact=False, push_n=f))(s0, jnp.asarray(push))
    err = np.abs(np.asarray(traj.q) - np.array(out)).max()
    assert err < 1e-7, err


def _chain(links=4, length=0.3, mass=2.0, radius=0.04):
    """A pendulum of capsules hung from a fixed base: ball, hinge, ball, hinge joints."""
    from types import SimpleNamespace

    from anticipax._src.body import Body, make_shapes, shape_inertia

    J = links + 1
    offsets = np.array([[0.0, 2.0, 0.0]] + [[0.0, -length, 0.0]] * links)
    offsets[1] = 0.0
    types = ["free"] + ["ball" if i % 2 == 0 else "hinge" for i in range(links)]
    axes = np.array([[0.0, 0.0, 0.0]] + [[0.0, 0.0, 0.0] if t == "ball" else [0.0, 0.0, 1.0] for t in types[1:]])
    skel = ax.make_skeleton([f"link{j}" for j in range(J)], list(range(-1, J - 1)), offsets, joint_types=types,
                            hinge_axes=axes)
    masses = np.array([0.0] + [mass] * links)
    com = np.array([[0.0, 0.0, 0.0]] + [[0.0, -length / 2, 0.0]] * links)
    inertia = np.array([np.zeros((3, 3))] + [shape_inertia("capsule", mass, (radius, length - 2 * radius))] * links)
    shapes = make_shapes([(j, "capsule", com[j], (radius, length - 2 * radius), None) for j in range(1, J)], "test chain")
    body = Body(masses, com, inertia, np.zeros((2, 4, 3)), np.zeros(3), np.zeros((2, 3)), 1.0, 0.1, "test chain", shapes)
    limits = ax.JointLimits(-np.pi * np.ones((J, 3)), np.pi * np.ones((J, 3)), np.full(J, np.nan), "none")
    rig = SimpleNamespace(thighs=(), shins=(), feet=())
    return SimpleNamespace(skeleton=skel, body=body, limits=limits, rig=rig, name="chain")


def test_swinging_chain_keeps_its_energy(rng):
    """A 4-link pendulum (ball and hinge joints) released from 60 degrees, no damping, at a
    4800 Hz step: its energy drifts by less than 0.5 % of the energy it swings with over 1 s, as
    MuJoCo's Euler does on the exported model, and the two trajectories agree to 1e-6 rad. (Both
    integrators are first order: at the default 600 Hz both drift 2.8 %.)"""
    character = _chain()
    chain = dyn.make_model(character, fixed_base=True, damping_per_s=0.0, armature_kgm2=0.0)
    dt = 1.0 / 4800
    mm, md = _mj(dyn.to_mjcf(character, model=chain, limits=False, ground=False, dt_s=dt))
    q0 = _rest_q(chain)
    s = chain.q_start[1]
    q0[s:s + 4] = [np.cos(np.pi / 6), np.sin(np.pi / 6), 0.0, 0.0]  # 60 degrees about X
    q0[chain.q_start[2]] = 0.3
    dyn.to_mujoco_state(chain, mm, md, q0, np.zeros(chain.nv))
    n = int(round(1.0 / dt))
    q_mj, qd_mj = _mj_rollout(chain, mm, md, n)
    params = dyn.SimParams(stiffness_per_s2=0.0, limit_stiffness=0.0, dt_s=dt)
    tq, tw = _hold(chain, q0, n)
    _, traj = jax.jit(lambda s: dyn.rollout(chain, params, s, tq, tw, contact=False))(
        dyn.initial_state(chain, jnp.asarray(q0)))
    energy = jax.jit(jax.vmap(lambda q, qd: jnp.stack(dyn.energy(chain, q, qd))))
    E = np.asarray(energy(traj.q, traj.qd))
    E0 = float(sum(dyn.energy(chain, jnp.asarray(q0), jnp.zeros(chain.nv))))
    swing = float(E[:, 0].max())
    assert swing > 1.0  # it does swing
    drift = np.abs(E.sum(1) - E0).max() / swing
    E_mj = np.asarray(energy(jnp.asarray(q_mj), jnp.asarray(qd_mj))).sum(1)
    drift_mj = np.abs(E_mj - E0).max() / swing
    assert drift < 0.005 and drift_mj < 0.005, (drift, drift_mj)
    assert np.abs(np.asarray(traj.q) - q_mj).max() < 1e-6


@pytest.mark.parametrize("pose", ["standing", "on its back"])
def test_a_dropped_body_rests_at_mujocos_height(humanoid, pose):
    """The character as one rigid body dropped 5 cm onto the ground, on its feet or on its back:
    after 1.5 s it rests (under 5 cm/s and 0.05 rad/s), and its root is within 1 cm of MuJoCo's,
    its orientation within 0.02 (box, sphere and capsule contacts)."""
    character, _, _ = humanoid
    rigid = dyn.make_model(character, rigid=True)
    q0 = _rest_q(rigid)
    if pose == "on its back":
        q0[3:7] = [np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)]  # 90 degrees about Z: face up
    q0[1] = -_lowest(rigid, q0) + 0.05
    mm, md = _mj(dyn.to_mjcf(character, model=rigid))
    dyn.to_mujoco_state(rigid, mm, md, q0, np.zeros(rigid.nv))
    n = int(round(1.5 / DT))
    q_mj, qd_mj = _mj_rollout(rigid, mm, md, n)
    tq, tw = _hold(rigid, q0, n)
    fin, traj = jax.jit(lambda s: dyn.rollout(rigid, dyn.SimParams(), s, tq, tw))(dyn.initial_state(rigid, jnp.asarray(q0)))
    assert np.abs(np.asarray(fin.qd)).max() < 0.05 and np.abs(qd_mj[-1]).max() < 0.05  # at rest
    assert abs(float(fin.q[1]) - q_mj[-1, 1]) < 0.01
    np.testing.assert_allclose(np.asarray(fin.q[3:7]) * np.sign(fin.q[3]), q_mj[-1, 3:7] * np.sign(q_mj[-1, 3]), atol=0.02)


def test_the_ball_gives_the_body_its_momentum(humanoid):
    """A 0.5 kg ball at 10 m/s strikes the chest of a character floating without gravity: the
    body's change of linear momentum is the ball's, opposite, to 1e-4 of the ball's momentum, and
    of angular momentum to 2e-3 of the ball's change (the tumbling body's own O(dt) drift); the
    reported impulse is the ball's change of momentum; the ball rebounds."""
    _, _, model = humanoid
    q0 = _rest_q(model, 10.0)
    n = 300
    params = dyn.SimParams(gravity_mps2=0.0)
    ball = dyn.Ball(0.08, 0.5, 0.0)
    s0 = dyn.initial_state(model, jnp.asarray(q0), ball_pos=jnp.array([1.0, 10.35, 0.05]), ball_vel=jnp.array([-10.0, 0.0, 0.0]))
    tq, tw = _hold(model, q0, n)
    fin, traj = jax.jit(lambda s: dyn.rollout(model, params, s, tq, tw, ball))(s0)
    assert np.isfinite(float(fin.hit_time_s))
    L0, P0 = dyn.momentum(model, s0.q, s0.qd)
    L1, P1 = dyn.momentum(model, fin.q, fin.qd)
    dp_ball = 0.5 * (fin.ball_vel_mps - s0.ball_vel_mps)
    dl_ball = jnp.cross(fin.ball_pos_m, 0.5 * fin.ball_vel_mps) - jnp.cross(s0.ball_pos_m, 0.5 * s0.ball_vel_mps)
    np.testing.assert_allclose(np.asarray(P1 - P0), -np.asarray(dp_ball), atol=1e-4 * 5.0)
    np.testing.assert_allclose(np.asarray(L1 - L0), -np.asarray(dl_ball), atol=2e-3 * float(jnp.linalg.norm(dl_ball)))
    np.testing.assert_allclose(np.asarray(fin.impulse_ns), np.asarray(dp_ball), atol=1e-12)
    assert float(fin.ball_vel_mps[0]) > 1.0


def test_a_held_pose_stands(humanoid):
    """The servos hold the rest pose standing on the ground for 2 s: the root settles within 1 cm
    of where it landed and stays upright."""
    _, _, model = humanoid
    q0 = _rest_q(model)
    q0[1] = -_lowest(model, q0) + 0.02
    n = int(round(2.0 / DT))
    tq, tw = _hold(model, q0, n)
    _, traj = jax.jit(lambda s: dyn.rollout(model, dyn.SimParams(), s, tq, tw))(dyn.initial_state(model, jnp.asarray(q0)))
    y = np.asarray(traj.q[:, 1])
    settled = y[int(0.5 / DT):]
    assert np.ptp(settled) < 0.01
    assert abs(settled[-1] - (q0[1] - 0.02)) < 0.01
    assert float(jnp.abs(traj.q[-1, 3])) > 0.999  # upright: the root's quaternion is near identity


def test_a_ragdoll_falls_and_lies_on_the_ground(humanoid):
    """With servos too weak to stand (stiffness 25 /s^2, a tenth of the default natural frequency)
    the character collapses: after 3 s its root is low, it is nearly still and lies on the ground
    (no shape more than 1 cm into it), and no shape went more than 3 cm into it while falling
    (penalty contact)."""
    _, _, model = humanoid
    q0 = _rest_q(model)
    q0[1] = -_lowest(model, q0) + 0.01
    n = int(round(3.0 / DT))
    tq, tw = _hold(model, q0, n)
    params = dyn.SimParams(stiffness_per_s2=25.0)
    fin, traj = jax.jit(lambda s: dyn.rollout(model, params, s, tq, tw))(dyn.initial_state(model, jnp.asarray(q0)))
    lowest = jax.jit(jax.vmap(lambda q: _lowest_jax(model, q)))
    assert float(fin.q[1]) < 0.3
    assert float(jnp.abs(fin.qd).max()) < 0.5
    assert float(jnp.min(lowest(traj.q[::10]))) > -0.03
    assert float(_lowest_jax(model, fin.q)) > -0.01


def test_no_nan_in_1000_random_impacts(humanoid):
    """1000 balls (0.05-0.15 m, 0.1-3 kg, 3-25 m/s, from every direction, at heights from the
    shins to above the head) hit the standing character; 0.3 s of each: every state is finite and
    no contact sphere goes more than 1 cm (the issue's target) into the ground at any step (0.58 cm
    measured on the 3e5 N/m ground; 0.83 cm on a 1e5 N/m one)."""
    _, _, model = humanoid
    q0 = _rest_q(model)
    q0[1] = -_lowest(model, q0)
    n = int(round(0.3 / DT))
    tq, tw = _hold(model, q0, n)
    key = jax.random.key(0)
    k1, k2, k3, k4, k5, k6 = jax.random.split(key, 6)
    B = 1000
    az = jax.random.uniform(k1, (B,), minval=0, maxval=2 * np.pi)
    h = jax.random.uniform(k2, (B,), minval=0.2, maxval=1.8)
    speed = jax.random.uniform(k3, (B,), minval=3.0, maxval=25.0)
    radius = jax.random.uniform(k4, (B,), minval=0.05, maxval=0.15)
    mass = jax.random.uniform(k5, (B,), minval=0.1, maxval=3.0)
    lead = jax.random.uniform(k6, (B,), minval=0.02, maxval=0.1)  # seconds before contact
    direction = jnp.stack([jnp.cos(az), jnp.zeros(B), jnp.sin(az)], -1)
    target = jnp.stack([jnp.zeros(B), h, jnp.zeros(B)], -1)
    start = target - direction * (speed * lead + 0.3)[:, None]
    s0 = dyn.initial_state(model, jnp.asarray(q0))

    def one(p, v, r, m):
        st = _with_ball(s0, p, v)
        fin, traj = dyn.rollout(model, dyn.SimParams(), st, tq, tw, dyn.Ball(r, m, 0.0))
        low = jax.vmap(lambda q: _lowest_jax(model, q))(traj.q)
        ok = jnp.all(jnp.isfinite(traj.q)) & jnp.all(jnp.isfinite(traj.qd)) & jnp.all(jnp.isfinite(traj.ball_pos_m))
        return ok, jnp.min(low), jnp.isfinite(fin.hit_time_s)

    ok, low, hit = jax.jit(jax.vmap(one))(start, direction * speed[:, None], radius, mass)
    assert bool(jnp.all(ok))
    assert float(jnp.min(low)) > -0.01, float(jnp.min(low))
    assert float(jnp.mean(hit)) > 0.9  # they do hit


def _with_ball(state, ball_pos, ball_vel):
    return eqx.tree_at(lambda s: (s.ball_pos_m, s.ball_vel_mps), state, (ball_pos, ball_vel))


def test_gradients_through_240_steps_match_finite_differences(humanoid):
    """d(loss) / d(every SimParams field, the ball's velocity, initial joint velocities) through
    240 steps (0.4 s) of a standing character struck by a ball agree with central differences to
    1e-4 relative each (float64; measured 1e-5 at worst). The impact's hold and restore are set
    off the step grid (0.1037 and 0.2113 s), where the servo's gain schedule has no kink at a
    step."""
    import dataclasses

    _, _, model = humanoid
    q0 = _rest_q(model)
    q0[1] = -_lowest(model, q0)
    n = 240
    tq, tw = _hold(model, q0, n)
    s0 = dyn.initial_state(model, jnp.asarray(q0))
    ball = dyn.Ball(0.1, 1.0, 0.0)
    fields = [f.name for f in dataclasses.fields(dyn.SimParams) if f.name not in ("dt_s", "solver")]
    base = eqx.tree_at(lambda p: (p.impact_hold_s, p.impact_restore_s), dyn.SimParams(),
                       (jnp.asarray(0.1037), jnp.asarray(0.2113)))
    p0 = jnp.asarray([float(getattr(base, f)) for f in fields])
    F = len(fields)

    def loss(theta):
        vals = p0 * (1.0 + theta[:F])  # each field relative to its value
        params = eqx.tree_at(lambda p: [getattr(p, f) for f in fields], base, [vals[i] for i in range(F)])
        bv, qd_chest = theta[F:F + 3], theta[F + 3:F + 6]
        st = _with_ball(s0, jnp.array([0.8, 1.1, 0.1]), bv)
        st = eqx.tree_at(lambda s: s.qd, st, st.qd.at[6:9].set(qd_chest))
        fin, traj = dyn.rollout(model, params, st, tq, tw, ball)
        pelvis = traj.q[:, 0:3]
        return (jnp.sum((pelvis[-1] - q0[0:3]) ** 2) + 0.01 * jnp.sum(fin.ball_vel_mps ** 2) + jnp.mean(traj.q[:, 7:11] ** 2)
                + jnp.mean(pelvis[:, 1]))

    theta = jnp.concatenate([jnp.zeros(F), jnp.array([-8.0, 0.0, 0.0, 0.3, -0.2, 0.1])])
    f = jax.jit(loss)
    g = np.asarray(jax.jit(jax.grad(loss))(theta))
    assert np.all(np.isfinite(g)), [fields[i] for i in np.flatnonzero(~np.isfinite(g[:F]))]
    step = np.concatenate([np.full(F, 1e-5), np.full(6, 1e-4)])
    fd = np.zeros_like(g)
    for i in range(len(theta)):
        e = np.zeros(len(theta))
        e[i] = step[i]
        fd[i] = (float(f(theta + e)) - float(f(theta - e))) / (2 * e[i])
    assert np.all(np.abs(fd[:F]) > 0), [fields[i] for i in np.flatnonzero(fd[:F] == 0)]  # every field moves it
    names = fields + ["ball vx", "ball vy", "ball vz", "qd x", "qd y", "qd z"]
    bad = [(names[i], g[i], fd[i]) for i in range(len(g)) if abs(g[i] - fd[i]) > 1e-4 * abs(fd[i]) + 1e-9 * np.abs(fd).max()]
    assert not bad, bad


def test_an_archive_from_before_shapes_loads_and_still_simulates(humanoid, tmp_path):
    """A character archived before ``Body.shapes`` existed loads with ``shapes=None``; its model
    then takes capsules sized from the skeleton and boxes under the soles (same mass)."""
    import json

    from anticipax._src.io.archive import encode_tree, load_tree, write_npz

    character, _, _ = humanoid
    arrays = encode_tree(character, "character")
    meta = json.loads(str(arrays["__tree__"]))
    del meta["tree"]["fields"]["body"]["fields"]["shapes"]
    arrays = {k: v for k, v in arrays.items() if not k.startswith("body/shapes")}
    arrays["__tree__"] = np.asarray(json.dumps(meta))
    write_npz(tmp_path / "old.npz", arrays)
    old = load_tree(tmp_path / "old.npz", "character")
    assert old.body.shapes is None
    model = dyn.make_model(old)
    assert model.shapes.source == dyn.SHAPE_SOURCE_SKELETON
    assert set(model.shapes.kind) == {"capsule", "box"} and model.total_mass_kg == pytest.approx(45.0)


def test_a_cmu_character_models_and_exports(cmu_walk):
    """The 101-joint CMU/iClone rig: its fingers, toes and helper bones are welded, and its hips to
    the massless ground-level root they hang from (69 degrees of freedom: 72 less the hips' 3); it
    gets skeleton-sized shapes, and its mass matrix at a pose of the clip equals MuJoCo's on the
    export to 1e-9 relative (its massless moving bodies carry a nanogram there)."""
    character, motion = cmu_walk
    model = dyn.make_model(character)
    assert model.nv == 69 and model.joint_types[character.rig.pelvis] == "fixed"
    assert model.total_mass_kg == pytest.approx(70.0)
    assert model.shapes.source == dyn.SHAPE_SOURCE_SKELETON
    mm, md = _mj(dyn.to_mjcf(character, limits=False, ground=False))
    q = np.asarray(dyn.pose_to_q(model, ax.sample(motion, 0.5)))
    dyn.to_mujoco_state(model, mm, md, q, np.zeros(model.nv))
    mujoco.mj_forward(mm, md)
    M_mj = np.zeros((mm.nv, mm.nv))
    mujoco.mj_fullM(mm, md, M_mj)
    _, vi = dyn.mujoco_indices(model, mm)
    M = np.asarray(dyn.mass_matrix(model, jnp.asarray(q)))
    np.testing.assert_allclose(M, M_mj[np.ix_(vi, vi)], atol=1e-9 * np.abs(M).max())
