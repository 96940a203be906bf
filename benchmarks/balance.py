"""Balance solves per second: the anticipax solvers under vmap against scipy BFGS over a numpy
objective, on the sustained poses of a 1024-threat sweep (humanoid3d walk; stragglers included).

    python benchmarks/balance.py [--x64] [--scipy N] [--solver gauss-newton]

For each solver and batch (1, 64, 1024): compile time, median run time, converged solves per
second, steps mean and max, fraction converged. The baseline loops
``scipy.optimize.minimize(method="BFGS")`` over the first N problems (default 32) with the
numpy objective in ``benchmarks/numpy_balance.py``, in the same process; the ratio is time per
problem. Targets (2-core CPU): >= 20,000 converged solves/s at batch 1024 and >= 1000x the scipy
loop per problem.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(__file__))
sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--x64", action="store_true", help="float64 (default float32)")
    ap.add_argument("--scipy", type=int, default=32, help="problems in the scipy loop")
    ap.add_argument("--solver", action="append", help="only this solver (repeatable; default all)")
    args = ap.parse_args()
    import jax

    jax.config.update("jax_enable_x64", args.x64)
    import jax.numpy as jnp
    import numpy as np
    import optimistix
    import scipy
    import scipy.optimize

    import anticipax as ax
    from common import header, table, time_compiled
    from numpy_balance import NumpyBalance, problem_dict
    from helpers import make_sweep

    from anticipax._src import balance as B, support as S
    print(header("balance: pelvis search, batched over threats"))
    print(f"versions: optimistix {optimistix.__version__}, scipy {scipy.__version__}")
    character, motion = ax.load_default()
    n = 1024
    threats = make_sweep(character, motion, n, seed=1)

    def setup(th):
        a = ax.anticipate(character, motion, th)
        sup = S.plant_feet(character, motion, a.sustained_time_s)
        return a.sustained, sup, S.desired_com(character, sup, a.features)

    poses, supports, targets = jax.jit(jax.vmap(setup))(threats)
    take = lambda tree, k: jax.tree_util.tree_map(lambda x: x[:k], tree)
    rows = []
    per_problem = {}
    for solver in args.solver or B.SOLVERS:
        fn = jax.jit(jax.vmap(lambda p, s, d: B.balance(character, p, s, d, solver=solver)))
        for batch in (1, 64, 1024):
            ins = take((poses, supports, targets), batch)
            t_c, t_r = time_compiled(fn, *ins, repeats=5)
            res = fn(*ins)
            conv = np.asarray(res.converged)
            steps = np.asarray(res.steps)
            rows.append({"solver": solver, "batch": batch, "compile s": f"{t_c:.1f}", "run ms": f"{t_r * 1e3:.2f}",
                         "converged solves/s": f"{conv.sum() / t_r:,.0f}", "steps mean": f"{steps.mean():.2f}",
                         "steps max": int(steps.max()), "converged": f"{conv.mean():.1%}",
                         "max COM err mm": f"{np.asarray(res.com_error_m).max() * 1e3:.3f}"})
            if batch == 1024:
                per_problem[solver] = t_r / batch
    # scipy BFGS over the numpy objective, same problems, same process
    m = args.scipy

    def problem(p, s, d):
        stood = S.ground_pose(character, p, s)
        head = ax.fk(character, stood)[character.rig.head]
        return B._make_problem(character, stood, s, d, head, jnp.asarray(1.0, d.dtype))

    probs = jax.jit(jax.vmap(problem))(*take((poses, supports, targets), m))
    times, nits, errs = [], [], []
    for i in range(m):
        nb = NumpyBalance(character, problem_dict(jax.tree_util.tree_map(lambda x: x[i], probs)))
        x0 = np.asarray(probs.p0[i, character.rig.pelvis])[[0, 2]].astype(float)
        t0 = time.perf_counter()
        sol = scipy.optimize.minimize(nb.cost, x0, method="BFGS", options={"gtol": 1e-10})
        times.append(time.perf_counter() - t0)
        nits.append(sol.nit)
        errs.append(np.linalg.norm(nb.residuals(sol.x)))
    t_scipy = statistics.median(times)
    rows.append({"solver": "scipy BFGS (numpy)", "batch": f"loop of {m}", "compile s": "-",
                 "run ms": f"{t_scipy * 1e3:.1f} per problem", "converged solves/s": f"{np.sum(np.asarray(errs) <= 1e-4) / sum(times):,.1f}",
                 "steps mean": f"{np.mean(nits):.1f}", "steps max": int(np.max(nits)),
                 "converged": f"{np.mean(np.asarray(errs) <= 1e-4):.1%}", "max COM err mm": f"{np.max(errs) * 1e3:.3f}"})
    print(table(rows, list(rows[0])))
    print()
    print("time per problem at batch 1024 against the scipy loop (median):")
    for solver, t in per_problem.items():
        print(f"  {solver}: {t * 1e6:.1f} us per problem, {t_scipy / t:,.0f}x scipy")


if __name__ == "__main__":
    main()
