"""Responses per second for dataset generation, end to end (sampling, responses, shards written,
checksums, manifest), against computing the same responses without writing and against a plain
per-response loop, in the same process.

    python benchmarks/generate.py [--n 16384] [--lanes 64] [--shard-size 1024] [--x64] [--loop 32]
                                  [--simulated 512]

The clip is humanoid3d's walk repeated to cover the sampler's appearances and the response window;
threats from the default :class:`anticipax.Sampler` (the whole band of directions, 3-20 m/s, a
quarter thrown). Rows:

- ``generate``: ``anticipax.generate`` into a fresh folder: compile (trace and XLA) apart, then
  the run, responses per second, and the time the computation waited for writes;
- ``compute only``: the same compiled program over the same samples, results fetched to the host
  and dropped: writing's share of the run is ``1 - compute / generate``;
- ``per-response loop``: what a user writes without :func:`generate`: a jitted ``respond`` of one
  threat, called in a Python loop, each result saved with ``numpy.savez`` (timed on ``--loop``
  responses, compile apart).

- ``generate, simulated``: ``anticipax.generate(..., simulate=True)`` of ``--simulated`` samples
  (each hit simulated and returned to the clip, :func:`anticipax.simulate` at its defaults), its
  rate against the kinematic run's (``vs loop`` column: the kinematic per-response loop's).

Targets on a 2-core CPU: >= 400 responses/s kinematic; writing under 5 % of the run.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(__file__))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=16384, help="responses to generate (default 16384)")
    ap.add_argument("--lanes", type=int, default=64, help="responses per device per call (default 64)")
    ap.add_argument("--shard-size", type=int, default=1024, help="samples per shard (default 1024)")
    ap.add_argument("--loop", type=int, default=32, help="responses timed in the per-response loop")
    ap.add_argument("--x64", action="store_true", help="float64 (default float32)")
    ap.add_argument("--simulated", type=int, default=512, help="samples of the simulated run (0: none)")
    args = ap.parse_args()
    import jax

    jax.config.update("jax_enable_x64", args.x64)
    import numpy as np

    import anticipax as ax
    import hashlib

    from anticipax._src.dataset import layout as L, program as P
    from anticipax._src.sampler import draw as draw_one
    from common import header, table

    print(header("generate: datasets of responses, end to end"))
    character, motion = ax.load_default()
    sampler = ax.Sampler()
    motion = ax.cycle(motion, sampler.appear_s[1] + sampler.window_s() + 0.5)
    devices = jax.local_devices()
    print(f"clip: humanoid3d walk x{motion.num_frames} frames at {motion.fps:.0f} fps; n {args.n}, lanes {args.lanes}, "
          f"shard size {args.shard_size}, {len(devices)} device(s)")
    rows = []
    folder = tempfile.mkdtemp(prefix="anticipax-bench-")
    try:
        out = os.path.join(folder, "data")
        rep = ax.generate(character, motion, sampler, args.n, out, shard_size=args.shard_size, lanes=args.lanes,
                         progress=False)
        run = rep.seconds - rep.compile_s
        size = sum(os.path.getsize(os.path.join(out, f)) for f in os.listdir(out))
        rows.append({"what": "generate", "compile s": f"{rep.compile_s:.1f}", "run s": f"{run:.2f}",
                     "responses/s": f"{args.n / run:,.0f}", "writing s": f"{rep.writing_s:.2f}", "waited s": f"{rep.write_s:.2f}",
                     "written MB": f"{size / 1e6:,.0f}", "vs loop": ""})

        # the same program, the same samples, nothing written
        ds = ax.load_dataset(out)
        with open(os.path.join(out, L.CONTEXT), "rb") as f:
            context = f.read()
        program, arrays = P.build_program(*L.decode_context(context), sampler, True, ds.header["window_s"], args.lanes)
        compiled = program.bind(arrays, devices)
        plan = L.Plan(args.n, args.shard_size, args.lanes)
        t0 = time.perf_counter()
        for k in range(plan.num_shards):
            P.compute_shard(compiled, devices, plan, k, 4 * args.lanes * len(devices), None)
        compute = time.perf_counter() - t0
        rows.append({"what": "compute only", "compile s": "(same)", "run s": f"{compute:.2f}",
                     "responses/s": f"{args.n / compute:,.0f}", "writing s": "-", "waited s": "-", "written MB": "0",
                     "vs loop": ""})

        # a plain loop: one jitted respond per threat, np.savez each
        clip = P.cast_floats(motion, jax.numpy.result_type(float))
        draw = jax.jit(jax.vmap(lambda i: draw_one(sampler, character, clip, i)))
        threats, params, _ = draw(np.arange(args.loop, dtype=np.int32))
        one = jax.jit(lambda th, p: ax.respond(character, clip, th, p, window_s=ds.header["window_s"]))
        pick = lambda tree, i: jax.tree_util.tree_map(lambda x: x[i], tree)
        t0 = time.perf_counter()
        jax.block_until_ready(one(pick(threats, 0), pick(params, 0)))
        loop_compile = time.perf_counter() - t0
        t0 = time.perf_counter()
        for i in range(args.loop):
            r = one(pick(threats, i), pick(params, i))
            np.savez(os.path.join(folder, f"loop_{i}.npz"), rotations=np.asarray(r.motion.rotations),
                     root=np.asarray(r.motion.root_positions), margin=np.asarray(r.margin_m))
        loop = (time.perf_counter() - t0) / args.loop
        rows.append({"what": "per-response loop", "compile s": f"{loop_compile:.1f}", "run s": f"{loop * args.n:.1f} (est.)",
                     "responses/s": f"{1 / loop:,.0f}", "writing s": "-", "waited s": "-", "written MB": "-",
                     "vs loop": "1x"})
        for r in rows[:2]:
            r["vs loop"] = f"{args.n / float(r['run s']) * loop:,.1f}x"
        if args.simulated:
            n_s = -(-args.simulated // args.lanes) * args.lanes
            out_s = os.path.join(folder, "simulated")
            rep_s = ax.generate(character, motion, sampler, n_s, out_s, shard_size=n_s, lanes=args.lanes,
                                progress=False, simulate=True)
            run_s = rep_s.seconds - rep_s.compile_s
            size = sum(os.path.getsize(os.path.join(out_s, f)) for f in os.listdir(out_s))
            rows.append({"what": "generate, simulated", "compile s": f"{rep_s.compile_s:.1f}", "run s": f"{run_s:.2f}",
                         "responses/s": f"{n_s / run_s:,.1f}", "writing s": f"{rep_s.writing_s:.2f}",
                         "waited s": f"{rep_s.write_s:.2f}", "written MB": f"{size / 1e6:,.0f}",
                         "vs loop": f"{n_s / run_s * loop:,.2f}x"})
            sim = ax.load_dataset(out_s)
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    print(table(rows, list(rows[0])))
    hit = ds.columns["timeline/active"]
    print(f"window {ds.header['window_s']} s = {ds.header['window_frames']} frames; hits {hit.mean():.0%}; returns "
          f"shortened to fit the window {ds.columns['timeline/compressed'][hit].mean():.1%} of hits; balance "
          f"margin >= 0 in {np.mean(ds.columns['metrics/min_margin_m'][hit] >= 0):.1%} of hits")
    print(f"writing: {rep.writing_s:.2f} s of work ({rep.writing_s / run:.1%} of the run, target < 5%; shards in a "
          f"background thread, {rep.write_s:.2f} s waited for); end to end {1.0 - compute / run:+.1%} slower than "
          f"computing alone (one run each: within the machine's noise of a few %); {args.n / run:,.0f} responses/s "
          f"end to end (target >= 400 kinematic)")
    if args.simulated:
        c = sim.columns
        print(f"simulated: {n_s / run_s:,.1f} responses/s, {run / args.n / (run_s / n_s):.3f}x the kinematic rate; "
              f"hits {c['simulation/hit'].mean():.0%}; of the hits, fell {c['simulation/fell'][c['simulation/hit']].mean():.1%}, "
              f"median penetration {100 * np.median(c['simulation/penetration_m'][c['simulation/hit']]):.1f} cm, "
              f"median foot skate {np.median(c['simulation/foot_skate_cm'][c['simulation/hit']]):.1f} cm a frame")


if __name__ == "__main__":
    main()
