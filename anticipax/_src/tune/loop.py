"""The tuning loop: :func:`tune` checks its inputs, builds the program's arguments, and steps an
optax optimiser on the gradient until a stopping rule; :class:`TuneResult` is what it found."""

from __future__ import annotations

import dataclasses
import math
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm import tqdm

from ..io.archive import write_bytes
from ..io.params import save_params
from ..motion import Motion
from ..objectives import TERMS, Objective
from ..params import RuleParams
from ..timeline import response_window_s
from .program import (DEFAULT_FREE, PARAM_NAMES, as_program_input, batch_loss, batched_examples, batched_threats,
                      default_bounds, params_from_vector, take_samples, tiled)
from ..rig import needs_roles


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


def _checked_settings(objective, motion, params0, free, steps, patience, learning_rate, min_delta, batch_size):
    """:func:`tune`'s settings checked, each error naming its argument: ``(params0, free)``, the
    defaults filled in."""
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
    return params0, free


def _resolved_bounds(params0, free, bounds, window_margin_s):
    """``(bounds, p0)``: every field's ``(lo, hi)`` (:func:`default_bounds` overridden by
    ``bounds``, checked) and ``params0`` as a vector in field order, inside its bounds."""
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
    return b, p0


@needs_roles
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

    Arguments:
        character: the character.
        motion: the clip it plays.
        threats: a batched :class:`~anticipax.Threat` to tune over.
        objective: the :class:`~anticipax.Objective`.
        params0: the parameters to start from.
        examples: with a match objective, one example motion per threat.
        holdout: threats to judge by (early stopping and the best step watch them).
        holdout_examples: their examples.
        free: the fields to move, or ``"all"``.
        bounds: ``{field: (lo, hi)}`` over :func:`default_bounds`.
        optimizer: an optax optimiser (default Adam with a cosine decay).
        learning_rate: Adam's rate (relative steps).
        steps: the most steps.
        patience: steps without improvement before stopping.
        min_delta: the relative improvement that counts.
        grad_tol: stop below this gradient norm.
        batch_size: a random subset of the threats per step, or None for all.
        seed: the subsets' seed.
        window_s: the response window, seconds.
        window_margin_s: added to params0's window when ``window_s`` is None.
        startle: include the startle.
        progress: show a progress bar.
        callback: called every step with a dict; True stops.
        save: write the best parameters here (JSON).

    Returns:
        A :class:`TuneResult`: the best parameters, the history, why it stopped.
    """
    params0, free = _checked_settings(objective, motion, params0, free, steps, patience, learning_rate, min_delta,
                                      batch_size)
    threats = batched_threats(threats, "threats")
    n = int(np.shape(threats.radius_m)[0])
    if objective.needs_example and examples is None:
        raise ValueError("tune: a match objective needs examples (one motion per threat)")
    # without examples, the clip stands in (the match term is computed but weighs nothing): one
    # program for every objective
    examples = batched_examples(tiled(motion, n) if examples is None else examples, n, motion, "examples")
    if holdout is not None:
        holdout = batched_threats(holdout, "holdout")
        n_h = int(np.shape(holdout.radius_m)[0])
        if objective.needs_example and holdout_examples is None:
            raise ValueError("tune: a match objective with a held-out set needs holdout_examples")
        holdout_examples = batched_examples(tiled(motion, n_h) if holdout_examples is None else holdout_examples,
                                             n_h, motion, "holdout_examples")
    if batch_size is not None and batch_size > n:
        raise ValueError(f"tune: batch_size {batch_size} is more than the {n} threats")

    b, p0 = _resolved_bounds(params0, free, bounds, window_margin_s)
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
        return take_samples(threats, idx), take_samples(examples, idx)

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
                                                  "params": params_from_vector(p0 + scale_np * theta)}):
                stopped = "callback"
                break
            if since >= patience:
                stopped = "patience"
                break
    finally:
        if bar is not None:
            bar.close()
    history = {key: np.asarray(v) for key, v in hist.items()}
    best_params = params_from_vector(jnp.asarray(p0 + scale_np * best[2], dtype))
    result = TuneResult(best_params, params0, free, best[1], k, stopped, history, objective, compile_s)
    if save is not None:
        result.save(save)
    return result
