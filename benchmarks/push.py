"""Standing pushes: which 0.2 s pushes on the chest the humanoid3d character survives, holding its
rest pose with the servos, over a sweep of forces and horizontal directions.

    python benchmarks/push.py [--forces 50,100,...,400] [--directions 8] [--seconds 2] [--x64]

Each push acts for ``--duration`` seconds (default 0.2, the issue's push) from 0.5 s on, at the
chest's centre of mass (``dynamics.rollout(..., push_n=...)``); a character has fallen when its
pelvis went below 60 % of its standing height within ``--seconds``. Directions are the force's:
0 deg along +X, the way the character faces (a push from behind), 180 deg a push from the front.
The table is the survival grid (``.`` stood, ``X`` fell) and each push's lowest pelvis height.
Speed: the sweep is one vmapped rollout (compile apart, median run), next to C MuJoCo
(``mujoco.rollout``, 2 threads) stepping the exported model as many steps, passive (no servos,
no push), in the same process. Issue 22's target: every push up to 350 N survived, with a
protective step where needed; there is no balance controller yet, so this is the baseline.
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(__file__))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--forces", default="50,100,150,200,250,300,350,400", help="push forces, N")
    ap.add_argument("--directions", type=int, default=8, help="horizontal directions, evenly spaced")
    ap.add_argument("--duration", type=float, default=0.2, help="seconds each push lasts")
    ap.add_argument("--seconds", type=float, default=2.0, help="seconds simulated")
    ap.add_argument("--x64", action="store_true")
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
    chest = character.rig.spine[-1]
    q0 = standing_rest_q(model)
    dt = dyn.DEFAULT_DT_S
    n = int(round(args.seconds / dt))
    tq = jnp.broadcast_to(dyn.local_pose(model, jnp.asarray(q0, dtype)).rotations, (n, model.num_joints, 4))
    tw = jnp.zeros((n, model.num_joints, 3), dtype)
    t = np.arange(n) * dt
    on = jnp.asarray((t >= 0.5) & (t < 0.5 + args.duration), dtype)
    forces = np.array([float(f) for f in args.forces.split(",")])
    angles = np.arange(args.directions) * 2.0 * np.pi / args.directions
    F, A = (x.ravel() for x in np.meshgrid(forces, angles, indexing="ij"))
    base = dyn.initial_state(model, jnp.asarray(q0, dtype))
    params = dyn.SimParams()

    def sweep(f, a):
        def one(f, a):
            force = f * jnp.stack([jnp.cos(a), jnp.zeros_like(a), jnp.sin(a)])
            push = jnp.zeros((n, model.num_joints, 3), dtype).at[:, chest].set(on[:, None] * force[None])
            _, traj = dyn.rollout(model, params, base, tq, tw, push_n=push)
            return jnp.min(traj.q[:, 1])

        return jax.vmap(one)(f, a)

    args_j = (jnp.asarray(F, dtype), jnp.asarray(A, dtype))
    t_c, t_r = time_compiled(jax.jit(sweep), *args_j, repeats=3, min_time=0.5)
    low = np.asarray(jax.jit(sweep)(*args_j)).reshape(len(forces), len(angles))

    mm = mujoco.MjModel.from_xml_string(dyn.to_mjcf(character))
    qi, _ = dyn.mujoco_indices(model, mm)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    d = mujoco.MjData(mm)
    d.qpos[qi] = q0
    s0 = np.empty(mujoco.mj_stateSize(mm, spec))
    mujoco.mj_getState(mm, d, s0, spec)
    t_mj = time_mujoco_rollout(mm, np.tile(s0, (len(F), 1)), n)

    print(header("push: standing pushes on the chest, survived or not"))
    print(f"character humanoid3d, {model.total_mass_kg:.1f} kg, standing pelvis {q0[1]:.3f} m; pushes of "
          f"{args.duration} s at the chest ({model.names[chest]}) from 0.5 s; {args.seconds} s at 1/{round(1 / dt)} s")
    cols = ["force N"] + [f"{np.degrees(a):.0f} deg" for a in angles] + ["fell"]
    rows = []
    for i, f in enumerate(forces):
        fell = low[i] < 0.6 * q0[1]
        rows.append({"force N": f"{f:.0f}", **{cols[k + 1]: ("X " if fell[k] else ". ") + f"{low[i, k]:.2f}"
                                                for k in range(len(angles))}, "fell": f"{int(fell.sum())}/{len(angles)}"})
    print(table(rows, cols))
    steps = len(F) * n
    print(table([{"engine": "anticipax (servos, pushes)", "responses": len(F), "compile s": f"{t_c:.1f}",
                  "run s": f"{t_r:.2f}", "steps/s": f"{steps / t_r:,.0f}", "vs MuJoCo": f"{t_mj / t_r:.2f}x"},
                 {"engine": "MuJoCo C (rollout, 2 threads, passive)", "responses": len(F), "compile s": "-",
                  "run s": f"{t_mj:.2f}", "steps/s": f"{steps / t_mj:,.0f}", "vs MuJoCo": "1.00x"}],
                ["engine", "responses", "compile s", "run s", "steps/s", "vs MuJoCo"]))
    survived = [f"{np.degrees(a):.0f} deg: {forces[~(low[:, k] < 0.6 * q0[1])].max(initial=0):.0f} N"
                for k, a in enumerate(angles)]
    print("largest push survived, by direction: " + ", ".join(survived) + " (issue 22's target: 350 N from every direction)")


if __name__ == "__main__":
    main()
