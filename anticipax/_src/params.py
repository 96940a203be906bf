"""The method's parameters: every gain, angle, reach, time and threshold of the anticipation
rules, balance, the timeline and the feet, in one pytree (:class:`RuleParams`), at the bottom of the
package (every stage reads it; it reads nothing).
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

__all__ = ["RuleParams"]


def _as_float(x):
    return jnp.asarray(x, jnp.result_type(float))


#: The fields that are fractions, in ``[0, 1]``; every other field is a non-negative number.
FRACTIONS = ("startle_arm_pull", "lean_pelvis_fraction", "recoil_max", "head_follow")


class RuleParams(eqx.Module):
    """Every gain, limit and threshold of the rules: one pytree of scalar arrays (vmap, grad).

    Angles are degrees, distances metres, times seconds. Sizes are relative to the head radius
    (``size_rel_head``), masses to the body mass, speeds to stature per second.
    """

    # perception and timing
    lookahead_s: Float[Array, ""] = eqx.field(default=1.5, converter=_as_float)  #: look-ahead of the clip
    miss_margin_m: Float[Array, ""] = eqx.field(default=0.15, converter=_as_float)  #: a near miss still counts
    startle_latency_s: Float[Array, ""] = eqx.field(default=0.08, converter=_as_float)  #: EMG onsets 55-83 ms
    # startle: symmetric flinch, scaled by tanh(urgency / startle_urgency_ref)
    startle_urgency_ref: Float[Array, ""] = eqx.field(default=8.0, converter=_as_float)  #: 1/s^2
    startle_neck_deg: Float[Array, ""] = eqx.field(default=20.0, converter=_as_float)
    startle_trunk_deg: Float[Array, ""] = eqx.field(default=10.0, converter=_as_float)
    startle_clavicle_deg: Float[Array, ""] = eqx.field(default=12.0, converter=_as_float)
    startle_arm_pull: Float[Array, ""] = eqx.field(default=0.35, converter=_as_float)  #: hands toward chest
    startle_knee_deg: Float[Array, ""] = eqx.field(default=12.0, converter=_as_float)
    # lean / pull away: lean_max * tanh(lean_gain * size)
    lean_max_deg: Float[Array, ""] = eqx.field(default=25.0, converter=_as_float)
    lean_gain: Float[Array, ""] = eqx.field(default=0.8, converter=_as_float)
    lean_pelvis_fraction: Float[Array, ""] = eqx.field(default=0.3, converter=_as_float)
    # turn away: min(required, turn_max) * tanh(turn_gain * size), neck first
    turn_max_deg: Float[Array, ""] = eqx.field(default=90.0, converter=_as_float)
    turn_neck_max_deg: Float[Array, ""] = eqx.field(default=45.0, converter=_as_float)
    turn_gain: Float[Array, ""] = eqx.field(default=1.0, converter=_as_float)
    # recoil: recoil_max * tanh(recoil_gain * (size + recoil_mass_weight * mass))
    recoil_max: Float[Array, ""] = eqx.field(default=0.6, converter=_as_float)
    recoil_gain: Float[Array, ""] = eqx.field(default=0.7, converter=_as_float)
    recoil_mass_weight: Float[Array, ""] = eqx.field(default=20.0, converter=_as_float)
    recoil_neck_deg: Float[Array, ""] = eqx.field(default=25.0, converter=_as_float)
    recoil_clavicle_deg: Float[Array, ""] = eqx.field(default=15.0, converter=_as_float)
    free_foot_height_m: Float[Array, ""] = eqx.field(default=0.05, converter=_as_float)
    # block: intercept at block_reach_m + block_reach_per_size_m * size back along the path
    block_reach_m: Float[Array, ""] = eqx.field(default=0.12, converter=_as_float)
    block_reach_per_size_m: Float[Array, ""] = eqx.field(default=0.06, converter=_as_float)
    block_frontal_deg: Float[Array, ""] = eqx.field(default=25.0, converter=_as_float)  #: both hands within
    block_hand_spacing_m: Float[Array, ""] = eqx.field(default=0.12, converter=_as_float)
    block_rear_deg: Float[Array, ""] = eqx.field(default=120.0, converter=_as_float)  #: no block from behind
    # balance: a lifted foot lands where the clip puts it down within plant_lookahead_s; the COM is
    # aimed brace_shift_m from the centre of support toward the threat; the head moves head_follow
    # of the pelvis's displacement (1: the upper body keeps its place over the pelvis, 0: the head
    # stays where the rules put it in the world)
    plant_lookahead_s: Float[Array, ""] = eqx.field(default=0.2, converter=_as_float)
    brace_shift_m: Float[Array, ""] = eqx.field(default=0.03, converter=_as_float)
    head_follow: Float[Array, ""] = eqx.field(default=1.0, converter=_as_float)
    # timeline: the sustained pose is reached sustain_lead_s before contact and held hold_s past
    # it, then the clip returns over return_s (each foot following its clip foot's gait, lifted
    # step_height_m while it steps); the startle is left out when it would come less than startle_min_gap_s
    # before the sustained pose; the approach to the sustained pose takes approach_min_s at least
    sustain_lead_s: Float[Array, ""] = eqx.field(default=0.05, converter=_as_float)
    hold_s: Float[Array, ""] = eqx.field(default=0.15, converter=_as_float)
    return_s: Float[Array, ""] = eqx.field(default=0.6, converter=_as_float)
    startle_min_gap_s: Float[Array, ""] = eqx.field(default=0.1, converter=_as_float)
    approach_min_s: Float[Array, ""] = eqx.field(default=0.2, converter=_as_float)
    step_height_m: Float[Array, ""] = eqx.field(default=0.06, converter=_as_float)

    def __check_init__(self):
        """Concrete values within their physical bounds (:data:`FRACTIONS` in ``[0, 1]``, every
        field finite and non-negative); traced ones (inside jit or grad) are the program's to keep."""
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, jax.core.Tracer):
                continue
            v = np.asarray(v, np.float64)
            hi = 1.0 if f.name in FRACTIONS else np.inf
            if not (np.all(np.isfinite(v)) and np.all(v >= 0.0) and np.all(v <= hi)):
                raise ValueError(f"RuleParams {f.name}: expected a finite number "
                                 f"{'in [0, 1]' if hi == 1.0 else '>= 0'}; got {v.tolist()!r}")

    def arrays(self) -> "RuleParams":
        """The same parameters with every field an array. A field set to a Python number by
        ``eqx.tree_at`` (which bypasses the converters) would reach a compiled program as a
        constant, and each new value would compile it again; the entry points call this first.
        Traced fields are left as they are."""
        return jax.tree_util.tree_map(lambda x: x if isinstance(x, jax.Array) else _as_float(x), self)

    @classmethod
    def stack(cls, params) -> "RuleParams":
        """One batch ``(B,)`` of a list of parameter sets, for ``jax.vmap`` (then pass
        ``window_s`` to :func:`~anticipax.respond`, as the parameters are traced)."""
        params = list(params)
        if not params or not all(isinstance(p, RuleParams) for p in params):
            raise ValueError("RuleParams.stack: expected a non-empty list of RuleParams")
        return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *params)

    @classmethod
    def batch(cls, base: "RuleParams | None" = None, **fields) -> "RuleParams":
        """A batch that varies some fields: ``RuleParams.batch(hold_s=[0.1, 0.2, 0.3])`` gives
        three parameter sets, the other fields ``base``'s (default the defaults) shared. Every
        varied field is a 1-D array of the same length; a misfit is named in a ``ValueError``."""
        base = cls() if base is None else base
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(fields) - names)
        if unknown:
            raise ValueError(f"RuleParams.batch: unknown fields {unknown}")
        if not fields:
            raise ValueError("RuleParams.batch: name at least one field to vary")
        sizes = {k: np.shape(v) for k, v in fields.items()}
        n = next(iter(sizes.values()))
        for k, sh in sizes.items():
            if len(sh) != 1 or sh != n:
                raise ValueError(f"RuleParams.batch: {k} must be a 1-D array of {n[0] if len(n) == 1 else 'B'} "
                                 f"values like the others; got shape {sh}")
        out = {f: jnp.broadcast_to(getattr(base, f), n) for f in names}
        out.update({k: jnp.asarray(v, jnp.result_type(float)) for k, v in fields.items()})
        return cls(**out)
