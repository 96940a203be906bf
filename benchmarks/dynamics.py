"""Environment steps per second of the integrator on humanoid3d, next to C MuJoCo
(``mujoco.rollout``, 2 threads) and MJX on the exported model, in the same process.

    python benchmarks/dynamics.py [--steps 200] [--batches 1,64,1024] [--mjx-batches 1] [--x64]

Each of the batch's characters stands on the ground holding its pose with the servos while a ball
(0.1 m, 1 kg, 8 m/s, a different height each) strikes it, over ``--steps`` steps of 1/600 s
(``lax.scan``). MuJoCo and MJX step the same bodies (passive: the exported model has no actuators)
with the same balls. An environment step is one integrator step of one character. Compile time is
reported apart; run times are medians. MJX runs at ``--mjx-batches`` only (default 1): on a 2-core
CPU a vmapped MJX rollout of this model did not finish 20 steps at batch 16 within 9 minutes.
Target (2-core CPU, float32): >= 100,000 steps/s at batch 1024.
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(__file__))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--batches", default="1,64,1024")
    ap.add_argument("--x64", action="store_true")
    ap.add_argument("--mjx-batches", default="1", help="batches to run MJX at ('' for none)")
    args = ap.parse_args()
    import jax

    if args.x64:
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import mujoco
    import numpy as np

    import anticipax as ax
    from anticipax import dynamics as dyn
    from common import header, standing_rest_q, table, time_compiled, time_mujoco_rollout

    dtype = jnp.float64 if args.x64 else jnp.float32
    character, _ = ax.load_default()
    model = dyn.make_model(character)
    q0 = standing_rest_q(model)
    n = args.steps
    tq = jnp.broadcast_to(dyn.local_pose(model, jnp.asarray(q0, dtype)).rotations, (n, model.num_joints, 4))
    tw = jnp.zeros((n, model.num_joints, 3), dtype)
    params = dyn.SimParams()
    ball = dyn.Ball(jnp.asarray(0.1, dtype), jnp.asarray(1.0, dtype), jnp.asarray(0.0, dtype))
    base = dyn.initial_state(model, jnp.asarray(q0, dtype))

    def run(heights, params=params):
        def one(h):
            st = eqx.tree_at(lambda s: (s.ball_pos_m, s.ball_vel_mps), base,
                             (jnp.stack([jnp.asarray(0.6, dtype), h, jnp.asarray(0.0, dtype)]), jnp.asarray([-8.0, 0.0, 0.0], dtype)))
            fin, _ = jax.lax.scan(lambda s, x: (dyn.step(model, params, s, x[0], x[1], ball)[0], None), st, (tq, tw))
            return fin.q

        return jax.vmap(one)(heights)

    import equinox as eqx

    xml = dyn.to_mjcf(character, ball=(0.1, 1.0))
    mm = mujoco.MjModel.from_xml_string(xml)
    qi, vi = dyn.mujoco_indices(model, mm)
    bq = mm.jnt_qposadr[mujoco.mj_name2id(mm, mujoco.mjtObj.mjOBJ_JOINT, "ball")]
    bv = mm.jnt_dofadr[mujoco.mj_name2id(mm, mujoco.mjtObj.mjOBJ_JOINT, "ball")]
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS

    def mj_states(heights):
        datas = mujoco.MjData(mm)
        out = []
        for h in heights:
            datas.qpos[:] = 0.0
            datas.qvel[:] = 0.0
            datas.qpos[qi] = q0
            datas.qpos[bq:bq + 7] = [0.6, h, 0.0, 1.0, 0.0, 0.0, 0.0]
            datas.qvel[bv:bv + 3] = [-8.0, 0.0, 0.0]
            s = np.empty(mujoco.mj_stateSize(mm, spec))
            mujoco.mj_getState(mm, datas, s, spec)
            out.append(s)
        return np.array(out)

    rows = []
    mjx_batches = {int(b) for b in args.mjx_batches.split(",") if b.strip()}
    mjx_ok = bool(mjx_batches)
    if mjx_ok:
        try:
            from mujoco import mjx

            mx = mjx.put_model(mm)
        except Exception as e:  # noqa: BLE001 - reported in the table
            mjx_ok = False
            print(f"MJX unavailable: {type(e).__name__}: {e}")
    for B in [int(b) for b in args.batches.split(",")]:
        heights = jnp.linspace(0.4, 1.5, B, dtype=dtype)
        fn = jax.jit(run)
        t_c, t_r = time_compiled(fn, heights, repeats=3, min_time=0.5)
        ours = B * n / t_r
        t_mj = time_mujoco_rollout(mm, mj_states(np.asarray(heights, float)), n)
        mj_rate = B * n / t_mj
        row = {"engine": "anticipax", "batch": B, "compile s": f"{t_c:.1f}", "run ms": f"{t_r * 1e3:,.1f}",
               "steps/s": f"{ours:,.0f}", "vs MuJoCo": f"{ours / mj_rate:.2f}x"}
        rows.append(row)
        if B == 1:  # one character: the dense solve (SimParams.solver)
            dense = dyn.SimParams(solver="cholesky")
            t_c1, t_r1 = time_compiled(jax.jit(lambda h: run(h, dense)), heights, repeats=3, min_time=0.5)
            rows.append({"engine": "anticipax, solver=cholesky", "batch": B, "compile s": f"{t_c1:.1f}",
                         "run ms": f"{t_r1 * 1e3:,.1f}", "steps/s": f"{B * n / t_r1:,.0f}",
                         "vs MuJoCo": f"{B * n / t_r1 / mj_rate:.2f}x"})
        rows.append({"engine": "MuJoCo C (rollout, 2 threads)", "batch": B, "compile s": "-",
                     "run ms": f"{t_mj * 1e3:,.1f}", "steps/s": f"{mj_rate:,.0f}", "vs MuJoCo": "1.00x"})
        if mjx_ok and B in mjx_batches:
            dx0 = mjx.make_data(mx)
            qpos = jnp.tile(jnp.asarray(mujoco.MjData(mm).qpos), (B, 1))
            qpos = qpos.at[:, qi].set(jnp.asarray(q0))
            qpos = qpos.at[:, bq:bq + 7].set(jnp.stack([jnp.full(B, 0.6), jnp.asarray(heights, qpos.dtype), jnp.zeros(B),
                                                         jnp.ones(B), jnp.zeros(B), jnp.zeros(B), jnp.zeros(B)], -1))
            qvel = jnp.zeros((B, mm.nv)).at[:, bv].set(-8.0)

            def mjx_run(qpos, qvel):
                def one(p, v):
                    d = dx0.replace(qpos=p, qvel=v)
                    d, _ = jax.lax.scan(lambda d, _: (mjx.step(mx, d), None), d, None, length=n)
                    return d.qpos

                return jax.vmap(one)(qpos, qvel)

            t_cx, t_rx = time_compiled(jax.jit(mjx_run), qpos, qvel, repeats=3, min_time=0.5)
            rx = B * n / t_rx
            rows.append({"engine": "MJX (jax, CPU)", "batch": B, "compile s": f"{t_cx:.1f}", "run ms": f"{t_rx * 1e3:,.1f}",
                         "steps/s": f"{rx:,.0f}", "vs MuJoCo": f"{rx / mj_rate:.2f}x"})
        print(f"batch {B} done", file=sys.stderr, flush=True)
    print(header("Post-impact dynamics: humanoid3d environment steps per second"))
    print(f"versions: mujoco {mujoco.__version__}; model nq {model.nq}, nv {model.nv}, {len(model.point_joint)} ground "
          f"points, {model.shapes.num_shapes} shapes; {n} steps of {params.dt_s:.6f} s per rollout")
    print(table(rows, ["engine", "batch", "compile s", "run ms", "steps/s", "vs MuJoCo"]))


if __name__ == "__main__":
    main()
