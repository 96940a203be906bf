"""The generation program: one sample's record (the sampler's draw and the response), ``vmap``
over lanes, compiled once per device, with the character and the clip as arguments."""

from __future__ import annotations

import concurrent.futures
import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..character import strip_metadata
from ..dynamics.model import make_model
from ..dynamics.physics import SimParams
from ..dynamics.transition import BLEND_S, LEAD_S, SEARCH_S, WINDOW_S, simulate_core
from ..respond import RESPONSE_SOLVER, assemble, pad_clip, respond_window, window_frames
from ..sampler import Sampler, draw


#: Responses per device per call (the vector width of the program; part of a dataset's identity).
DEFAULT_LANES = 64


_FEATURES = ("will_hit", "region", "azimuth_rad", "elevation_rad", "time_to_contact_s", "closest_distance_m")


def _fields(prefix, obj, names=None) -> dict:
    names = names or [f.name for f in dataclasses.fields(obj)]
    return {f"{prefix}/{n}": getattr(obj, n) for n in names}


#: What a simulated dataset keeps of :class:`~anticipax.dynamics.SimulatedResponse`, besides the
#: simulated frames: ``sim/<name>``.
SIM_FIELDS = ("start_frame", "search_frame", "reentry_frame", "tracked_clip", "tracked_frame", "library_clip",
              "clip_frame", "hit_time_s", "impulse_ns", "ball_end_mps", "match_error", "penetration_m",
              "foot_skate_cm", "steps", "fell")


def sim_frames(frame_time_s: float) -> int:
    """Frames a simulated dataset keeps of each simulated motion, from its ``sim/start_frame``:
    the simulation's whole span at :func:`~anticipax.simulate`'s default timings."""
    return int(math.ceil((LEAD_S + WINDOW_S + BLEND_S) / frame_time_s)) + 2


def _simulated(character, clip, r, model, library) -> dict:
    """A record's ``sim/`` arrays: the response (its window put into the padded clip) simulated."""
    s = simulate_core(character, clip, assemble(clip, r), SimParams(), model, library, lead_s=LEAD_S,
                      search_s=SEARCH_S, window_s=WINDOW_S, blend_s=BLEND_S)
    S = min(sim_frames(clip.frame_time_s), clip.num_frames)
    i0 = jnp.clip(s.start_frame, 0, clip.num_frames - S)
    take = lambda x: jax.lax.dynamic_slice_in_dim(x, i0, S, axis=0)
    out = {f"sim/{n}": getattr(s, n) for n in SIM_FIELDS}
    out.update({"sim/hit": jnp.isfinite(s.hit_time_s), "sim/frames_from": i0,
                "sim/root_positions": take(s.motion.root_positions), "sim/rotations": take(s.motion.rotations),
                "sim/simulated": take(s.simulated)})
    return out


def record(character, clip, n_frames, sampler: Sampler, startle: bool, W: int, index, sim=None) -> dict:
    """Everything a shard keeps of sample ``index`` (traced); ``clip`` padded past its
    ``n_frames`` frames (:func:`~anticipax.respond.pad_clip`), ``W`` the response window's frames;
    ``sim``: ``(model, library)`` to simulate the impact with (:func:`_simulated`), or None."""
    threat, params, drawn = draw(sampler, character, clip, index)
    r = respond_window(character, clip, n_frames, threat, params, startle=startle, W=W, solver=RESPONSE_SOLVER,
                      max_steps=12)
    out = {"index": jnp.asarray(index, jnp.int32), "window_start": r.window_start,
           "root_positions": r.motion.root_positions, "rotations": r.motion.rotations,
           "root_shift_m": r.root_shift_m, "resume_delay_s": r.resume_delay_s, "com_m": r.com_m, "margin_m": r.margin_m, "planted": r.planted}
    if r.motion.translations is not None:  # a clip whose position channels below the root move (hips carrying the travel)
        out["translations"] = r.motion.translations
    for prefix, obj, names in (("threat", threat, None), ("drawn", drawn, None), ("params", params, None),
                               ("timeline", r.timeline, None), ("metrics", r.metrics, None),
                               ("features", r.anticipation.features, _FEATURES),
                               ("solver", r.outcomes, ("converged", "steps", "com_error_m"))):
        out.update(_fields(prefix, obj, names))
    if sim is not None:
        out.update(_simulated(character, clip, r, *sim))
    return out


def program_data(character, clip, library=None):
    """The generation program's arguments: the character (metadata stripped) and the clip padded
    to its length bucket, with its real length, and for a simulated dataset the articulated-body
    model and the library (``(model, library)``, else None), in the default float type."""
    dtype = jnp.result_type(float)
    stripped = strip_metadata(character)
    sim = None if library is None else (make_model(stripped), library)
    data = (stripped, pad_clip(clip), np.asarray(clip.num_frames, np.int32), sim)
    cast = lambda x: np.asarray(x, dtype) if np.issubdtype(np.asarray(x).dtype, np.floating) else np.asarray(x)
    return jax.tree_util.tree_map(cast, data)


class Program:
    """The generation program for ``lanes`` sample indices, traced and compiled once per device
    (:meth:`lowered`, whose ``out_info`` gives the arrays' shapes; :meth:`compiled`, in parallel
    for the devices not compiled yet). The character and the clip (padded to its length bucket)
    are arguments (:meth:`bind`), so every clip of a rig and bucket runs the same program. Every
    device runs the same single-device program on its own calls: a program partitioned over
    several devices compiles to different last bits."""

    def __init__(self, static, specs, sampler, startle, W, lanes):
        self.lanes, self._specs = lanes, specs

        def run(arrays, index):
            ch, cl, n, sim = eqx.combine(arrays, static)
            return jax.vmap(lambda i: record(ch, cl, n, sampler, startle, W, i, sim))(index)

        self._fn = jax.jit(run)
        self._lowered: dict = {}
        self._compiled: dict = {}

    def lowered(self, device):
        if device not in self._lowered:
            sharding = jax.sharding.SingleDeviceSharding(device)
            specs = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding),
                                           self._specs)
            index = jax.ShapeDtypeStruct((self.lanes,), jnp.int32, sharding=sharding)
            self._lowered[device] = self._fn.lower(specs, index)
        return self._lowered[device]

    def compiled(self, devices) -> list:
        """One executable per device, in the order of ``devices``: ``exe(arrays, index)``."""
        missing = [d for d in devices if d not in self._compiled]
        if missing:
            lowered = [self.lowered(d) for d in missing]
            with concurrent.futures.ThreadPoolExecutor(len(missing)) as pool:
                for d, exe in zip(missing, pool.map(lambda lo: lo.compile(), lowered)):
                    self._compiled[d] = exe
        return [self._compiled[d] for d in devices]

    def bind(self, arrays, devices) -> list:
        """Per device, a call ``index -> outputs`` of the compiled program on ``arrays`` (the
        character and clip of :func:`program_data`, put on each device once)."""
        out = []
        for d, exe in zip(devices, self.compiled(devices)):
            placed = jax.device_put(arrays, d)
            out.append((lambda e, a: (lambda index: e(a, index)))(exe, placed))
        return out


_PROGRAMS: dict = {}


def build_program(character, clip, library, sampler, startle, window_s, lanes):
    """``(program, arrays)``: the program for this rig (its topology, the clip's length bucket and
    frame rate), sampler and settings (``library``: simulate the impacts, returning to its clips;
    None: do not), built once per process, and the arrays it runs on."""
    data = program_data(character, clip, library)
    arrays, static = eqx.partition(data, eqx.is_array)
    W = window_frames(clip, None, window_s)  # of the clip itself, not its padding
    shapes = tuple((x.shape, str(x.dtype)) for x in jax.tree_util.tree_leaves(arrays))
    key = (jax.tree_util.tree_structure(data), shapes, sampler, startle, W, lanes, str(jnp.result_type(float)))
    if key not in _PROGRAMS:
        _PROGRAMS[key] = Program(static, arrays, sampler, startle, W, lanes)
    return _PROGRAMS[key], arrays


def cast_floats(tree, dtype):
    def f(x):
        if isinstance(x, (np.ndarray, jax.Array)) and jnp.issubdtype(x.dtype, jnp.floating):
            return jnp.asarray(x, dtype)
        return x

    return jax.tree_util.tree_map(f, tree)


def compute_shard(compiled, devices, plan, k, chunk_size, bar) -> dict:
    """Shard ``k``'s arrays: its samples in calls of ``lanes`` (the last one filled up with the
    samples after the shard, whose results are dropped), the calls dealt to the devices in turn,
    ``chunk_size // lanes`` of them in flight before their results come back to the host."""
    rng, L = plan.samples(k), plan.lanes
    calls = -(-len(rng) // L)
    parts: list = []
    for c0 in range(0, calls, chunk_size // L):
        outs = []
        for c in range(c0, min(calls, c0 + chunk_size // L)):
            d = c % len(devices)
            idx = np.arange(rng.start + c * L, rng.start + (c + 1) * L, dtype=np.int32)
            outs.append(compiled[d](jax.device_put(idx, devices[d])))  # dispatched, not waited for
        for o in outs:
            parts.append({name: np.asarray(v) for name, v in o.items()})
            if bar is not None:
                bar.update(min(L, rng.stop - int(parts[-1]["index"][0])))
    return {name: np.concatenate([p[name] for p in parts])[:len(rng)] for name in parts[0]}
