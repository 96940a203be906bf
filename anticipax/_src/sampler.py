"""Distributions of threats (and of rule parameters) for datasets, and the per-sample draw.

A :class:`Sampler` describes where threats come from and what they are: direction over the
sphere or a region of it (azimuth and elevation in the body frame when the threat appears,
uniform over the sphere's area), the height band they are aimed at, their size, mass, speed,
flight time and appearance time, and the share thrown on a ballistic arc; and any rule parameter
as a number or a range. Every value is uniform over its range.

Sample ``i`` is drawn from its own key, ``fold_in(key(seed), i)``, inside the generation program
(:func:`draw`): it is the same sample however a run is split into shards, chunks, devices or
machines. The uniforms are used in a fixed order (:data:`DRAW_ORDER`, then the ranged parameters in
:class:`~anticipax.rules.RuleParams` order), so a config that adds a ranged parameter changes only
what that parameter gets.

In a configuration file (see :func:`anticipax.dataset.read_generate_config`) the sampler is the
top-level ``seed`` and the ``[threat]`` and ``[params]`` tables::

    seed = 0
    [threat]
    direction = "sphere"          # or leave it out and give azimuth_deg / elevation_deg
    azimuth_deg = [-180, 180]     # 0 from the front, +90 from the right
    elevation_deg = [-20, 45]     # above the horizontal
    height = [0.3, 0.95]          # aimed at, fraction of stature (or height_m = [lo, hi])
    radius_m = [0.03, 0.3]
    mass_kg = [0.05, 4.0]
    speed_mps = [3, 20]
    flight_s = [0.35, 0.8]        # from appearance to arrival
    appear_s = [0.3, 0.6]         # on the clip's clock
    thrown = 0.25                 # share on a ballistic arc
    [params]                      # RuleParams fields: a number, or [lo, hi] drawn per sample
    lean_gain = [0.5, 1.2]
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from .io.config import ConfigError, Table
from .params import FRACTIONS, RuleParams
from .threat import Threat, aim
from .timeline import response_window_s

__all__ = ["Sampler", "Drawn", "draw", "DRAW_ORDER", "PARAM_NAMES"]

#: The uniforms of one sample, in the order they are drawn.
DRAW_ORDER = ("azimuth", "elevation", "height", "radius", "mass", "speed", "flight", "appear", "thrown")
#: Rule parameters a sampler can set (all of :class:`~anticipax.rules.RuleParams`).
PARAM_NAMES = tuple(f.name for f in dataclasses.fields(RuleParams))


@dataclasses.dataclass(frozen=True)
class Sampler:
    """A distribution of threats and rule parameters (see the module docstring). Ranges are
    ``(lo, hi)`` tuples; ``height`` is a fraction of the character's stature unless ``height_m``
    is given; ``params`` holds ``(name, lo, hi)`` for every parameter the sampler sets (the rest
    keep their defaults). Hashable: a sampler is a static argument of the generation program."""

    seed: int = 0
    azimuth_deg: tuple[float, float] = (-180.0, 180.0)
    elevation_deg: tuple[float, float] = (-20.0, 45.0)
    height: tuple[float, float] = (0.3, 0.95)
    height_m: tuple[float, float] | None = None
    radius_m: tuple[float, float] = (0.03, 0.3)
    mass_kg: tuple[float, float] = (0.05, 4.0)
    speed_mps: tuple[float, float] = (3.0, 20.0)
    flight_s: tuple[float, float] = (0.35, 0.8)
    appear_s: tuple[float, float] = (0.3, 0.6)
    thrown: float = 0.25
    params: tuple[tuple[str, float, float], ...] = ()

    def __post_init__(self):
        # the same checks as a config file's, so a sampler built in Python is as safe
        Sampler.from_dict(self.to_dict(), "Sampler")

    @classmethod
    def from_dict(cls, doc: dict, where: str = "config") -> "Sampler":
        """A sampler from a configuration's top level (``seed``, ``[threat]``, ``[params]``);
        other top-level keys are left for the caller. Errors name ``where`` and the key."""
        top = Table(doc, where)
        seed = top.number("seed", 0, minimum=0, maximum=2 ** 32 - 1, integer=True)
        t = top.table("threat")
        direction = t.string("direction")
        if direction not in (None, "sphere"):
            raise t.error("direction", '"sphere" (or leave it out and give azimuth_deg and elevation_deg)', direction)
        if direction == "sphere" and (t.has("azimuth_deg") or t.has("elevation_deg")):
            raise ConfigError(f'{t.where}: direction = "sphere" is the whole sphere: give it or azimuth_deg and '
                              f"elevation_deg, not both")
        whole = direction == "sphere"
        az = t.range("azimuth_deg", [-180.0, 180.0] if whole else list(cls.azimuth_deg), minimum=-360, maximum=360)
        el = t.range("elevation_deg", [-90.0, 90.0] if whole else list(cls.elevation_deg), minimum=-90, maximum=90)
        if t.has("height") and t.has("height_m"):
            raise ConfigError(f"{t.where}: give height (fraction of stature) or height_m (metres), not both")
        height_m = t.range("height_m", None, minimum=0.0) if t.has("height_m") else None
        height = t.range("height", list(cls.height), minimum=0.0, maximum=2.0)
        kw = dict(
            radius_m=t.range("radius_m", list(cls.radius_m), above=0.0),
            mass_kg=t.range("mass_kg", list(cls.mass_kg), above=0.0),
            speed_mps=t.range("speed_mps", list(cls.speed_mps), above=0.0),
            flight_s=t.range("flight_s", list(cls.flight_s), above=0.0),
            appear_s=t.range("appear_s", list(cls.appear_s), minimum=0.0),
            thrown=t.number("thrown", cls.thrown, minimum=0.0, maximum=1.0),
        )
        t.finish()
        p = top.table("params")
        defaults = RuleParams()
        params = []
        for name in PARAM_NAMES:
            if p.has(name):
                lo, hi = p.range(name, None, minimum=0.0, maximum=1.0 if name in FRACTIONS else None)
                if (lo, hi) != (float(getattr(defaults, name)),) * 2:
                    params.append((name, lo, hi))
        p.finish()
        obj = object.__new__(cls)  # fields set without re-running the checks above
        for k, v in dict(seed=seed, azimuth_deg=az, elevation_deg=el, height=height, height_m=height_m,
                         params=tuple(params), **kw).items():
            object.__setattr__(obj, k, v)
        return obj

    def to_dict(self) -> dict:
        """The sampler as a configuration's top level (``from_dict(to_dict())`` is the same)."""
        threat = {k: list(getattr(self, k)) for k in ("azimuth_deg", "elevation_deg", "radius_m", "mass_kg",
                                                       "speed_mps", "flight_s", "appear_s")}
        if self.height_m is not None:
            threat["height_m"] = list(self.height_m)
        else:
            threat["height"] = list(self.height)
        threat["thrown"] = self.thrown
        return {"seed": self.seed, "threat": threat, "params": {n: [lo, hi] for n, lo, hi in self.params}}

    def longest_params(self) -> RuleParams:
        """The rule parameters with every range at its top: the longest response window."""
        return dataclasses.replace(RuleParams(), **{n: hi for n, _, hi in self.params})

    def window_s(self) -> float:
        """The response window these threats need, in seconds: a threat arrives at most
        ``flight_s[1]`` after it appears (contact comes before that, where the body meets it), so
        the response is over ``hold_s + return_s`` later; 0.1 s more for a path that grazes the
        body after its aim point. At most the longest any threat needs
        (:func:`~anticipax.response_window_s`); a later contact would shorten the return
        (``timeline.compressed``)."""
        p = self.longest_params()
        need = self.flight_s[1] + 0.1 + float(p.hold_s) + float(p.return_s)
        return round(min(float(response_window_s(p)), need), 6)


@jax.tree_util.register_dataclass
@dataclasses.dataclass
class Drawn:
    """What was drawn for one sample, as the sampler describes it: ``azimuth_deg``,
    ``elevation_deg``, ``height_m``, ``speed_mps``, ``flight_s``, ``thrown`` (bool)."""

    azimuth_deg: jax.Array
    elevation_deg: jax.Array
    height_m: jax.Array
    speed_mps: jax.Array
    flight_s: jax.Array
    thrown: jax.Array


def draw(sampler: Sampler, character, clip, index) -> tuple[Threat, RuleParams, Drawn]:
    """Sample ``index`` (an integer, traced or not) of ``sampler``: its threat aimed at
    ``character`` playing ``clip`` (which stops travelling when the threat appears, as
    :func:`~anticipax.respond.respond` has it), its rule parameters, and what was drawn. Pure JAX:
    vmap it over indices."""
    dtype = jnp.result_type(float)
    key = jax.random.fold_in(jax.random.key(sampler.seed), jnp.asarray(index, jnp.uint32))
    u = jax.random.uniform(key, (len(DRAW_ORDER) + len(sampler.params),), dtype)
    pick = lambda k, r: jnp.asarray(r[0], dtype) + u[k] * jnp.asarray(r[1] - r[0], dtype)
    az = pick(0, sampler.azimuth_deg)
    lo, hi = (jnp.sin(jnp.deg2rad(jnp.asarray(x, dtype))) for x in sampler.elevation_deg)
    el = jnp.rad2deg(jnp.arcsin(jnp.clip(lo + u[1] * (hi - lo), -1.0, 1.0)))  # uniform over the sphere's area
    height = (pick(2, sampler.height_m) if sampler.height_m is not None
              else pick(2, sampler.height) * jnp.asarray(character.body.stature_m, dtype))
    radius, mass, speed, flight, appear = (pick(k, getattr(sampler, name)) for k, name in
                                           zip(range(3, 8), ("radius_m", "mass_kg", "speed_mps", "flight_s",
                                                             "appear_s")))
    thrown = u[8] < sampler.thrown
    params = dataclasses.replace(RuleParams(), **{n: pick(len(DRAW_ORDER) + k, (lo_, hi_))
                                                  for k, (n, lo_, hi_) in enumerate(sampler.params)})
    threat = aim(character, clip, az, el, height, speed, flight, appear, thrown, radius, mass,
                 halt_over_s=params.plant_lookahead_s)
    return threat, params, Drawn(az, el, height, speed, flight, thrown)
