"""Compile time of every public program: trace, lower and XLA compile seconds apart, the size of
the program (StableHLO lines), and whether a second process finds it in the persistent
compilation cache.

    python benchmarks/compile.py [--x64] [--quick] [--programs respond,batch,...] [--no-second]
    python benchmarks/compile.py --census [--programs gradient] [--top 20]

``--quick`` compiles as the command line's ``demo`` and ``respond`` do, with LLVM's
optimisation off (``anticipax._src.xla.quick_compile``); the ``run ms`` column (median of three
runs of the compiled program) shows what that costs.

Programs (humanoid3d, its walk repeated to 3.8 s, float32 unless --x64):

- ``respond``: one response, ``ax.respond(character, clip, threat)``;
- ``batch``: a batch of 1024 threats, ``jax.vmap`` of the same;
- ``simulate``: one response with its impact simulated (``ax.simulate(character, clip, response)``);
- ``dataset``: the generation program of ``anticipax generate`` (64 lanes of the draw and the
  response);
- ``gradient``: the tuning program (loss and gradient over 4 threats, reverse mode through the
  whole response; what ``anticipax tune`` runs every step);
- ``step``: one step of the dynamics integrator.

Every program takes the character, the clip and the threats as arguments (nothing baked in as a
constant). The first process compiles them into an empty cache folder; a second process then
traces, lowers and compiles the same programs with that folder and reports, per program, the
persistent cache's hits (``jax.monitoring``'s ``/jax/compilation_cache/cache_hits`` events) and
its compile seconds. A ``second clip`` row times ``respond`` again on another clip of the same
rig (the run clip instead of the walk), to show whether switching clip recompiles, and a last
line times a new process's first response with a warm cache, with and without kept programs
(:func:`anticipax.keep_traced_programs`, which skips tracing).

``--census`` traces the programs only (no compile) and prints where their operations come from:
the jaxpr equations, those of every nested program (loop bodies, branches, derivative rules)
included, grouped by the innermost function of anticipax on their traceback. Equations a
derivative rule makes when JAX transposes it carry the call site of the rule: the balance
solver's reverse-mode rule counts under ``solver.py:solve``. JAX keeps only the innermost frames
of each traceback (6-14 here): equations made deep inside JAX (batching rules, ``jnp``
indexing) whose kept frames hold no anticipax function count under ``(jax)``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(__file__))

PROGRAMS = ("respond", "batch", "simulate", "dataset", "gradient", "step")
BATCH = 1024
TUNE_N = 4


def _setup():
    import jax
    import jax.numpy as jnp
    import numpy as np

    import anticipax as ax

    character, walk = ax.load_default()
    clip = ax.cycle(walk, 3.8)
    th = ax.aimed_threat(character, clip, "front-left", "head", 8.0, 0.11, 0.45, 0.3, 0.5)
    n = BATCH
    rng = np.random.default_rng(0)
    az = rng.uniform(-180, 180, n)
    many = [ax.aimed_threat(character, clip, float(a), "chest", 8.0, 0.1, 0.5, 0.3, 0.5) for a in az[:8]]
    stack = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *many)
    batch = jax.tree_util.tree_map(lambda x: jnp.resize(x, (n, *x.shape[1:])), stack)
    return ax, character, clip, th, batch


def _programs(names):
    """``{name: (function, args)}``: each a pure function of arrays and static data."""
    import jax
    import jax.numpy as jnp

    ax, character, clip, th, batch = _setup()
    out = {}
    if "respond" in names:
        out["respond"] = (lambda c, m, t: ax.respond(c, m, t), (character, clip, th))
    if "batch" in names:
        out["batch"] = (lambda c, m, t: jax.vmap(lambda x: ax.respond(c, m, x))(t), (character, clip, batch))
    if "simulate" in names:
        from anticipax import dynamics as dyn

        model = dyn.make_model(character)  # numpy, at the edge: an argument of the program
        out["simulate"] = (lambda c, m, t, mdl: dyn.simulate(c, m, ax.respond(c, m, t), model=mdl),
                           (character, clip, th, model))
    if "dataset" in names:
        from anticipax._src.dataset.program import record
        from anticipax._src.respond import pad_clip, window_frames
        from anticipax._src.sampler import Sampler

        sampler = Sampler(seed=0)
        W = window_frames(clip, None, sampler.window_s())
        out["dataset"] = (lambda c, m, n, i: jax.vmap(lambda k: record(c, m, n, sampler, True, W, k))(i),
                          (character, pad_clip(clip), jnp.asarray(clip.num_frames, jnp.int32),
                           jnp.arange(64, dtype=jnp.int32)))
    if "gradient" in names:
        from anticipax._src.tune import PARAM_NAMES, as_program_input
        from anticipax._src.tune.program import loss_and_grad

        import numpy as np

        p0 = np.asarray([float(getattr(ax.RuleParams(), n)) for n in PARAM_NAMES])
        dtype = jnp.result_type(float)
        base = jnp.asarray(p0, dtype)
        scale = jnp.asarray(np.where(p0 != 0, np.abs(p0), 1.0), dtype)
        threats = jax.tree_util.tree_map(lambda x: x[:TUNE_N], batch)
        clip_in = as_program_input(clip)
        tile = lambda x: jnp.broadcast_to(x, (TUNE_N, *x.shape))
        examples = ax.Motion(tile(clip_in.root_positions), tile(clip_in.rotations), clip.frame_time_s)
        window_s = ax.response_window_s() + 0.25
        out["gradient"] = (lambda th_, b, s, c, m, t, e, o: loss_and_grad(th_, b, s, c, m, t, e, o, window_s),
                           (jnp.zeros(len(PARAM_NAMES), dtype), base, scale, character, clip_in,
                            as_program_input(threats), examples, ax.Objective.protect()))
    if "step" in names:
        from anticipax import dynamics as dyn

        model = dyn.make_model(character)
        q0 = dyn.pose_to_q(model, clip.pose(10))
        state = dyn.initial_state(model, q0)
        tq = jnp.asarray(clip.rotations[10])
        out["step"] = (lambda mdl, s, q: dyn.step(mdl, dyn.SimParams(), s, q, jnp.zeros_like(q[:, :3]),
                                                 dyn.no_ball(q.dtype)),
                       (model, state, tq))
    return out


def _measure(fn, args, options=None):
    """trace, lower, compile seconds (with XLA ``options``), StableHLO lines, and the compiled
    program's run time."""
    import equinox as eqx
    import jax

    dyn_args, static = eqx.partition(args, eqx.is_array)
    jitted = jax.jit(lambda d: fn(*eqx.combine(d, static)))
    t0 = time.perf_counter()
    traced = jitted.trace(dyn_args)
    t1 = time.perf_counter()
    lowered = traced.lower()
    t2 = time.perf_counter()
    lines = lowered.as_text().count("\n")
    t3 = time.perf_counter()
    compiled = lowered.compile(options)
    t4 = time.perf_counter()
    jax.block_until_ready(compiled(dyn_args))
    runs = []
    for _ in range(3):
        t5 = time.perf_counter()
        jax.block_until_ready(compiled(dyn_args))
        runs.append(time.perf_counter() - t5)
    return {"trace s": t1 - t0, "lower s": t2 - t1, "compile s": t4 - t3, "lines": lines,
            "run ms": 1e3 * sorted(runs)[1]}


def census(fn, args, top):
    """``(total, [(count, where)])``: the program's jaxpr equations, nested ones included, by the
    innermost anticipax function on each one's traceback (the ``top`` most)."""
    import collections

    import equinox as eqx
    import jax
    from jax._src import core

    dyn_args, static = eqx.partition(args, eqx.is_array)
    closed = jax.make_jaxpr(lambda d: fn(*eqx.combine(d, static)))(dyn_args)
    counts = collections.Counter()
    total = 0
    todo = [closed.jaxpr]
    while todo:
        jaxpr = todo.pop()
        for eqn in jaxpr.eqns:
            total += 1
            tb = eqn.source_info.traceback
            ours = [f for f in (tb.frames if tb is not None else ()) if "/anticipax/" in f.file_name]
            where = f"{ours[0].file_name.split('/anticipax/')[-1]}:{ours[0].function_name}" if ours else "(jax)"
            counts[where] += 1
            for p in eqn.params.values():
                for sub in p if isinstance(p, (tuple, list)) else (p,):
                    if isinstance(sub, core.ClosedJaxpr):
                        todo.append(sub.jaxpr)
                    elif isinstance(sub, core.Jaxpr):
                        todo.append(sub)
    return total, [(n, w) for w, n in counts.most_common(top)]


def _hits():
    import jax

    counts = {"hits": 0, "misses": 0}

    def listen(event, **kw):
        if event == "/jax/compilation_cache/cache_hits":
            counts["hits"] += 1
        elif event == "/jax/compilation_cache/cache_misses":
            counts["misses"] += 1

    jax.monitoring.register_event_listener(listen)
    return counts


def run(names, cache, x64):
    import jax

    from anticipax._src.xla import TUNING

    jax.config.update("jax_enable_x64", x64)
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    counts = _hits()
    results = {}
    progs = _programs(names)
    for name in names:
        before = dict(counts)
        fn, args = progs[name]
        # the tuning program compiles at XLA's default whatever the flags (xla.TUNING)
        r = _measure(fn, args, TUNING if name == "gradient" else None)
        r["cache hits"] = counts["hits"] - before["hits"]
        results[name] = r
        print(json.dumps({name: r}), file=sys.stderr, flush=True)
    return results


def second_clip(x64):
    """``respond`` on the walk, then on the run clip (same rig): seconds of the second call."""
    import jax

    import anticipax as ax

    jax.config.update("jax_enable_x64", x64)
    character, walk = ax.load_default()
    _, run_clip = ax.load_default("run")
    a, b = ax.cycle(walk, 3.8), ax.cycle(run_clip, 3.8)
    th_a = ax.aimed_threat(character, a, "front", "chest", 8.0, 0.1, 0.5, 0.3, 0.5)
    th_b = ax.aimed_threat(character, b, "front", "chest", 8.0, 0.1, 0.5, 0.3, 0.5)
    t0 = time.perf_counter()
    jax.block_until_ready(ax.respond(character, a, th_a))
    t1 = time.perf_counter()
    jax.block_until_ready(ax.respond(character, b, th_b))
    t2 = time.perf_counter()
    jax.block_until_ready(ax.respond(character, b, th_b))
    t3 = time.perf_counter()
    return {"first call s": t1 - t0, "other clip s": t2 - t1, "again s": t3 - t2}


_WARM = """
import sys, time
t0 = time.perf_counter()
import jax
import anticipax as ax
jax.config.update("jax_compilation_cache_dir", sys.argv[1])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
if sys.argv[2] == "kept":
    ax.keep_traced_programs(sys.argv[1] + "/anticipax-programs")
character, walk = ax.load_default()
clip = ax.cycle(walk, 3.8)
th = ax.aimed_threat(character, clip, "front-left", "head", 8.0, 0.11, 0.45, 0.3, 0.5)
t1 = time.perf_counter()
jax.block_until_ready(ax.respond(character, clip, th))
print(time.perf_counter() - t1, time.perf_counter() - t0)
"""


def warm_start(x64, repeats=3):
    """A new process's first ``ax.respond`` (and its whole run, from launch) with a warm
    persistent cache, plain and with kept programs (``ax.keep_traced_programs``): medians of
    ``repeats`` processes after one that fills the cache."""
    import statistics

    cache = tempfile.mkdtemp(prefix="anticipax-warm-bench-")
    env = dict(os.environ, JAX_ENABLE_X64="1" if x64 else "0")
    out = {}
    for mode in ("plain", "kept"):
        runs = []
        for k in range(repeats + 1):
            p = subprocess.run([sys.executable, "-c", _WARM, cache, mode], capture_output=True, text=True, env=env)
            if p.returncode != 0:
                raise RuntimeError(p.stderr[-2000:])
            if k:  # the first fills the cache (and the kept program)
                runs.append([float(x) for x in p.stdout.split()])
        out[mode] = (statistics.median(r[0] for r in runs), statistics.median(r[1] for r in runs))
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--x64", action="store_true", help="float64 (default float32)")
    ap.add_argument("--programs", default=",".join(PROGRAMS), help="comma-separated, of: " + ", ".join(PROGRAMS))
    ap.add_argument("--quick", action="store_true", help="LLVM's optimisation off, as the CLI's demo and respond")
    ap.add_argument("--no-second", action="store_true", help="skip the second process (cache check)")
    ap.add_argument("--census", action="store_true",
                    help="trace only, and print where each program's operations come from (by function)")
    ap.add_argument("--top", type=int, default=20, help="with --census: how many functions to list")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    names = [n for n in args.programs.split(",") if n]
    bad = [n for n in names if n not in PROGRAMS]
    if bad:
        ap.error(f"unknown programs {bad}; choose from {PROGRAMS}")
    if args.quick:
        from anticipax._src.xla import quick_compile

        quick_compile()  # XLA_FLAGS, inherited by the second process
    if args.child:
        print(json.dumps(run(names, args.child, args.x64)))
        return
    from common import header, table

    if args.census:
        import jax

        jax.config.update("jax_enable_x64", args.x64)
        print(header("where the programs' operations come from (jaxpr equations, nested ones included)"))
        progs = _programs(names)
        for name in names:
            total, rows = census(*progs[name], args.top)
            print(f"\n{name}: {total:,} equations")
            print(table([{"equations": f"{n:,}", "share": f"{n / total:.1%}", "innermost anticipax function": w}
                         for n, w in rows], ["equations", "share", "innermost anticipax function"]))
        return
    print(header("compile time of the public programs"))
    cache = tempfile.mkdtemp(prefix="anticipax-compile-bench-")
    first = run(names, cache, args.x64)
    second = {}
    if not args.no_second:
        cmd = [sys.executable, __file__, "--child", cache, "--programs", ",".join(names)] + (["--x64"] if args.x64 else [])
        out = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ))
        if out.returncode == 0:
            second = json.loads(out.stdout.strip().splitlines()[-1])
        else:
            print(out.stderr[-2000:], file=sys.stderr)
    rows = []
    for name in names:
        r, s = first[name], second.get(name, {})
        rows.append({"program": name, "trace s": f"{r['trace s']:.2f}", "lower s": f"{r['lower s']:.2f}",
                     "compile s": f"{r['compile s']:.1f}", "run ms": f"{r['run ms']:.1f}",
                     "StableHLO lines": f"{r['lines']:,}",
                     "2nd process: cache hits": str(s.get("cache hits", "-")),
                     "2nd process: compile s": f"{s['compile s']:.2f}" if s else "-"})
    print(table(rows, list(rows[0])))
    if "respond" in names:
        sc = second_clip(args.x64)
        print(f"\nax.respond called plainly (no jax.jit): first call {sc['first call s']:.1f} s; another clip of the "
              f"same rig {sc['other clip s']:.2f} s; the same call again {sc['again s'] * 1e3:.0f} ms")
        if not args.no_second:
            w = warm_start(args.x64)
            print(f"a new process, warm persistent cache (median of 3): first ax.respond {w['plain'][0]:.2f} s "
                  f"({w['plain'][1]:.2f} s from launch); with kept programs (ax.keep_traced_programs, what the CLI "
                  f"does) {w['kept'][0]:.2f} s ({w['kept'][1]:.2f} s from launch): "
                  f"{w['plain'][0] / w['kept'][0]:.1f}x faster")


if __name__ == "__main__":
    main()
