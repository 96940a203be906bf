"""XLA settings anticipax applies at import, before JAX starts its backend.

The CPU backend's newer fusion emitters take about 30 % longer to compile anticipax's programs
than the legacy ones, for the same speed of the compiled code (measured by
``benchmarks/compile.py``), so ``--xla_cpu_use_fusion_emitters=false`` is added to
``XLA_FLAGS`` unless the flag is set already, JAX has started its backend already (then the
setting would not apply), or ``ANTICIPAX_XLA_DEFAULTS=0``.

:func:`quick_compile` is for a process that compiles more than it runs (the command line's
``demo`` and ``respond``, a test suite): it turns LLVM's optimisation off
(``--xla_backend_optimization_level=0``), which compiles a response program in about half the
time of XLA's default level 3, for code that runs 2-3.6 times slower (docs/benchmarks.md). The
programs (their HLO) are the same; only the machine code differs. ``anticipax generate``, which
runs its program over many batches, keeps the default, and so does the tuning program, which runs
once per step (:data:`TUNING`).
"""

from __future__ import annotations

import os

FLAGS = ("--xla_cpu_use_fusion_emitters=false",)
#: what :func:`quick_compile` adds
QUICK_FLAGS = ("--xla_backend_optimization_level=0",)
#: compiler options of the tuning program: XLA's default optimisation, level 3, whatever
#: ``XLA_FLAGS`` say. A tuning run evaluates its program once per step, hundreds of times, and at
#: level 0 a step takes about 1.6 times as long (0.8 s against 0.5 s: float64, 4 threats, 2 cores)
#: for a compile a tenth to a fifth shorter (177-226 s against 224-252 s with the trace, two runs
#: each, with other work beside them). Its gradients are the same at both levels (to 1e-13 relative), and finite at both
#: since the minima it differentiates are :func:`anticipax._src.maths.lowest` (``jnp.min``'s
#: gradient came out NaN at level 0)
TUNING = {"xla_backend_optimization_level": 3}


def apply_defaults() -> bool:
    """Add :data:`FLAGS` to ``XLA_FLAGS`` where they can still take effect; returns whether they did."""
    if os.environ.get("ANTICIPAX_XLA_DEFAULTS", "1") == "0":
        return False
    return _add(FLAGS)


def quick_compile() -> bool:
    """Add :data:`QUICK_FLAGS` to ``XLA_FLAGS`` (LLVM's optimisation off) where they can still take
    effect: before JAX starts its backend, and where neither ``XLA_FLAGS`` sets the level already
    nor ``ANTICIPAX_XLA_DEFAULTS=0``. Returns whether the process compiles quick (also when
    ``XLA_FLAGS`` asked for it)."""
    if os.environ.get("ANTICIPAX_XLA_DEFAULTS", "1") != "0":
        _add(QUICK_FLAGS)
    return is_quick()


def is_quick() -> bool:
    """Whether ``XLA_FLAGS`` turns LLVM's optimisation off."""
    return any(f in os.environ.get("XLA_FLAGS", "").split() for f in QUICK_FLAGS)


def _add(flags) -> bool:
    try:
        from jax._src import xla_bridge

        if xla_bridge.backends_are_initialized():
            return False
    except (ImportError, AttributeError):  # another jax: leave its flags alone
        return False
    current = os.environ.get("XLA_FLAGS", "")
    add = [f for f in flags if f.split("=")[0] not in current]
    if add:
        os.environ["XLA_FLAGS"] = " ".join([current, *add]).strip()
    return True
