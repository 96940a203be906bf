"""The tuning program: the loss over a batch of threats and its gradient, in one compiled
program, with the parameters as a vector in relative coordinates; and the batching of its inputs."""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .. import programs
from ..motion import Motion
from ..params import FRACTIONS, RuleParams
from ..respond import respond
from ..threat import Threat
from ..xla import TUNING


PARAM_NAMES = tuple(f.name for f in dataclasses.fields(RuleParams))


#: The fields :func:`tune` moves by default: the rules' gains, angles, reaches and phase lengths
#: (their style); perception (look-ahead, miss margin, startle latency), thresholds and foot
#: placement stay as given (``plant_lookahead_s`` also sets the first frame with both feet held,
#: so the balance term steps where that frame changes, between smooth stretches).
DEFAULT_FREE = ("startle_neck_deg", "startle_trunk_deg", "startle_clavicle_deg", "startle_arm_pull",
                "startle_knee_deg", "lean_max_deg", "lean_gain", "lean_pelvis_fraction", "turn_max_deg",
                "turn_neck_max_deg", "turn_gain", "recoil_max", "recoil_gain", "recoil_mass_weight",
                "recoil_neck_deg", "recoil_clavicle_deg", "block_reach_m", "block_reach_per_size_m",
                "block_hand_spacing_m", "brace_shift_m", "head_follow", "sustain_lead_s", "hold_s", "return_s")


def tuning_com_tol_m(dtype) -> float:
    """The balance's tolerance on the projected COM in the tuning program, metres: 1 um in
    float64, the response's own 0.1 mm in float32 (whose COM carries about 1e-6 m of rounding).
    The gradient is that of the exact balance (implicit differentiation at its solution); the
    loss, of the search stopped at its tolerance. Stopped at 0.1 mm, the two parted by 2.8 % on
    a derivative of the damage in ``head_follow`` (3.41e-4 against central differences of
    3.32e-4), at 1 um by 0.12 % (3.4068e-4 against 3.4026e-4), and at 1e-9 m they agree to 1e-5
    (float64, the tuning tests' four aimed threats).

    Arguments:
        dtype: the clip's floating dtype.

    Returns:
        The tolerance in metres.
    """
    return 1e-6 if jnp.dtype(dtype) == jnp.float64 else 1e-4


#: Fields whose sum is the response window (:func:`anticipax.response_window_s`).
WINDOW_FIELDS = ("lookahead_s", "startle_latency_s", "hold_s", "return_s")


def default_bounds(params0: RuleParams, window_margin_s: float = 0.25, free=DEFAULT_FREE) -> dict:
    """``{field: (lo, hi)}``: every field non-negative, times at least 10 ms, fractions in
    ``[0, 1]``; the free fields of the response window (:data:`WINDOW_FIELDS`) may grow by
    ``window_margin_s`` between them (so the window fixed at the start holds the response)."""
    free_window = [n for n in WINDOW_FIELDS if n in free]
    out = {}
    for n in PARAM_NAMES:
        lo = 0.01 if n.endswith("_s") else 0.0
        hi = 1.0 if n in FRACTIONS else math.inf
        if n in free_window:
            hi = float(getattr(params0, n)) + window_margin_s / len(free_window)
        out[n] = (lo, hi)
    return out


def params_vector(params: RuleParams, dtype):
    return jnp.stack([jnp.asarray(getattr(params, n), dtype) for n in PARAM_NAMES])


def params_from_vector(vec) -> RuleParams:
    return RuleParams(**{n: vec[i] for i, n in enumerate(PARAM_NAMES)})


def batch_terms(theta, base, scale, character, clip, threats, examples, objective, window_s, startle=True):
    """The tuning program's forward half: the objective's terms ``(N, 4)`` for each of the ``N``
    threats at the parameters ``base + scale * theta`` (see :func:`batch_loss`), no gradient."""
    params = params_from_vector(base + scale * theta)

    def one(threat, example):
        # reverse mode only (batch_loss): the balance's smaller implicit derivative
        r = respond(character, clip, threat, params, startle=startle, window_s=window_s, derivative="vjp",
                    com_tol_m=tuning_com_tol_m(clip.rotations.dtype))
        return objective.terms(character, clip, r, example)

    return jax.vmap(one)(threats, examples)


def loss_and_grad(theta, base, scale, character, clip, threats, examples, objective, window_s, startle=True):
    """What :func:`batch_loss` computes, as a function to trace: ``(loss, gradient, terms)``."""

    def loss(th):
        terms = batch_terms(th, base, scale, character, clip, threats, examples, objective, window_s, startle)
        return jnp.mean(terms @ objective.weights.astype(terms.dtype)), terms

    (value, terms), grad = jax.value_and_grad(loss, has_aux=True)(theta)
    return value, grad, terms


#: The tuning program compiled on its own, at XLA's default optimisation whatever ``XLA_FLAGS`` say.
batch_loss_program = eqx.filter_jit(loss_and_grad, compiler_options=TUNING)


def batch_loss(theta, base, scale, character, clip, threats, examples, objective, window_s, startle=True):
    """The tuning program: ``(loss, gradient with respect to theta, terms (N, 4))`` of the
    parameters ``base + scale * theta`` (vectors in :class:`~anticipax.RuleParams` field order),
    the loss being ``objective`` averaged over the ``N`` threats (``examples``: one motion per
    threat, batched; :func:`tune` passes the clip where there are none). ``window_s``: the
    response window.

    A top-level program (not for use inside another ``jit``): it compiles at XLA's default
    optimisation whatever ``XLA_FLAGS`` say (:data:`anticipax._src.xla.TUNING`). It runs
    as an exported program (:mod:`anticipax._src.programs`, ``always``): where
    :func:`~anticipax.keep_traced_programs` names a folder (the command line does), a new process
    runs it from there without tracing it (half a minute for this program), and finds its
    compilation in the persistent cache whichever process traced it."""
    args = (theta, base, scale, character, clip, threats, examples, objective)
    return programs.run("tune", loss_and_grad, args, dict(window_s=float(window_s), startle=bool(startle)),
                        batch_loss_program, compiler_options=TUNING, always=True)


def batched_threats(threats, where):
    if not isinstance(threats, Threat):
        raise TypeError(f"tune: {where} must be an anticipax Threat (batched, one per row); got {type(threats).__name__}")
    if np.ndim(threats.radius_m) == 0:
        threats = jax.tree_util.tree_map(lambda x: jnp.asarray(x)[None], threats)
    if np.ndim(threats.radius_m) != 1 or np.shape(threats.position_m)[-1:] != (3,):
        raise ValueError(f"tune: {where} must have one leading batch axis (radius_m of shape (N,)); got "
                         f"{np.shape(threats.radius_m)}")
    return threats


def batched_examples(examples, n, clip, where):
    if examples is None:
        return None
    if isinstance(examples, (list, tuple)):
        if not all(isinstance(e, Motion) for e in examples):
            raise TypeError(f"tune: {where} must be Motions")
        for i, e in enumerate(examples):
            if np.shape(e.rotations) != np.shape(clip.rotations) or abs(e.frame_time_s - clip.frame_time_s) > 1e-9:
                raise ValueError(f"tune: {where}[{i}] has {e.num_frames} frames of {e.num_joints} joints at {e.fps:.3f} "
                                 f"fps; the clip {clip.num_frames} of {clip.num_joints} at {clip.fps:.3f}")
        stack = lambda get: None if get(examples[0]) is None else jnp.stack([jnp.asarray(get(e)) for e in examples])
        examples = Motion(stack(lambda e: e.root_positions), stack(lambda e: e.rotations), clip.frame_time_s,
                          stack(lambda e: e.translations))
    if not isinstance(examples, Motion):
        raise TypeError(f"tune: {where} must be a Motion batch or a list of Motions; got {type(examples).__name__}")
    if (examples.translations is None) != (clip.translations is None):
        raise ValueError(f"tune: {where} and the clip must both have joint translations or neither")
    shape = np.shape(examples.rotations)
    want = (n, clip.num_frames, clip.num_joints, 4)
    if shape != want:
        raise ValueError(f"tune: {where} rotations have shape {shape}; expected {want} (one motion per threat, "
                         f"the clip's frames and joints)")
    if abs(float(examples.frame_time_s) - float(clip.frame_time_s)) > 1e-9:
        raise ValueError(f"tune: {where} are at {1 / float(examples.frame_time_s):.3f} fps, the clip at {clip.fps:.3f}")
    return Motion(examples.root_positions, examples.rotations, clip.frame_time_s, examples.translations)


def tiled(motion, n):
    """``n`` copies of ``motion`` as one batched Motion."""
    tile = lambda x: None if x is None else jnp.broadcast_to(jnp.asarray(x), (n, *np.shape(x)))
    return Motion(tile(motion.root_positions), tile(motion.rotations), motion.frame_time_s, tile(motion.translations))


def as_program_input(tree, dtype=None):
    """A clip, threats or examples as :func:`batch_loss` takes them: every array a strong
    ``dtype`` array (default: the default float), and a clip without its Euler reference (so one
    compiled program serves every call of the same shapes)."""
    if tree is None:
        return None
    dtype = jnp.result_type(float) if dtype is None else dtype
    if isinstance(tree, Motion):
        tree = Motion(tree.root_positions, tree.rotations, tree.frame_time_s, tree.translations)
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), tree)


def take_samples(tree, idx):
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x)[idx], tree)
