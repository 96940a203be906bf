"""Tuning configuration files: ``anticipax tune --config tune.toml``."""

from __future__ import annotations

import dataclasses
import os

import jax
import jax.numpy as jnp

from ..body import REGIONS
from .bvh import load_bvh
from .clips import load_clip, read_clip_table
from .config import ConfigError, Table, read_config
from .params import load_params, params_from_dict, params_to_dict
from ..objectives import REGION_WEIGHTS, TERMS, Objective
from ..params import RuleParams
from ..sampler import Sampler, draw
from ..threat import threat_from_spec
from ..timeline import response_window_s
from ..tune.program import DEFAULT_FREE, PARAM_NAMES, take_samples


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
            train = take_samples(threats, slice(0, self.n_train))
            hold = take_samples(threats, slice(self.n_train, None)) if self.n_holdout else None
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

    Arguments:
        path: the ``.toml`` or ``.json`` file.

    Returns:
        A :class:`TuneConfig` (its :meth:`TuneConfig.load` gives the character, clip and threats).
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
