"""Tuning the rules by gradient: :func:`tune` finds the :class:`~anticipax.RuleParams` that
minimise an :class:`~anticipax.objectives.Objective`, averaged over a batch of threats.

The response (:func:`anticipax.respond`) is one differentiable function of its parameters, so
the loss over ``N`` threats and its gradient come from one compiled program (``vmap`` over the
threats, ``value_and_grad`` over the parameters; the balance solves differentiate implicitly).
The search is optax's Adam (or any optax optimiser given), in relative coordinates (every free
field moves in units of its starting value, so degrees, metres and gains step alike), projected
onto each field's bounds after every step.

The program takes every parameter and a mask of the free ones, the threats and the objective's
weights as arguments: tuning other fields, other threats of the same number, or another objective
runs the same compiled program.
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
import time
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .body import REGIONS
from .io.clips import load_clip, read_clip_table
from .io.archive import write_bytes
from .io.bvh import load_bvh
from .io.config import ConfigError, Table, read_config
from .io.params import load_params, params_from_dict, params_to_dict, save_params
from .motion import Motion
from .objectives import REGION_WEIGHTS, TERMS, Objective
from .params import RuleParams
from .respond import respond
from .sampler import Sampler, draw
from .threat import Threat, threat_from_spec
from .timeline import response_window_s

__all__ = ["tune", "TuneResult", "DEFAULT_FREE", "default_bounds", "batch_loss", "as_program_input", "TuneConfig",
           "read_tune_config"]

PARAM_NAMES = tuple(f.name for f in dataclasses.fields(RuleParams))
#: The fields :func:`tune` moves by default: the rules' gains, angles, reaches and phase lengths
#: (their style); perception (look-ahead, miss margin, startle latency), thresholds and foot
#: placement stay as given (``plant_lookahead_s``'s gradient is known not to agree with finite
#: differences).
DEFAULT_FREE = ("startle_neck_deg", "startle_trunk_deg", "startle_clavicle_deg", "startle_arm_pull",
                "startle_knee_deg", "lean_max_deg", "lean_gain", "lean_pelvis_fraction", "turn_max_deg",
                "turn_neck_max_deg", "turn_gain", "recoil_max", "recoil_gain", "recoil_mass_weight",
                "recoil_neck_deg", "recoil_clavicle_deg", "block_reach_m", "block_reach_per_size_m",
                "block_hand_spacing_m", "brace_shift_m", "head_follow", "sustain_lead_s", "hold_s", "return_s")
#: Fields whose sum is the response window (:func:`anticipax.response_window_s`).
WINDOW_FIELDS = ("lookahead_s", "startle_latency_s", "hold_s", "return_s")
_FRACTIONS = ("startle_arm_pull", "lean_pelvis_fraction", "recoil_max", "head_follow")


def default_bounds(params0: RuleParams, window_margin_s: float = 0.25, free=DEFAULT_FREE) -> dict:
    """``{field: (lo, hi)}``: every field non-negative, times at least 10 ms, fractions in
    ``[0, 1]``; the free fields of the response window (:data:`WINDOW_FIELDS`) may grow by
    ``window_margin_s`` between them (so the window fixed at the start holds the response)."""
    free_window = [n for n in WINDOW_FIELDS if n in free]
    out = {}
    for n in PARAM_NAMES:
        lo = 0.01 if n.endswith("_s") else 0.0
        hi = 1.0 if n in _FRACTIONS else math.inf
        if n in free_window:
            hi = float(getattr(params0, n)) + window_margin_s / len(free_window)
        out[n] = (lo, hi)
    return out


def _vector(params: RuleParams, dtype):
    return jnp.stack([jnp.asarray(getattr(params, n), dtype) for n in PARAM_NAMES])


def _params(vec) -> RuleParams:
    return RuleParams(**{n: vec[i] for i, n in enumerate(PARAM_NAMES)})


@eqx.filter_jit
def batch_loss(theta, base, scale, character, clip, threats, examples, objective, window_s, startle=True):
    """The tuning program: ``(loss, gradient with respect to theta, terms (N, 4))`` of the
    parameters ``base + scale * theta`` (vectors in :class:`~anticipax.RuleParams` field order),
    the loss being ``objective`` averaged over the ``N`` threats (``examples``: one motion per
    threat, batched; :func:`tune` passes the clip where there are none). ``window_s``: the
    response window."""

    def loss(th):
        params = _params(base + scale * th)

        def one(threat, example):
            r = respond(character, clip, threat, params, startle=startle, window_s=window_s)
            return objective.terms(character, clip, r, example)

        terms = jax.vmap(one)(threats, examples)
        return jnp.mean(terms @ objective.weights.astype(terms.dtype)), terms

    (value, terms), grad = jax.value_and_grad(loss, has_aux=True)(theta)
    return value, grad, terms


@dataclasses.dataclass
class TuneResult:
    """What :func:`tune` found. ``params``: the best parameters (lowest held-out loss, or
    training loss without a held-out set); ``params0``: the start; ``free``: the fields moved;
    ``best_step``, ``steps`` (taken), ``stopped`` (why: ``"steps"``, ``"patience"``,
    ``"gradient"``, ``"not finite"``, ``"callback"``); ``history``: per step (0 is the start)
    ``loss``, ``grad_norm``, ``holdout_loss`` (NaN without a held-out set), ``terms (steps + 1,
    4)`` and ``holdout_terms`` (the objective's terms, mean over threats, :data:`TERMS` order),
    ``seconds``; ``compile_s``: the first evaluation, compile included."""

    params: RuleParams
    params0: RuleParams
    free: tuple
    best_step: int
    steps: int
    stopped: str
    history: dict
    objective: Objective
    compile_s: float

    @property
    def loss0(self) -> float:
        return float(self.history["loss"][0])

    @property
    def best_loss(self) -> float:
        return float(self.history["loss"][self.best_step])

    def summary(self) -> str:
        h = self.history
        rows = [f"tuned {len(self.free)} fields over {self.steps} steps (stopped: {self.stopped}); best step "
                f"{self.best_step}; first evaluation (compile included) {self.compile_s:.1f} s"]
        used = [i for i, t in enumerate(TERMS) if float(getattr(self.objective, t)) != 0.0]
        rows.append(f"  {'':9s} {'loss':>10s} " + " ".join(f"{TERMS[i]:>10s}" for i in used))
        for label, k in (("start", 0), ("best", self.best_step)):
            rows.append(f"  {label + ' trn':9s} {h['loss'][k]:10.5f} " + " ".join(f"{h['terms'][k][i]:10.5f}" for i in used))
            if np.isfinite(h["holdout_loss"][k]):
                rows.append(f"  {label + ' h/o':9s} {h['holdout_loss'][k]:10.5f} "
                            + " ".join(f"{h['holdout_terms'][k][i]:10.5f}" for i in used))
        moved = [(n, float(getattr(self.params0, n)), float(getattr(self.params, n))) for n in self.free]
        moved = [m for m in moved if m[1] != m[2]]
        if moved:
            rows.append("  fields moved: " + ", ".join(f"{n} {a:.4g} -> {b:.4g}" for n, a, b in moved))
        return "\n".join(rows)

    def save(self, path) -> None:
        """The best parameters as JSON (:func:`anticipax.io.params.save_params`), with how they were
        found; read them back with :func:`anticipax.load_params`."""
        h = self.history
        weights = {n: float(getattr(self.objective, n)) for n in TERMS}
        finite = lambda x: float(x) if np.isfinite(x) else None
        save_params(path, self.params, objective=weights, free=list(self.free), best_step=self.best_step,
                    steps=self.steps, stopped=self.stopped, loss0=finite(h["loss"][0]), loss=finite(h["loss"][self.best_step]),
                    holdout_loss0=finite(h["holdout_loss"][0]), holdout_loss=finite(h["holdout_loss"][self.best_step]),
                    params0={n: float(getattr(self.params0, n)) for n in PARAM_NAMES})

    def save_log(self, path) -> None:
        """The history as CSV: step, loss, grad_norm, holdout_loss, seconds, then the terms."""
        h = self.history
        cols = ["step", "loss", "grad_norm", "holdout_loss", "seconds", *TERMS, *(f"holdout_{t}" for t in TERMS)]
        lines = [",".join(cols)]
        for k in range(len(h["loss"])):
            vals = [k, h["loss"][k], h["grad_norm"][k], h["holdout_loss"][k], h["seconds"][k], *h["terms"][k],
                    *h["holdout_terms"][k]]
            lines.append(",".join(str(v) if isinstance(v, int) else f"{v:.9g}" for v in vals))
        write_bytes(path, ("\n".join(lines) + "\n").encode())


def _batched_threats(threats, where):
    if not isinstance(threats, Threat):
        raise TypeError(f"tune: {where} must be an anticipax Threat (batched, one per row); got {type(threats).__name__}")
    if np.ndim(threats.radius_m) == 0:
        threats = jax.tree_util.tree_map(lambda x: jnp.asarray(x)[None], threats)
    if np.ndim(threats.radius_m) != 1 or np.shape(threats.position_m)[-1:] != (3,):
        raise ValueError(f"tune: {where} must have one leading batch axis (radius_m of shape (N,)); got "
                         f"{np.shape(threats.radius_m)}")
    return threats


def _batched_examples(examples, n, clip, where):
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


def _tiled(motion, n):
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


def _rows(tree, idx):
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x)[idx], tree)


def tune(character, motion, threats, objective: Objective, params0: RuleParams | None = None, *, examples=None,
         holdout=None, holdout_examples=None, free=DEFAULT_FREE, bounds=None, optimizer=None,
         learning_rate: float = 0.05, steps: int = 100, patience: int = 20, min_delta: float = 1e-4,
         grad_tol: float = 1e-9, batch_size: int | None = None, seed: int = 0, window_s: float | None = None,
         window_margin_s: float = 0.25, startle: bool = True, progress: bool = True, callback=None,
         save: str | None = None) -> TuneResult:
    """Tune ``params0`` (default :class:`~anticipax.RuleParams`) to minimise ``objective`` over
    ``threats`` (a batched :class:`~anticipax.Threat`) for ``character`` playing ``motion``.

    - ``examples``: with a ``match`` objective, one example motion per threat (a batched Motion or
      a list); ``holdout`` (and ``holdout_examples``): threats to judge by, evaluated every step;
      the best parameters are those with the lowest held-out loss, and early stopping watches it.
    - ``free``: the fields to move (``"all"`` for every one; default :data:`DEFAULT_FREE`);
      ``bounds``: ``{field: (lo, hi)}`` over :func:`default_bounds`.
    - ``optimizer``: an optax ``GradientTransformation`` (default Adam, its rate
      ``learning_rate`` decaying to a tenth over ``steps`` by a cosine); steps are relative (a step
      of 0.05 moves a field by 5 % of its starting value).
    - stops after ``steps``, when the monitored loss has not fallen by ``min_delta`` (relative) for
      ``patience`` steps, when the gradient norm falls below ``grad_tol``, or when ``callback(record)``
      (called every step with a dict of the step's numbers) returns True.
    - ``batch_size``: a random subset of the threats per step (seeded by ``seed``) instead of all.
    - ``window_s``: the response window (default: ``params0``'s plus ``window_margin_s``).
    - ``progress``: a progress bar on stderr; ``save``: write the best parameters there (JSON) at
      the end.
    """
    import optax

    if not isinstance(objective, Objective):
        raise TypeError(f"tune: objective must be an anticipax.objectives.Objective; got {type(objective).__name__}")
    if not isinstance(motion, Motion):
        raise TypeError(f"tune: motion must be an anticipax Motion; got {type(motion).__name__}")
    params0 = RuleParams() if params0 is None else params0
    if not isinstance(params0, RuleParams):
        raise TypeError(f"tune: params0 must be a RuleParams; got {type(params0).__name__}")
    if np.ndim(params0.hold_s) != 0:
        raise ValueError("tune: params0 must be one set of parameters, not a batch")
    free = PARAM_NAMES if free == "all" else tuple(free)
    unknown = [n for n in free if n not in PARAM_NAMES]
    if unknown or not free:
        raise ValueError(f"tune: free must name RuleParams fields; unknown {unknown!r}" if unknown
                         else "tune: free names no field")
    for name, v, ok in (("steps", steps, isinstance(steps, int) and steps >= 1),
                        ("patience", patience, isinstance(patience, int) and patience >= 1),
                        ("learning_rate", learning_rate, isinstance(learning_rate, (int, float)) and learning_rate > 0),
                        ("min_delta", min_delta, isinstance(min_delta, (int, float)) and min_delta >= 0),
                        ("batch_size", batch_size, batch_size is None or (isinstance(batch_size, int) and batch_size >= 1))):
        if not ok:
            raise ValueError(f"tune: {name} must be {'a positive integer' if name in ('steps', 'patience', 'batch_size') else 'a positive number'}; got {v!r}")
    if "plant_lookahead_s" in free:
        warnings.warn("tune: the gradient with respect to plant_lookahead_s does not agree with finite differences "
                      "(a known defect); it is tuned anyway", stacklevel=2)
    threats = _batched_threats(threats, "threats")
    n = int(np.shape(threats.radius_m)[0])
    if objective.needs_example and examples is None:
        raise ValueError("tune: a match objective needs examples (one motion per threat)")
    # without examples, the clip stands in (the match term is computed but weighs nothing): one
    # program for every objective
    examples = _batched_examples(_tiled(motion, n) if examples is None else examples, n, motion, "examples")
    if holdout is not None:
        holdout = _batched_threats(holdout, "holdout")
        n_h = int(np.shape(holdout.radius_m)[0])
        if objective.needs_example and holdout_examples is None:
            raise ValueError("tune: a match objective with a held-out set needs holdout_examples")
        holdout_examples = _batched_examples(_tiled(motion, n_h) if holdout_examples is None else holdout_examples,
                                             n_h, motion, "holdout_examples")
    if batch_size is not None and batch_size > n:
        raise ValueError(f"tune: batch_size {batch_size} is more than the {n} threats")

    b = default_bounds(params0, window_margin_s, free)
    for k, v in (bounds or {}).items():
        if k not in PARAM_NAMES:
            raise ValueError(f"tune: bounds name an unknown RuleParams field {k!r}")
        lo, hi = v
        if not lo <= hi:
            raise ValueError(f"tune: bounds {k}: expected lo <= hi; got {v!r}")
        b[k] = (float(lo), float(hi))
    p0 = np.asarray([float(getattr(params0, k)) for k in PARAM_NAMES])
    for k, x in zip(PARAM_NAMES, p0):
        if k in free and not b[k][0] <= x <= b[k][1]:
            raise ValueError(f"tune: params0 {k} = {x:g} is outside its bounds {b[k]}")
    if window_s is None:
        window_s = response_window_s(params0) + window_margin_s
    window_s = float(window_s)

    dtype = jnp.result_type(float)
    scale_np = np.where(p0 != 0, np.abs(p0), 1.0)
    mask = np.asarray([k in free for k in PARAM_NAMES], float)
    lo = np.asarray([b[k][0] for k in PARAM_NAMES])
    hi = np.asarray([b[k][1] for k in PARAM_NAMES])
    base, scale = jnp.asarray(p0, dtype), jnp.asarray(scale_np, dtype)
    clip = as_program_input(motion, dtype)
    threats, holdout, examples, holdout_examples = (as_program_input(x, dtype) for x in
                                                    (threats, holdout, examples, holdout_examples))

    if optimizer is None:
        optimizer = optax.adam(optax.cosine_decay_schedule(learning_rate, steps, alpha=0.1))
    opt_update = jax.jit(optimizer.update)
    rng = np.random.default_rng(seed)

    def evaluate(theta, th, ex):
        value, grad, terms = batch_loss(jnp.asarray(theta, dtype), base, scale, character, clip, th, ex, objective,
                                        window_s, startle)
        return float(value), np.asarray(grad, np.float64) * mask, np.asarray(terms, np.float64)

    def train_batch():
        if batch_size is None:
            return threats, examples
        idx = np.sort(rng.choice(n, batch_size, replace=False))
        return _rows(threats, idx), _rows(examples, idx)

    hist = {k: [] for k in ("loss", "grad_norm", "holdout_loss", "terms", "holdout_terms", "seconds")}
    theta = np.zeros(len(PARAM_NAMES))
    state = optimizer.init(jnp.asarray(theta, dtype))
    t_start = time.perf_counter()
    value, grad, terms = evaluate(theta, *train_batch())
    compile_s = time.perf_counter() - t_start
    bad = [i for i in range(terms.shape[0]) if not np.all(np.isfinite(terms[i]))]
    if bad or not np.isfinite(value) or not np.all(np.isfinite(grad)):
        raise ValueError(f"tune: the objective is not finite at params0 (threats {bad} give non-finite terms; "
                         f"loss {value}, gradient finite: {bool(np.all(np.isfinite(grad)))})")

    def record(value, grad, terms, theta):
        hist["loss"].append(value)
        hist["grad_norm"].append(float(np.linalg.norm(grad)))
        hist["terms"].append(terms.mean(axis=0))
        if holdout is not None:
            hv, _, ht = evaluate(theta, holdout, holdout_examples)
            hist["holdout_loss"].append(hv)
            hist["holdout_terms"].append(ht.mean(axis=0))
        else:
            hist["holdout_loss"].append(math.nan)
            hist["holdout_terms"].append(np.full(len(TERMS), math.nan))
        hist["seconds"].append(time.perf_counter() - t_start)
        return hist["holdout_loss"][-1] if holdout is not None else value

    monitor = record(value, grad, terms, theta)
    best = (monitor, 0, theta.copy())
    since, stopped, k = 0, "steps", 0
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=steps, unit="step", desc="tune", file=sys.stderr, smoothing=0.1)
        bar.set_postfix(loss=f"{value:.4g}", grad=f"{hist['grad_norm'][-1]:.3g}")
    try:
        for k in range(1, steps + 1):
            if hist["grad_norm"][-1] < grad_tol:
                stopped, k = "gradient", k - 1
                break
            with jax.numpy_dtype_promotion("standard"):  # optax mixes its int step count with floats
                updates, state = opt_update(jnp.asarray(grad, dtype), state, jnp.asarray(theta, dtype))
            theta = np.clip(theta + np.asarray(updates, np.float64) * mask, (lo - p0) / scale_np, (hi - p0) / scale_np)
            value, grad, terms = evaluate(theta, *train_batch())
            if not (np.isfinite(value) and np.all(np.isfinite(grad))):
                stopped, k = "not finite", k - 1  # the step is not kept
                break
            monitor = record(value, grad, terms, theta)
            if monitor < best[0] - min_delta * abs(best[0]):
                best, since = (monitor, k, theta.copy()), 0
            else:
                since += 1
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{value:.4g}", grad=f"{hist['grad_norm'][-1]:.3g}", best=f"{best[0]:.4g}")
            if callback is not None and callback({"step": k, "loss": value, "grad_norm": hist["grad_norm"][-1],
                                                  "holdout_loss": hist["holdout_loss"][-1],
                                                  "params": _params(p0 + scale_np * theta)}):
                stopped = "callback"
                break
            if since >= patience:
                stopped = "patience"
                break
    finally:
        if bar is not None:
            bar.close()
    history = {key: np.asarray(v) for key, v in hist.items()}
    best_params = _params(jnp.asarray(p0 + scale_np * best[2], dtype))
    result = TuneResult(best_params, params0, free, best[1], k, stopped, history, objective, compile_s)
    if save is not None:
        result.save(save)
    return result


# ---------------------------------------------------------------------------------------------
# Configuration files: ``anticipax tune --config tune.toml``
# ---------------------------------------------------------------------------------------------

_OBJECTIVE_SETTINGS = ("position_scale_m", "rotation_scale_rad", "shift_tau", "contact_softness_m", "margin_m",
                       "margin_softness_m")


@dataclasses.dataclass(frozen=True)
class TuneConfig:
    """A tuning configuration file (see :func:`read_tune_config`)."""

    path: str
    kind: str
    objective: Objective
    clip: dict
    sampler: object  # a Sampler (protect) or None (match: the threats come with the examples)
    n_train: int
    n_holdout: int
    examples: tuple  # ((bvh path, threat spec, holdout?), ...)
    params0: RuleParams
    free: tuple
    options: dict  # keyword arguments of tune()

    def load(self):
        """``(character, clip, threats, examples, holdout, holdout_examples)``, ready for
        :func:`tune` (examples None for protect; holdout None without held-out threats)."""
        window = self.options.get("window_s") or (response_window_s(self.params0) + 0.25)
        if self.kind == "protect":
            need = self.sampler.appear_s[1] + window + 0.5
            character, clip = load_clip(self.clip, self.path, need)
            if self.sampler.appear_s[1] >= clip.duration_s:
                raise ValueError(f"{self.path} [threat] appear_s: the threats appear up to {self.sampler.appear_s[1]} s, "
                                 f"after the clip ({clip.duration_s:.2f} s)")
            idx = jnp.arange(self.n_train + self.n_holdout)
            threats = jax.jit(jax.vmap(lambda i: draw(self.sampler, character, clip, i)[0]))(idx)
            train = _rows(threats, slice(0, self.n_train))
            hold = _rows(threats, slice(self.n_train, None)) if self.n_holdout else None
            return character, clip, train, None, hold, None
        appear = []
        loaded = []
        for bvh, spec, _ in self.examples:
            _, ex = load_bvh(bvh)
            loaded.append(ex)
            appear.append(float(spec.get("appear_time", 0.3)))
        need = max(appear) + window + 0.5
        character, clip = load_clip(self.clip, self.path, need)
        threats, examples = [], []
        for (bvh, spec, holdout), ex in zip(self.examples, loaded):
            if ex.num_joints != clip.num_joints:
                raise ValueError(f"{bvh}: {ex.num_joints} joints; the clip has {clip.num_joints} (an example is the "
                                 f"clip's skeleton)")
            if abs(ex.frame_time_s - clip.frame_time_s) > 1e-9:
                raise ValueError(f"{bvh}: {ex.fps:.3f} fps; the clip is at {clip.fps:.3f}")
            if ex.num_frames < clip.num_frames:
                raise ValueError(f"{bvh}: {ex.num_frames} frames; the clip has {clip.num_frames} (an example covers "
                                 f"the clip)")
            threats.append(threat_from_spec(spec, f"{bvh} threat", character, clip))
            examples.append(ex.slice(0, clip.num_frames))
        stack = lambda sel: jax.tree_util.tree_map(lambda *x: jnp.stack(x), *sel) if sel else None
        train = [i for i, e in enumerate(self.examples) if not e[2]]
        hold = [i for i, e in enumerate(self.examples) if e[2]]
        return (character, clip, stack([threats[i] for i in train]), [examples[i] for i in train],
                stack([threats[i] for i in hold]), [examples[i] for i in hold] or None)


def read_tune_config(path) -> TuneConfig:
    """Read a tuning configuration (TOML or JSON). Every error names the file, the table and the
    key::

        kind = "protect"              # or "match" (fit examples: [[example]] tables)
        steps = 100                   # and learning_rate, patience, min_delta, batch_size, seed,
                                      # window_s, startle
        free = ["lean_max_deg", "turn_gain"]   # or "all"; default anticipax.tune.DEFAULT_FREE
        params_file = "start.json"    # the start (default RuleParams), then [params] over it
        n_train = 8                   # protect: threats drawn from [threat], then the held-out ones
        n_holdout = 8
        [objective]                   # weights (match, damage, effort, balance) and settings
        effort = 0.5
        [objective.region_weights]
        head = 1.0
        [threat]                      # as in anticipax generate (seed at the top level)
        speed_mps = [5, 15]
        [clip]                        # as in anticipax generate
        name = "walk"
        [[example]]                   # match: a BVH of the clip's skeleton with the threat it met
        bvh = "dodge.bvh"
        threat = { direction = "front", target = "head", speed = 8 }
        holdout = false
    """
    path = os.fspath(path)
    doc = read_config(path)
    top = Table(doc, path, allowed=("seed", "threat"))
    kind = top.string("kind", "protect")
    if kind not in ("protect", "match"):
        raise top.error("kind", '"protect" or "match"', kind)
    o = top.table("objective")
    defaults = {"protect": dict(damage=1.0, effort=0.1, balance=1.0), "match": dict(match=1.0)}[kind]
    kw = {t: o.number(t, defaults.get(t, 0.0), minimum=0.0) for t in TERMS}
    for s in _OBJECTIVE_SETTINGS:
        if o.has(s):
            kw[s] = o.number(s, None, above=0.0)
    if o.has("max_shift_s"):
        kw["max_shift_s"] = o.number("max_shift_s", None, minimum=0.0, maximum=1.0)
    if o.has("region_weights"):
        rw = o.table("region_weights")
        kw["region_weights"] = tuple(rw.number(r, REGION_WEIGHTS[r], minimum=0.0) for r in REGIONS)
        rw.finish()
    o.finish()
    if kind == "match" and kw["match"] == 0.0:
        raise ConfigError(f"{path} [objective] match: a match objective needs a match weight above 0")
    objective = Objective(**kw)
    base = os.path.dirname(os.path.abspath(path))
    rel = lambda p: p if p is None or os.path.isabs(p) else os.path.join(base, p)

    start = {}
    pf = rel(top.string("params_file"))
    if pf is not None:
        try:
            start = params_to_dict(load_params(pf))
        except ValueError as e:
            raise ConfigError(f"{path} params_file: {e}") from None
    if top.has("params"):
        over = top.table("params")
        for k in list(over.doc):
            start[k] = over.doc[k]
            over.used.add(k)
    try:
        params0 = params_from_dict(start, f"{path} [params]")
    except ValueError as e:
        raise ConfigError(str(e)) from None
    free = top.strings("free")
    if free is None:
        free = DEFAULT_FREE
    elif free == ["all"]:
        free = PARAM_NAMES
    for name in free:
        if name not in PARAM_NAMES:
            raise ConfigError(f"{path} free: unknown RuleParams field {name!r}")
    options = dict(steps=top.number("steps", 100, minimum=1, integer=True),
                   learning_rate=top.number("learning_rate", 0.05, above=0.0),
                   patience=top.number("patience", 20, minimum=1, integer=True),
                   min_delta=top.number("min_delta", 1e-4, minimum=0.0),
                   seed=doc.get("seed", 0) if isinstance(doc.get("seed", 0), int) else 0,
                   startle=top.boolean("startle", True))
    if top.has("batch_size"):
        options["batch_size"] = top.number("batch_size", None, minimum=1, integer=True)
    if top.has("window_s"):
        options["window_s"] = top.number("window_s", None, above=0.0)
    clip = read_clip_table(top, path)
    examples = []
    for t in top.tables("example"):
        bvh = rel(t.string("bvh"))
        if bvh is None:
            raise ConfigError(f"{t.where}: bvh: expected the path of a BVH file")
        if not os.path.exists(bvh):
            raise ConfigError(f"{t.where} bvh: no such file {bvh}")
        spec = t.doc.get("threat")
        t.used.add("threat")
        if not isinstance(spec, dict):
            raise t.error("threat", "a table (the threat the example responds to)", spec)
        examples.append((bvh, dict(spec), t.boolean("holdout", False)))
        t.finish()
    if kind == "protect":
        if examples:
            raise ConfigError(f"{path} [[example]]: examples are for kind = \"match\"")
        sampler = Sampler.from_dict({k: doc[k] for k in ("seed", "threat") if k in doc}, path)
        n_train = top.number("n_train", 8, minimum=1, integer=True)
        n_holdout = top.number("n_holdout", 8, minimum=0, integer=True)
    else:
        for k in ("threat", "n_train", "n_holdout"):
            if k in doc:
                raise ConfigError(f"{path} {k}: a match objective takes its threats from the [[example]] tables")
        if not any(not e[2] for e in examples):
            raise ConfigError(f"{path}: a match objective needs at least one [[example]] (not holdout)")
        sampler, n_train, n_holdout = None, sum(not e[2] for e in examples), sum(e[2] for e in examples)
    top.finish()
    if "batch_size" in options and options["batch_size"] > n_train:
        raise ConfigError(f"{path} batch_size: {options['batch_size']} is more than the {n_train} training threats")
    return TuneConfig(path, kind, objective, clip, sampler, n_train, n_holdout, tuple(examples), params0, tuple(free),
                      options)
