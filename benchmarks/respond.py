"""Responses per second: the whole kinematic response (rules, timeline, every frame re-balanced,
metrics) on the default clip, batched over threats, against a scipy baseline in the same process.

    python benchmarks/respond.py [--x64] [--batches 1,64,1024] [--solvers broyden,gauss-newton] [--scipy N]

The clip is humanoid3d's walk repeated to 3.8 s; threats from a sweep (all directions, 3-20 m/s,
arriving 0.35-0.8 s after they appear), a response window of 1.6 s (49 frames at 30 fps). For
each batch and per-frame balance search (the response's default, Broyden's secant steps, and
damped Gauss-Newton): compile time, median run time, responses per second, frames balanced per
second.
The cold start is a fresh Python process (no compilation cache) timed from launch to its first
response. The baseline balances the same number of frames one by one with
``scipy.optimize.minimize(method="BFGS")`` over the numpy objective of
``benchmarks/numpy_balance.py`` (balance only: the rules and the rest are not even counted), timed
on N frame problems and scaled to a response's frames. Targets (2-core CPU): >= 500 responses/s
at batch 1024; first response from a cold start in < 30 s.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time

sys.path.insert(0, os.path.dirname(__file__))
sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))

WINDOW_S = 1.6

COLD = """
import time; t0 = time.perf_counter()
import jax, anticipax as ax
c, m = ax.load_default(); m = ax.cycle(m, 3.8)
th = ax.aimed_threat(c, m, "front-left", "head", 8.0, 0.11, 0.45, 0.3, 0.5)
r = jax.block_until_ready(jax.jit(lambda t: ax.respond(c, m, t, window_s=%r))(th))
print(time.perf_counter() - t0)
""" % WINDOW_S


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--x64", action="store_true", help="float64 (default float32)")
    ap.add_argument("--batches", default="1,64,1024", help="comma-separated batch sizes")
    ap.add_argument("--scipy", type=int, default=16, help="frame problems in the scipy loop")
    ap.add_argument("--solvers", default="broyden,gauss-newton", help="per-frame balance searches to time")
    args = ap.parse_args()
    import jax

    jax.config.update("jax_enable_x64", args.x64)
    import jax.numpy as jnp
    import numpy as np
    import scipy
    import scipy.optimize

    import anticipax as ax
    from common import header, table, time_compiled
    from numpy_balance import NumpyBalance, problem_dict
    from helpers import make_sweep

    from anticipax._src import balance as B, support as S
    print(header("respond: whole responses, batched over threats"))
    print(f"versions: scipy {scipy.__version__}")
    character, motion = ax.load_default()
    motion = ax.cycle(motion, 3.8)
    from anticipax._src.respond import window_frames

    W = window_frames(motion, None, WINDOW_S)
    print(f"clip: humanoid3d walk x{motion.num_frames} frames at {motion.fps:.0f} fps; window {WINDOW_S} s = {W} frames")
    batches = [int(b) for b in args.batches.split(",")]
    threats = make_sweep(character, motion, max(batches), seed=1, halted=True)
    take = lambda tree, k: jax.tree_util.tree_map(lambda x: x[:k], tree)
    make = lambda solver: jax.jit(jax.vmap(lambda th: ax.respond(character, motion, th, window_s=WINDOW_S,
                                                                  solver=solver)))
    solvers = args.solvers.split(",")
    rows, per_response = [], {}
    for solver, batch in [(s, b) for s in solvers for b in batches]:
        fn = make(solver)
        ins = take(threats, batch)
        t_c, t_r = time_compiled(fn, ins, repeats=5)
        r = fn(ins)
        m = r.metrics
        active = np.asarray(r.timeline.active)
        rows.append({"solver": solver, "batch": batch, "compile s": f"{t_c:.1f}", "run ms": f"{t_r * 1e3:.1f}",
                     "responses/s": f"{batch / t_r:,.0f}", "frames/s": f"{batch * W / t_r:,.0f}",
                     "hits": f"{active.mean():.0%}", "margin >= 0": f"{np.mean(np.asarray(m.min_margin_m)[active] >= 0):.0%}",
                     "max skate cm": f"{np.asarray(m.foot_skate_cm).max():.2f}",
                     "converged": f"{np.asarray(m.converged_fraction)[active].mean():.1%}"})
        per_response[solver, batch] = t_r / batch
    # scipy baseline: frame problems of the first responses, solved one by one
    r = make(solvers[0])(take(threats, 4))
    probs = []
    for i in range(4):
        ri = jax.tree_util.tree_map(lambda x: x[i], r)
        for k in np.flatnonzero(np.asarray(ri.weights.engaged))[:: max(1, W // 8)]:
            pose = jax.tree_util.tree_map(lambda x: x[k], ri.outcomes.pose)
            sup = ax.Support(ri.support.positions_m, ri.support.rotations, ri.support.placed)
            stood = S.ground_pose(character, pose, sup)
            head = ax.fk(character, stood)[character.rig.head]
            probs.append(B._make_problem(character, stood, sup, ri.com_m[k, jnp.asarray([0, 2])], head,
                                         jnp.asarray(1.0, head.dtype)))
    times = []
    for prob in probs[: args.scipy]:
        nb = NumpyBalance(character, problem_dict(prob))
        x0 = np.asarray(prob.p0[character.rig.pelvis])[[0, 2]].astype(float) + 0.05
        t0 = time.perf_counter()
        scipy.optimize.minimize(nb.cost, x0, method="BFGS", options={"gtol": 1e-10})
        times.append(time.perf_counter() - t0)
    t_frame = statistics.median(times)
    rows.append({"solver": "scipy BFGS", "batch": f"{len(times)} frames", "compile s": "-",
                 "run ms": f"{t_frame * 1e3:.1f} per frame", "responses/s": f"{1.0 / (t_frame * W):,.2f}",
                 "frames/s": f"{1.0 / t_frame:,.0f}"})
    print(table(rows, list(rows[0])))
    env = dict(os.environ, JAX_ENABLE_X64="1" if args.x64 else "0")
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", COLD], capture_output=True, text=True, env=env)
    cold = float(out.stdout.strip().splitlines()[-1]) if out.returncode == 0 else float("nan")
    print()
    print(f"cold start (fresh process, no cache, import to first response): {cold:.1f} s "
          f"(wall {time.perf_counter() - t0:.1f} s)")
    print("time per response against the scipy per-frame balance loop (median):")
    for (solver, batch), t in per_response.items():
        print(f"  {solver}, batch {batch}: {t * 1e3:.3f} ms per response, {t_frame * W / t:,.0f}x scipy")


if __name__ == "__main__":
    main()
