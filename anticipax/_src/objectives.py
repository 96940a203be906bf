"""What a good response is, as differentiable numbers: the objectives that :func:`anticipax.tune`
minimises.

An :class:`Objective` is a weighted sum of four terms of one :class:`~anticipax.Response`
(:data:`TERMS`), each a pure JAX function (``jit``, ``vmap``, ``grad``):

- ``match`` (:func:`match_error`): how far the response is from an *example* of the same skeleton
  over the response window: joint positions and rotations, aligned in time by a soft minimum
  over shifts of the example of up to ``max_shift_s``. Fitting the rules to captured defensive
  motion ("anticipation from example").
- ``damage`` (:func:`predicted_damage`): what the threat would do to the body. The threat's path
  is swept against the body's capsules through the window (sub-frame); the first contact is found
  softly (each capsule's contact is a sigmoid of its surface gap, and a contact counts only where
  no earlier one stopped the threat); its severity is the squared speed of the threat relative to
  the point it hits, over the threat's own squared speed, times the weight of the region hit
  (head 1, torso 0.4, arms 0.05, legs 0.1: a block with the forearm is the cheap way to take a
  hit). A miss costs nothing.
- ``effort`` (:func:`effort`): the departure from the clip: mean squared joint-rotation change
  (rad^2) over the window.
- ``balance`` (:func:`balance_shortfall`): how far the balance margin falls short of
  ``margin_m`` in the frames the response holds both feet (squared, relative to ``margin_m``).

:meth:`Objective.protect` and :meth:`Objective.match_example` make the two common ones; every
objective is the same type (its weights are arrays), so one compiled tuning program serves them
all.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .kinematics import fk_transforms
from .motion import Pose
from .respond import played_clip
from .body import REGIONS, body_capsules, capsule_segments
from .maths import point_segment
from .threat import threat_position, threat_velocity

__all__ = ["Objective", "TERMS", "match_error", "predicted_damage", "effort", "balance_shortfall",
           "REGION_WEIGHTS"]

#: The terms of an objective, in order.
TERMS = ("match", "damage", "effort", "balance")
#: Default weight of a contact on each body region (:data:`anticipax.threat.REGIONS` order).
REGION_WEIGHTS = {"head": 1.0, "torso": 0.4, "arms": 0.05, "legs": 0.1}
#: Samples per clip frame at which the threat's path is swept against the body.
SUBSTEPS = 8


def _f(x):
    return jnp.asarray(x, jnp.result_type(float))


def _window_pose(motion, start, W: int) -> Pose:
    """``W`` frames of ``motion`` from ``start`` (traced), clamped to the clip."""
    idx = jnp.clip(start + jnp.arange(W, dtype=jnp.int32), 0, motion.num_frames - 1)
    tr = None if motion.translations is None else jnp.asarray(motion.translations)[idx]
    return Pose(jnp.asarray(motion.root_positions)[idx], jnp.asarray(motion.rotations)[idx], tr)


def _rotation_error(a, b):
    """``4 (1 - <a, b>^2)``: about the squared angle between unit quaternions (smooth at 0)."""
    d = jnp.sum(a * b, -1)
    return 4.0 * (1.0 - d * d)


def match_error(character, response, example, *, position_scale_m=0.05, rotation_scale_rad=0.1, max_shift_s=0.1,
                shift_tau=0.1):
    """Distance from the response's motion to ``example`` (a Motion of the same skeleton and frame
    rate, as long as the clip) over the response window: per frame, the mean squared joint position
    error over ``position_scale_m^2`` plus the mean squared joint rotation error over
    ``rotation_scale_rad^2``, averaged over the window; then the soft minimum ``-tau log sum_s
    exp(-E_s / tau)`` (``tau = shift_tau``; at most the smallest, by up to ``tau log n``) over the
    example shifted by whole frames, up to ``max_shift_s`` either way (a response that comes a
    frame late matches its example as well as one on time)."""
    motion = response.motion
    W = response.frame_times_s.shape[-1]
    S = int(round(float(max_shift_s) / float(motion.frame_time_s)))
    gen = _window_pose(motion, response.window_start, W)
    ex = _window_pose(example, response.window_start - S, W + 2 * S)
    _, p_gen = fk_transforms(character, gen)
    _, p_ex = fk_transforms(character, ex)
    pos_scale = jnp.asarray(position_scale_m, p_gen.dtype)
    rot_scale = jnp.asarray(rotation_scale_rad, p_gen.dtype)
    errors = []
    for s in range(2 * S + 1):
        dp = jnp.sum(jnp.square(p_gen - p_ex[s:s + W]), -1)  # (W, J)
        dq = _rotation_error(gen.rotations, ex.rotations[s:s + W])
        errors.append(jnp.mean(dp) / pos_scale ** 2 + jnp.mean(dq) / rot_scale ** 2)
    errors = jnp.stack(errors)
    tau = jnp.asarray(shift_tau, errors.dtype)
    return -tau * jax.nn.logsumexp(-errors / tau)


def _sweep(character, response):
    """The threat's centre and the body's capsules at ``SUBSTEPS`` samples per window frame:
    ``(times (K,), threat centre (K, 3), threat velocity (K, 3), segments (K, C, 2, 3), segment
    end velocities (K, C, 2, 3))``; the capsules move linearly between frames."""
    motion, W = response.motion, response.frame_times_s.shape[-1]
    q, p = fk_transforms(character, _window_pose(motion, response.window_start, W))
    seg = capsule_segments(character, q, p)  # (W, C, 2, 3)
    dt = jnp.asarray(motion.frame_time_s, seg.dtype)
    u = jnp.arange(SUBSTEPS, dtype=seg.dtype) / SUBSTEPS  # (S,)
    a, b = seg[:-1], seg[1:]  # (W-1, C, 2, 3)
    K = (W - 1) * SUBSTEPS
    segs = (a[:, None] + u[None, :, None, None, None] * (b - a)[:, None]).reshape(K, *seg.shape[1:])
    vel = jnp.broadcast_to(((b - a) / dt)[:, None], (W - 1, SUBSTEPS, *seg.shape[1:])).reshape(K, *seg.shape[1:])
    times = (response.frame_times_s[:-1, None] + u[None, :] * dt).reshape(K)
    return times, threat_position(response.threat, times), threat_velocity(response.threat, times), segs, vel


def predicted_damage(character, response, *, region_weights=None, contact_softness_m=0.02):
    """The damage the threat would do (see the module docstring): ``sum_k f_k sum_c s_kc w_c
    |v_threat - v_body|^2 / |v_threat|^2``, ``f_k`` the chance that the first contact is at sample
    ``k``, ``s_kc`` capsule ``c``'s share of it, ``w_c`` its region's weight (``region_weights``,
    default :data:`REGION_WEIGHTS`, a dict by region name or an array in
    :data:`~anticipax.threat.REGIONS` order). A capsule's contact is ``sigmoid(-gap /
    contact_softness_m)``, ``gap`` its surface distance from the threat."""
    times, c, v, seg, seg_v = _sweep(character, response)
    dtype = seg.dtype
    _, radii, region = body_capsules(character)
    if region_weights is None:
        region_weights = REGION_WEIGHTS
    if isinstance(region_weights, dict):
        region_weights = [region_weights[r] for r in REGIONS]
    w_c = jnp.asarray(region_weights, dtype)[jnp.asarray(region)]  # (C,)
    K, C = seg.shape[:2]
    centre = jnp.broadcast_to(c[:, None, :], (K, C, 3))
    closest, dist = point_segment(centre, seg[..., 0, :], seg[..., 1, :])
    gap = dist - jnp.asarray(radii, dtype)[None, :] - response.threat.radius_m
    # the fraction along the segment of the closest point: the body point's velocity there
    ab = seg[..., 1, :] - seg[..., 0, :]
    t = jnp.clip(jnp.sum((closest - seg[..., 0, :]) * ab, -1) / jnp.maximum(jnp.sum(ab * ab, -1), 1e-12), 0.0, 1.0)
    v_body = seg_v[..., 0, :] + t[..., None] * (seg_v[..., 1, :] - seg_v[..., 0, :])
    v_rel2 = jnp.sum(jnp.square(v[:, None, :] - v_body), -1)  # (K, C)
    severity = v_rel2 / jnp.maximum(jnp.sum(v * v, -1), 1e-12)[:, None]
    soft = jnp.asarray(contact_softness_m, dtype)
    exists = times >= response.threat.appear_time_s  # no threat before it appears
    log_free = jnp.where(exists[:, None], jax.nn.log_sigmoid(gap / soft), 0.0)  # log P(no contact with c at k)
    log_clear = jnp.sum(log_free, -1)  # (K,) log P(no contact at k)
    log_before = jnp.cumsum(log_clear) - log_clear  # log P(no contact before k)
    first = jnp.exp(log_before) - jnp.exp(log_before + log_clear)  # P(first contact at k)
    # each capsule's share of a contact at k: its contact chance over their sum, as a softmax of
    # the logs (a ratio of chances of 1e-35 loses its derivative in float32)
    share = jax.nn.softmax(jax.nn.log_sigmoid(-gap / soft), axis=-1)
    return jnp.sum(first * jnp.sum(share * w_c[None] * severity, -1))


def effort(character, clip, response):
    """Mean squared change of the joint rotations (rad^2, about) over the window from ``clip`` as
    the response plays it (:func:`~anticipax._src.respond.played_clip`: after the return, the clip
    resumed from its gait phase at the appearance, which is the clip going on, not a change)."""
    W = response.frame_times_s.shape[-1]
    got = _window_pose(response.motion, response.window_start, W).rotations
    played = played_clip(clip, response.timeline.end_s, response.resume_delay_s, response.root_shift_m)
    ref = _window_pose(played, response.window_start, W).rotations
    return jnp.mean(_rotation_error(got, ref.astype(got.dtype)))


def balance_shortfall(response, margin_m=0.02, softness_m=0.005):
    """Mean over the frames the response holds both feet of ``(softplus((margin_m - margin) / s)
    s / margin_m)^2``: about the squared relative shortfall of the balance margin below
    ``margin_m``, nothing above it (zero without such frames)."""
    m = response.margin_m
    target, s = jnp.asarray(margin_m, m.dtype), jnp.asarray(softness_m, m.dtype)
    short = jnp.square(jax.nn.softplus((target - m) / s) * s / target)
    held = response.planted
    n = jnp.sum(held.astype(m.dtype))
    return jnp.sum(jnp.where(held, short, 0.0)) / jnp.maximum(n, 1.0)


class Objective(eqx.Module):
    """A weighted sum of the :data:`TERMS` of one response (see the module docstring); call it
    as ``objective(character, clip, response, example)`` (``example`` only for ``match``).

    Weights (``match``, ``damage``, ``effort``, ``balance``) are arrays, so objectives of other
    weights reuse one compiled program. The other fields set the terms: ``position_scale_m``,
    ``rotation_scale_rad``, ``max_shift_s`` (static) and ``shift_tau`` for ``match``;
    ``region_weights (4,)`` and ``contact_softness_m`` for ``damage``; ``margin_m`` and
    ``margin_softness_m`` for ``balance``.
    """

    match: Float[Array, ""] = eqx.field(default=0.0, converter=_f)
    damage: Float[Array, ""] = eqx.field(default=0.0, converter=_f)
    effort: Float[Array, ""] = eqx.field(default=0.0, converter=_f)
    balance: Float[Array, ""] = eqx.field(default=0.0, converter=_f)
    position_scale_m: Float[Array, ""] = eqx.field(default=0.05, converter=_f)
    rotation_scale_rad: Float[Array, ""] = eqx.field(default=0.1, converter=_f)
    shift_tau: Float[Array, ""] = eqx.field(default=0.1, converter=_f)
    region_weights: Float[Array, " 4"] = eqx.field(default=tuple(REGION_WEIGHTS[r] for r in REGIONS), converter=_f)
    contact_softness_m: Float[Array, ""] = eqx.field(default=0.02, converter=_f)
    margin_m: Float[Array, ""] = eqx.field(default=0.02, converter=_f)
    margin_softness_m: Float[Array, ""] = eqx.field(default=0.005, converter=_f)
    max_shift_s: float = eqx.field(default=0.1, static=True)

    def __check_init__(self):
        checks = {name: v for name, v in ((n, getattr(self, n)) for n in TERMS)}
        for name in ("position_scale_m", "rotation_scale_rad", "shift_tau", "contact_softness_m", "margin_m",
                     "margin_softness_m"):
            checks[name] = getattr(self, name)
        for name, v in checks.items():
            try:
                x = float(v)
            except (TypeError, jax.errors.ConcretizationTypeError):
                continue  # traced: checked where it was made
            positive = name not in TERMS
            if not (x == x and abs(x) != float("inf")) or (x <= 0 if positive else x < 0):
                raise ValueError(f"Objective {name}: expected a finite number {'> 0' if positive else '>= 0'}; got {x}")
        if not (isinstance(self.max_shift_s, (int, float)) and 0 <= self.max_shift_s <= 1.0):
            raise ValueError(f"Objective max_shift_s: expected seconds in [0, 1]; got {self.max_shift_s!r}")

    @classmethod
    def protect(cls, damage=1.0, effort=0.1, balance=1.0, **settings) -> "Objective":
        """Predicted damage plus effort plus balance, weighted (effort, some 0.1 to 0.2 rad^2 for a
        full response, counts a tenth by default: the damage leads)."""
        return cls(damage=damage, effort=effort, balance=balance, **settings)

    @classmethod
    def match_example(cls, match=1.0, **settings) -> "Objective":
        """The distance to an example (``match``), nothing else unless given."""
        return cls(match=match, **settings)

    @property
    def weights(self) -> Float[Array, " 4"]:
        """The weights in :data:`TERMS` order."""
        return jnp.stack([getattr(self, n) for n in TERMS])

    @property
    def needs_example(self) -> bool:
        """The ``match`` weight is not zero (needs concrete weights)."""
        return float(self.match) != 0.0

    def terms(self, character, clip, response, example=None) -> Float[Array, " 4"]:
        """The four terms, unweighted, in :data:`TERMS` order (``match`` is 0 without an example)."""
        dtype = response.margin_m.dtype
        if example is None:
            m = jnp.zeros((), dtype)
        else:
            m = match_error(character, response, example, position_scale_m=self.position_scale_m,
                            rotation_scale_rad=self.rotation_scale_rad, max_shift_s=self.max_shift_s,
                            shift_tau=self.shift_tau)
        d = predicted_damage(character, response, region_weights=self.region_weights,
                             contact_softness_m=self.contact_softness_m)
        e = effort(character, clip, response)
        b = balance_shortfall(response, self.margin_m, self.margin_softness_m)
        return jnp.stack([m, d, e, b]).astype(dtype)

    def __call__(self, character, clip, response, example=None) -> Float[Array, ""]:
        t = self.terms(character, clip, response, example)
        return jnp.sum(self.weights.astype(t.dtype) * t)
