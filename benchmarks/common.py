"""Shared helpers for the benchmark scripts: timing with compile apart, machine facts, tables."""

from __future__ import annotations

import os
import platform
import statistics
import time

import anticipax  # noqa: F401  (first: its XLA settings apply only before JAX starts its backend)


def header(title: str) -> str:
    import jax
    import numpy as np

    dev = jax.devices()[0]
    cpu = platform.processor() or platform.machine()
    lines = [
        f"# {title}",
        f"device: {dev.platform} ({dev.device_kind}), {len(jax.devices())} device(s); host {cpu}, {os.cpu_count()} cores",
        f"versions: python {platform.python_version()}, jax {jax.__version__}, numpy {np.__version__}",
        f"float: {'float64' if jax.config.jax_enable_x64 else 'float32'}; XLA_FLAGS: {os.environ.get('XLA_FLAGS', '')!r}",
    ]
    return "\n".join(lines)


def _median_per_call(call, repeats: int, min_time: float) -> float:
    """Median seconds per call of ``call()`` (which blocks), each timing long enough to trust."""
    n = 1
    while True:
        t0 = time.perf_counter()
        for _ in range(n):
            call()
        if time.perf_counter() - t0 >= min_time or n >= 1 << 20:
            break
        n *= 2
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            call()
        runs.append((time.perf_counter() - t0) / n)
    return statistics.median(runs)


def time_compiled(fn, *args, repeats: int = 7, min_time: float = 0.2):
    """(compile seconds, median run seconds) of a jitted ``fn`` on ``args``.

    Compile time is lowering plus XLA compilation (``fn.lower(*args).compile()``); run time is
    the median over ``repeats`` timings of enough calls to last ``min_time`` each.
    """
    import jax

    t0 = time.perf_counter()
    compiled = fn.lower(*args).compile()
    t_compile = time.perf_counter() - t0
    jax.block_until_ready(compiled(*args))
    return t_compile, _median_per_call(lambda: jax.block_until_ready(compiled(*args)), repeats, min_time)


def time_python(fn, *args, repeats: int = 7, min_time: float = 0.2) -> float:
    """Median seconds per call of a plain Python/numpy ``fn``."""
    fn(*args)
    return _median_per_call(lambda: fn(*args), repeats, min_time)


def time_mujoco_rollout(mj_model, init_states, nstep: int, threads: int = 2, repeats: int = 3) -> float:
    """Median seconds of C MuJoCo's ``rollout`` of ``init_states (B, state size)`` (full-physics
    states) over ``nstep`` steps on ``threads`` threads, after one warm-up."""
    import mujoco
    import numpy as np
    from mujoco import rollout

    datas = [mujoco.MjData(mj_model) for _ in range(threads)]
    rollout.rollout(mj_model, datas, init_states, nstep=nstep)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        rollout.rollout(mj_model, datas, init_states, nstep=nstep)
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def standing_rest_q(model):
    """Generalized coordinates ``(nq,)`` (numpy) of ``model`` in its rest pose, its lowest contact
    point on the ground (y = 0)."""
    import jax.numpy as jnp
    import numpy as np

    from anticipax import Pose, dynamics as dyn

    rest = Pose(jnp.zeros(3), jnp.tile(jnp.asarray([1.0, 0.0, 0.0, 0.0]), (model.num_joints, 1)))
    q0 = np.array(dyn.pose_to_q(model, rest), float)
    q0[1] = -float(jnp.min(dyn.lowest_points(model, jnp.asarray(q0))))
    return q0


def table(rows: list[dict], columns: list[str]) -> str:
    widths = {c: max(len(c), *(len(str(r.get(c, ""))) for r in rows)) for c in columns}
    out = ["| " + " | ".join(c.ljust(widths[c]) for c in columns) + " |",
           "|" + "|".join("-" * (widths[c] + 2) for c in columns) + "|"]
    for r in rows:
        out.append("| " + " | ".join(str(r.get(c, "")).ljust(widths[c]) for c in columns) + " |")
    return "\n".join(out)
