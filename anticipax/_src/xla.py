"""XLA settings anticipax applies at import, before JAX starts its backend.

The CPU backend's newer fusion emitters take about 30 % longer to compile anticipax's programs
than the legacy ones, for the same speed of the compiled code (measured by
``benchmarks/compile.py``), so ``--xla_cpu_use_fusion_emitters=false`` is added to
``XLA_FLAGS`` unless the flag is set already, JAX has started its backend already (then the
setting would not apply), or ``ANTICIPAX_XLA_DEFAULTS=0``.
"""

from __future__ import annotations

import os

FLAGS = ("--xla_cpu_use_fusion_emitters=false",)


def apply_defaults() -> bool:
    """Add :data:`FLAGS` to ``XLA_FLAGS`` where they can still take effect; returns whether they did."""
    if os.environ.get("ANTICIPAX_XLA_DEFAULTS", "1") == "0":
        return False
    try:
        from jax._src import xla_bridge

        if xla_bridge.backends_are_initialized():
            return False
    except (ImportError, AttributeError):  # another jax: leave its flags alone
        return False
    current = os.environ.get("XLA_FLAGS", "")
    add = [f for f in FLAGS if f.split("=")[0] not in current]
    if add:
        os.environ["XLA_FLAGS"] = " ".join([current, *add]).strip()
    return True
