"""Datasets of responses: generated in batch, written in shards, resumable, loadable with numpy.

:func:`generate` draws ``n`` threats from a :class:`~anticipax.sampler.Sampler` and writes each
one's response. The work runs in one compiled program of ``lanes`` responses per device (the
sampler's draw and :func:`~anticipax.respond.respond` under ``vmap``), compiled for every local
device, its calls dealt to the devices in turn and run on them at once, a chunk of calls at a
time, so memory does not grow with ``n``. Sample ``i`` always sits in lane ``i % lanes`` of a call of the
same program: its bytes are the same with 1 or 2 devices, any chunk size, any split into shards
or machines, and after a resume. (XLA's CPU code for a batched program depends on the batch's
shape, and the response's thresholds can turn last-bit differences into different responses: the
lanes are part of a dataset's identity, the chunks are not.)

A dataset is a folder::

    dataset.json          what it is: format, n, shard size, lanes, sampler, versions, arrays
    context.npz           the character and the clip (an anticipax archive)
    shard-00000.npz       samples 0 .. shard_size-1, one array per field (numpy.load reads it)
    shard-00000.sha256    its checksum, as sha256sum writes it (written after the shard: a shard
                          with its checksum is finished)
    ...
    manifest.jsonl        written when every shard is there: one line per shard (file,
                          checksum, samples), then one per sample (threat, drawn values, sampled
                          parameters, metrics, solver outcomes)

Every file is written to a temporary name and renamed. A run that stops, however it stops, is
resumed by running it again: finished shards are checked against their checksums and kept,
unfinished ones are redone, and the result is byte-identical to an uninterrupted run. Corrupt
shards stop the run with their names (``repair=True`` sets them aside as ``*.corrupt`` and
redoes them); files that are not the dataset's are reported and left alone.

Per sample, a shard holds (``W`` frames of the response window from ``window_start``):
``index``; ``threat/*`` (:class:`~anticipax.threat.Threat`); ``drawn/*`` (what the sampler drew);
``params/*`` (every :class:`~anticipax.rules.RuleParams` field); ``timeline/*``;
``features/*`` (a few of the threat's features); ``metrics/*``
(:class:`~anticipax.metrics.Metrics`); ``root_positions (W, 3)`` and ``rotations (W, J, 4)``
(the response's motion in the window), ``root_shift_m (3,)``, ``com_m (W, 3)``, ``margin_m
(W,)``, ``planted (W,)``, and ``solver/*`` per frame (converged, steps, COM error).
:meth:`Dataset.motion` rebuilds a sample's whole motion from these and the clip.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import hashlib
import json
import os
import re
import sys
import time

import numpy as np

from .character import strip_metadata
from .data import load_default
from .io.archive import encode_tree, load_tree, npz_bytes, sha256_file, write_bytes
from .io.bvh import load_bvh
from .io.config import ConfigError, Table, read_config
from .motion import Motion, cycle
from .respond import RESPONSE_SOLVER, respond_window, pad_clip, window_frames
from .sampler import Sampler, draw
from .version import __version__

__all__ = ["generate", "load_dataset", "Dataset", "DatasetError", "GenerateConfig", "read_generate_config",
           "Report", "FORMAT", "DEFAULT_LANES"]

FORMAT = "anticipax-dataset/1"
#: Responses per device per call (the vector width of the program; part of a dataset's identity).
DEFAULT_LANES = 64
HEADER, CONTEXT, MANIFEST = "dataset.json", "context.npz", "manifest.jsonl"
_SHARD = re.compile(r"^shard-(\d{5,})\.(npz|sha256)$")
_TMP = re.compile(r"^\.(shard-(\d{5,})\.(?:npz|sha256)|dataset\.json|context\.npz|manifest\.jsonl)\.tmp[0-9a-f-]+$")
#: A temporary file this old belongs to a run that stopped (a live write takes milliseconds).
_STALE_S = 600.0
_FEATURES = ("will_hit", "region", "azimuth_rad", "elevation_rad", "time_to_contact_s", "closest_distance_m")


class DatasetError(ValueError):
    """A dataset folder that cannot be used as asked: names the folder or file and what is wrong."""


def shard_name(k: int) -> str:
    return f"shard-{k:05d}.npz"


# ---------------------------------------------------------------------------------------------
# The program: one sample's record, vmapped over lanes, over devices
# ---------------------------------------------------------------------------------------------

def _fields(prefix, obj, names=None) -> dict:
    names = names or [f.name for f in dataclasses.fields(obj)]
    return {f"{prefix}/{n}": getattr(obj, n) for n in names}


def _record(character, clip, n_frames, sampler: Sampler, startle: bool, W: int, index) -> dict:
    """Everything a shard keeps of sample ``index`` (traced); ``clip`` padded past its
    ``n_frames`` frames (:func:`~anticipax.respond.pad_clip`), ``W`` the response window's frames."""
    import jax.numpy as jnp

    threat, params, drawn = draw(sampler, character, clip, index)
    r = respond_window(character, clip, n_frames, threat, params, startle=startle, W=W, solver=RESPONSE_SOLVER,
                      max_steps=12)
    out = {"index": jnp.asarray(index, jnp.int32), "window_start": r.window_start,
           "root_positions": r.motion.root_positions, "rotations": r.motion.rotations,
           "root_shift_m": r.root_shift_m, "com_m": r.com_m, "margin_m": r.margin_m, "planted": r.planted}
    for prefix, obj, names in (("threat", threat, None), ("drawn", drawn, None), ("params", params, None),
                               ("timeline", r.timeline, None), ("metrics", r.metrics, None),
                               ("features", r.anticipation.features, _FEATURES),
                               ("solver", r.outcomes, ("converged", "steps", "com_error_m"))):
        out.update(_fields(prefix, obj, names))
    return out


def _program_data(character, clip):
    """The generation program's arguments: the character (metadata stripped) and the clip padded
    to its length bucket, with its real length, in the default float type."""
    import jax.numpy as jnp

    dtype = jnp.result_type(float)
    data = (strip_metadata(character), pad_clip(clip), np.asarray(clip.num_frames, np.int32))
    cast = lambda x: np.asarray(x, dtype) if np.issubdtype(np.asarray(x).dtype, np.floating) else np.asarray(x)
    import jax

    return jax.tree_util.tree_map(cast, data)


class _Program:
    """The generation program for ``lanes`` sample indices, traced and compiled once per device
    (:meth:`lowered`, whose ``out_info`` gives the arrays' shapes; :meth:`compiled`, in parallel
    for the devices not compiled yet). The character and the clip (padded to its length bucket)
    are arguments (:meth:`bind`), so every clip of a rig and bucket runs the same program. Every
    device runs the same single-device program on its own calls: a program partitioned over
    several devices compiles to different last bits."""

    def __init__(self, static, specs, sampler, startle, W, lanes):
        import equinox as eqx
        import jax

        self.lanes, self._specs = lanes, specs

        def run(arrays, index):
            ch, cl, n = eqx.combine(arrays, static)
            return jax.vmap(lambda i: _record(ch, cl, n, sampler, startle, W, i))(index)

        self._fn = jax.jit(run)
        self._lowered: dict = {}
        self._compiled: dict = {}

    def lowered(self, device):
        import jax
        import jax.numpy as jnp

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
        character and clip of :func:`_program_data`, put on each device once)."""
        import jax

        out = []
        for d, exe in zip(devices, self.compiled(devices)):
            placed = jax.device_put(arrays, d)
            out.append((lambda e, a: (lambda index: e(a, index)))(exe, placed))
        return out


_PROGRAMS: dict = {}


def _program(character, clip, sampler, startle, window_s, lanes):
    """``(program, arrays)``: the program for this rig (its topology, the clip's length bucket and
    frame rate), sampler and settings, built once per process, and the arrays it runs on."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    data = _program_data(character, clip)
    arrays, static = eqx.partition(data, eqx.is_array)
    W = window_frames(clip, None, window_s)  # of the clip itself, not its padding
    shapes = tuple((x.shape, str(x.dtype)) for x in jax.tree_util.tree_leaves(arrays))
    key = (jax.tree_util.tree_structure(data), shapes, sampler, startle, W, lanes, str(jnp.result_type(float)))
    if key not in _PROGRAMS:
        _PROGRAMS[key] = _Program(static, arrays, sampler, startle, W, lanes)
    return _PROGRAMS[key], arrays


# ---------------------------------------------------------------------------------------------
# Layout and header
# ---------------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class _Plan:
    n: int
    shard_size: int
    lanes: int

    @property
    def num_shards(self) -> int:
        return -(-self.n // self.shard_size)

    def samples(self, k: int) -> range:
        return range(k * self.shard_size, min(self.n, (k + 1) * self.shard_size))


def _context_bytes(character, clip) -> bytes:
    return npz_bytes(encode_tree(character, kind="dataset-context", extras={"clip": clip}))


def _decode_context(context: bytes):
    """``(character, clip)`` read back from the context archive's bytes. Every run builds its
    program from these, not from the objects it was given: the same bytes trace to the same
    program (and the same compilation-cache key) in this process, a CLI run and a Ray worker."""
    import io

    return load_tree(io.BytesIO(context), "dataset-context"), load_tree(io.BytesIO(context), "dataset-context", "clip")


def _versions() -> dict:
    import jax
    import jaxlib

    return {"anticipax": __version__, "jax": jax.__version__, "jaxlib": jaxlib.__version__, "numpy": np.__version__}


def _header(plan: _Plan, sampler, startle, window_s, W, dtype, context_sha, character, clip, arrays) -> dict:
    return {"format": FORMAT, "n": plan.n, "shard_size": plan.shard_size, "lanes": plan.lanes,
            "num_shards": plan.num_shards, "dtype": dtype, "startle": startle, "window_s": window_s,
            "window_frames": W, "sampler": sampler.to_dict(), "context_sha256": context_sha,
            "character": {"joints": character.num_joints, "mass_kg": float(np.sum(character.body.masses_kg)),
                          "stature_m": float(character.body.stature_m)},
            "clip": {"frames": clip.num_frames, "fps": float(clip.fps)},
            "versions": _versions(), "arrays": arrays}


def _dump(doc) -> bytes:
    return (json.dumps(doc, indent=1, sort_keys=True) + "\n").encode()


def _first_difference(a, b, path=""):
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if k not in a or k not in b:
                return f"{path}{k}"
            d = _first_difference(a[k], b[k], f"{path}{k}.")
            if d:
                return d
        return None
    return None if a == b else path.rstrip(".")


# ---------------------------------------------------------------------------------------------
# Generation
# ---------------------------------------------------------------------------------------------

@dataclasses.dataclass
class Report:
    """What a :func:`generate` call did. ``written``/``kept``: shards computed now / found
    finished; ``samples``: responses computed now; ``seconds``: the whole call; ``compile_s``:
    building the program; ``write_s``: time the computation waited for writing (and the
    manifest); ``writing_s``: time spent writing shards (in the background, beside the
    computation) and the manifest; ``complete``: every shard is there and the manifest is
    written; ``notes``: foreign files, leftovers removed, shards redone or set aside."""

    path: str
    written: list
    kept: list
    samples: int
    seconds: float
    compile_s: float
    write_s: float
    writing_s: float
    complete: bool
    notes: list

    @property
    def responses_per_s(self) -> float:
        run = self.seconds - self.compile_s
        return self.samples / run if run > 0 else float("nan")

    def summary(self) -> str:
        lines = [f"{self.path}: {len(self.written)} shards written, {len(self.kept)} kept; "
                 f"{self.samples} responses in {self.seconds:.1f} s (compile {self.compile_s:.1f} s, "
                 f"then {self.responses_per_s:,.0f} responses/s; writing {self.writing_s:.2f} s, "
                 f"{self.write_s:.2f} s of it waited for)"]
        lines += [f"  note: {n}" for n in self.notes]
        lines.append("  complete: manifest.jsonl written" if self.complete else
                     "  not complete yet: the manifest is written when every shard is there")
        return "\n".join(lines)


def _parse_shards(shards, num_shards) -> range:
    if shards is None:
        return range(num_shards)
    if isinstance(shards, str):
        m = re.fullmatch(r"\s*(\d*)\s*:\s*(\d*)\s*", shards)
        if not m:
            raise ValueError(f"shards must be 'i:j' (shards i to j-1, either end may be left out); got {shards!r}")
        i = int(m.group(1)) if m.group(1) else 0
        j = int(m.group(2)) if m.group(2) else num_shards
    else:
        i, j = shards
    if not (0 <= i < j <= num_shards):
        raise ValueError(f"shards {i}:{j} is outside the dataset's {num_shards} shards (0:{num_shards})")
    return range(i, j)


def _cast(tree, dtype):
    import jax
    import jax.numpy as jnp

    def f(x):
        if isinstance(x, (np.ndarray, jax.Array)) and jnp.issubdtype(x.dtype, jnp.floating):
            return jnp.asarray(x, dtype)
        return x

    return jax.tree_util.tree_map(f, tree)


def generate(character, motion, sampler: Sampler, n: int, out_dir, *, shard_size: int = 1024,
             chunk_size: int | None = None, lanes: int = DEFAULT_LANES, startle: bool = True,
             window_s: float | None = None, devices=None, shards=None, backend: str = "local",
             ray_address: str | None = None, repair: bool = False, progress: bool = True,
             fsync: bool = False) -> Report:
    """Generate (or resume) the dataset of ``n`` responses of
    ``character`` playing ``motion`` to threats drawn from ``sampler``, in ``out_dir`` (see the
    module docstring for the folder and the guarantees).

    ``shard_size``: samples per file (a multiple of ``lanes``). ``lanes``: responses per device per
    call. ``chunk_size``: samples computed between transfers to the host (a multiple of ``lanes``;
    default 4 calls per device); peak memory is a few shards' worth, whatever ``n``.
    ``devices``: the devices to deal the calls to (default all local ones).
    ``shards``: ``"i:j"`` or ``(i, j)`` to do only shards ``i`` to ``j - 1`` (for a scheduler's
    array job; the run that finds every shard there writes the manifest). ``backend``:
    ``"local"``, or ``"ray"`` (one task per shard on the cluster at ``ray_address``, or a local
    one; the same bytes). ``startle`` and ``window_s`` go to :func:`~anticipax.respond.respond`
    (``window_s`` defaults to :meth:`Sampler.window_s`, what the sampled threats need). ``fsync``: flush every
    file to the disk before renaming it (survives power loss, not only a killed process).
    Returns a :class:`Report`; prints progress (tqdm) and the summary with ``progress``.
    """
    import jax
    import jax.numpy as jnp

    t_start = time.perf_counter()
    if not isinstance(sampler, Sampler):
        raise TypeError(f"generate: sampler must be an anticipax Sampler; got {type(sampler).__name__}")
    for name, v in (("n", n), ("shard_size", shard_size), ("lanes", lanes)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise ValueError(f"generate: {name} must be a positive integer; got {v!r}")
    n, shard_size, lanes = int(n), int(shard_size), int(lanes)
    if n >= 2 ** 31:
        raise ValueError(f"generate: n must be below 2**31; got {n}")
    if shard_size % lanes:
        raise ValueError(f"generate: shard_size ({shard_size}) must be a multiple of lanes ({lanes})")
    if backend not in ("local", "ray"):
        raise ValueError(f"generate: backend must be 'local' or 'ray'; got {backend!r}")
    devices = list(jax.local_devices() if devices is None else devices)
    if not devices:
        raise ValueError("generate: devices is empty")
    chunk_size = 4 * lanes * len(devices) if chunk_size is None else chunk_size
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, (int, np.integer)) or chunk_size < lanes or chunk_size % lanes:
        raise ValueError(f"generate: chunk_size must be a positive multiple of lanes ({lanes}); got {chunk_size!r}")
    plan = _Plan(n, shard_size, lanes)
    todo_range = _parse_shards(shards, plan.num_shards)
    if sampler.appear_s[1] >= motion.duration_s:
        raise ValueError(f"generate: the sampler's latest appearance ({sampler.appear_s[1]} s) is not inside the "
                         f"clip ({motion.duration_s:.2f} s)")
    dtype = jnp.result_type(float)
    clip = _cast(motion, dtype)
    window_s = float(sampler.window_s() if window_s is None else window_s)
    W = window_frames(clip, None, window_s)

    out_dir = os.fspath(out_dir)
    os.makedirs(out_dir, exist_ok=True)
    context = _context_bytes(character, clip)
    context_sha = hashlib.sha256(context).hexdigest()
    t0 = time.perf_counter()
    program, program_args = _program(*_decode_context(context), sampler, startle, window_s, lanes)
    out_info = program.lowered(devices[0]).out_info
    compile_s = time.perf_counter() - t0  # tracing counts as compiling
    arrays = {k: {"shape": list(v.shape[1:]), "dtype": str(v.dtype)} for k, v in sorted(out_info.items())}
    header = _header(plan, sampler, startle, window_s, W, str(np.dtype(dtype)), context_sha, character, clip, arrays)
    notes, finished = _prepare(out_dir, header, context, plan, repair, todo_range)
    kept = [k for k in todo_range if k in finished]
    todo = [k for k in todo_range if k not in kept]
    if kept and progress:
        print(f"{out_dir}: {len(kept)} finished shards checked and kept", file=sys.stderr)

    write_s = writing_s = 0.0
    written: list = []
    total = sum(len(plan.samples(k)) for k in todo)
    bar = None
    try:
        if todo and backend == "ray":
            bar = _progress_bar(total, progress)
            c_s, write_s = _run_ray(out_dir, todo, plan, context, sampler, startle, window_s, chunk_size,
                                    ray_address, bool(jax.config.jax_enable_x64), bar, fsync, written)
            compile_s, writing_s = compile_s + c_s, write_s
        elif todo:
            t0 = time.perf_counter()
            compiled = program.bind(program_args, devices)
            compile_s += time.perf_counter() - t0
            bar = _progress_bar(total, progress)
            with concurrent.futures.ThreadPoolExecutor(1) as pool:  # writes shard k while k + 1 is computed
                pending = None
                for k in todo + [None]:
                    data = None if k is None else _compute_shard(compiled, devices, plan, k, chunk_size, bar)
                    t0 = time.perf_counter()
                    if pending is not None:
                        writing_s += pending[1].result()
                        written.append(pending[0])
                    write_s += time.perf_counter() - t0
                    pending = None if k is None else (k, pool.submit(_write_shard, out_dir, k, data, fsync))
    finally:
        if bar is not None:
            bar.close()
    complete = all(_finished(out_dir, k, verify=False) for k in range(plan.num_shards))
    if complete:
        t0 = time.perf_counter()
        _write_manifest(out_dir, plan, fsync)
        writing_s += time.perf_counter() - t0
        write_s += time.perf_counter() - t0
    report = Report(out_dir, written, kept, total, time.perf_counter() - t_start, compile_s, write_s, writing_s,
                    complete, notes)
    if progress:
        print(report.summary(), file=sys.stderr)
    return report


def _progress_bar(total, progress):
    if not progress or total == 0:
        return None
    from tqdm import tqdm

    return tqdm(total=total, unit="resp", desc="responses", smoothing=0.1, file=sys.stderr)


def _compute_shard(compiled, devices, plan, k, chunk_size, bar) -> dict:
    """Shard ``k``'s arrays: its samples in calls of ``lanes`` (the last one filled up with the
    samples after the shard, whose results are dropped), the calls dealt to the devices in turn,
    ``chunk_size // lanes`` of them in flight before their results come back to the host."""
    import jax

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


def _write_shard(out_dir, k, data, fsync) -> float:
    """Write shard ``k`` and then its checksum (both atomically): the checksum marks it finished.
    Returns the seconds it took."""
    t0 = time.perf_counter()
    blob = npz_bytes(data)
    write_bytes(os.path.join(out_dir, shard_name(k)), blob, fsync=fsync)
    _write_checksum(out_dir, k, hashlib.sha256(blob).hexdigest(), fsync)
    return time.perf_counter() - t0


def _write_checksum(out_dir, k, digest, fsync) -> None:
    write_bytes(os.path.join(out_dir, f"shard-{k:05d}.sha256"), f"{digest}  {shard_name(k)}\n".encode(), fsync=fsync)


def _recorded_checksum(out_dir, k) -> str | None:
    path = os.path.join(out_dir, f"shard-{k:05d}.sha256")
    try:
        with open(path) as f:
            text = f.read()
    except FileNotFoundError:
        return None
    m = re.fullmatch(r"([0-9a-f]{64})  (\S+)\n", text)
    if not m or m.group(2) != shard_name(k):
        raise DatasetError(f"{path}: not a checksum line for {shard_name(k)} (expected '<sha256>  {shard_name(k)}')")
    return m.group(1)


def _finished(out_dir, k, verify=True) -> bool:
    """Shard ``k`` is there with its checksum (and, with ``verify``, matches it)."""
    digest = _recorded_checksum(out_dir, k)
    path = os.path.join(out_dir, shard_name(k))
    if digest is None or not os.path.exists(path):
        return False
    if verify and sha256_file(path) != digest:
        raise DatasetError(f"{path}: its checksum does not match {shard_name(k)[:-4]}.sha256 (corrupt)")
    return True


def _prepare(out_dir, header, context, plan, repair, todo_range) -> tuple[list, set]:
    """Check the folder against this run: the same dataset (or none yet), corrupt shards stopped
    (or set aside with ``repair``), leftovers of a stopped run removed, foreign files reported.
    Returns the notes and the shards found finished. Temporary files of this run's shards are a
    stopped run's; others may be a concurrent run's (``--shards`` jobs share a folder) and are
    removed only when stale."""
    notes = []
    hpath = os.path.join(out_dir, HEADER)
    if os.path.exists(hpath):
        try:
            with open(hpath) as f:
                old = json.load(f)
        except (OSError, json.JSONDecodeError) as e:
            raise DatasetError(f"{hpath}: not a dataset header ({e}); move the folder's files away or choose "
                               f"another folder") from None
        if old != json.loads(_dump(header)):
            key = _first_difference(old, json.loads(_dump(header))) or "?"
            raise DatasetError(f"{out_dir} holds a different dataset ({HEADER} differs at {key!r}: "
                               f"{_lookup(old, key)!r} there, {_lookup(header, key)!r} here); choose another "
                               f"folder or the same settings")
    else:
        listed = [f for f in os.listdir(out_dir) if not f.startswith(".")]
        ours = [f for f in listed if _SHARD.match(f) or f in (CONTEXT, MANIFEST)]
        if ours:
            raise DatasetError(f"{out_dir} holds dataset files ({ours[0]} ...) but no {HEADER}: not resuming "
                               f"into an unknown dataset; choose another folder")
        write_bytes(hpath, _dump(header))
    cpath = os.path.join(out_dir, CONTEXT)
    if not os.path.exists(cpath) or sha256_file(cpath) != header["context_sha256"]:
        if os.path.exists(cpath):
            notes.append(f"{CONTEXT} did not match its checksum in {HEADER}: rewritten")
        write_bytes(cpath, context)
    corrupt, foreign, leftovers, live, finished = [], [], [], [], set()
    for name in sorted(os.listdir(out_dir)):
        m = _SHARD.match(name)
        if name in (HEADER, CONTEXT, MANIFEST):
            continue
        t = _TMP.match(name)
        if t:
            mine = t.group(2) is not None and int(t.group(2)) in todo_range
            age = time.time() - os.path.getmtime(os.path.join(out_dir, name))
            (leftovers if mine or age > _STALE_S else live).append(name)
            continue
        if not m or int(m.group(1)) >= plan.num_shards:
            foreign.append(name)
            continue
        k = int(m.group(1))
        if m.group(2) == "npz":
            try:
                if _finished(out_dir, k):
                    finished.add(k)
            except DatasetError:
                corrupt.append(k)
    for name in leftovers:  # a stopped run's temporary files: never a finished file
        try:
            os.remove(os.path.join(out_dir, name))
        except FileNotFoundError:
            pass
    if leftovers:
        notes.append(f"removed {len(leftovers)} temporary files of a stopped run")
    if live:
        notes.append(f"left {len(live)} recent temporary files alone (another run may be writing them): {live[0]} ...")
    for name in foreign:
        notes.append(f"{name} is not part of this dataset: left alone")
    if corrupt and not repair:
        names = ", ".join(shard_name(k) for k in corrupt)
        raise DatasetError(f"{out_dir}: corrupt shards (checksum mismatch): {names}; nothing was overwritten. "
                           f"Run again with repair (--repair) to set them aside as *.corrupt and redo them")
    for k in corrupt:
        path = os.path.join(out_dir, shard_name(k))
        os.replace(path, path + ".corrupt")
        os.remove(os.path.join(out_dir, f"shard-{k:05d}.sha256"))
        notes.append(f"{shard_name(k)} was corrupt: set aside as {shard_name(k)}.corrupt and redone")
    return notes, finished


def _lookup(doc, key):
    for part in key.split("."):
        if not isinstance(doc, dict) or part not in doc:
            return None
        doc = doc[part]
    return doc


def _column(v) -> list:
    """A numpy array as plain JSON values (floats exactly as their doubles print)."""
    v = np.asarray(v)
    return (v if v.dtype == bool or np.issubdtype(v.dtype, np.integer) else v.astype(np.float64)).tolist()


def _manifest_rows(data, k, ranged) -> list[str]:
    """One JSON line per sample of a shard's arrays ``data`` (converted column by column)."""
    cols = {}
    for name in data:
        group, _, field = name.partition("/")
        if field and group in ("threat", "drawn", "metrics", "timeline"):
            cols.setdefault(group, {})[field] = _column(data[name])
    cols["params"] = {p: _column(data[f"params/{p}"]) for p in ranged}
    steps, converged = np.asarray(data["solver/steps"]), np.asarray(data["solver/converged"])
    err = np.where(steps > 0, np.asarray(data["solver/com_error_m"]), 0.0)  # the frames the search ran on
    solver = {"converged_frames": _column(converged.sum(-1)), "max_steps": _column(steps.max(-1)),
              "max_com_error_m": _column(err.max(-1))}
    frames = converged.shape[-1]
    rows = []
    for i, index in enumerate(_column(data["index"])):
        row = {"index": index, "shard": k}
        for g, fields in cols.items():
            row[g] = {f: c[i] for f, c in fields.items()}
        row["solver"] = {"frames": frames, **{f: c[i] for f, c in solver.items()}}
        rows.append(json.dumps(row, sort_keys=True))
    return rows


def _write_manifest(out_dir, plan, fsync) -> None:
    with open(os.path.join(out_dir, HEADER)) as f:
        header = json.load(f)
    ranged = sorted(header["sampler"]["params"])
    lines = []
    for k in range(plan.num_shards):
        lines.append(json.dumps({"shard": k, "file": shard_name(k), "sha256": _recorded_checksum(out_dir, k),
                                 "samples": [plan.samples(k).start, plan.samples(k).stop]}, sort_keys=True))
    for k in range(plan.num_shards):
        with np.load(os.path.join(out_dir, shard_name(k)), allow_pickle=False) as z:
            keep = [n for n in z.files if n.split("/")[0] in ("index", "threat", "drawn", "metrics", "timeline",
                                                               "params", "solver")]
            lines += _manifest_rows({n: z[n] for n in keep}, k, ranged)
    write_bytes(os.path.join(out_dir, MANIFEST), ("\n".join(lines) + "\n").encode(), fsync=fsync)


# ---------------------------------------------------------------------------------------------
# Ray: one task per shard; the driver writes
# ---------------------------------------------------------------------------------------------

def _ray_task(context: bytes, spec, k, x64, cache_dir):
    """On a Ray worker: shard ``k`` as npz bytes, its checksum and the compile time. The
    character and clip come as the context archive's bytes, read once the worker has the
    driver's precision (arrays sent as arrays would arrive in the worker's default one)."""
    import jax

    jax.config.update("jax_enable_x64", x64)
    if cache_dir:
        jax.config.update("jax_compilation_cache_dir", cache_dir)
    character, clip = _decode_context(context)
    sampler, startle, window_s, plan, chunk_size = spec
    devices = jax.local_devices()
    t0 = time.perf_counter()
    program, arrays = _program(character, clip, sampler, startle, window_s, plan.lanes)
    compiled = program.bind(arrays, devices)
    compile_s = time.perf_counter() - t0
    blob = npz_bytes(_compute_shard(compiled, devices, plan, k, chunk_size, None))
    return k, blob, hashlib.sha256(blob).hexdigest(), compile_s


def _run_ray(out_dir, todo, plan, context, sampler, startle, window_s, chunk_size, address, x64, bar, fsync,
             written):
    try:
        import ray
    except ImportError:
        raise ImportError("backend 'ray' needs Ray: pip install 'anticipax[ray]'") from None
    import jax

    if not ray.is_initialized():
        ray.init(address=address, include_dashboard=False, log_to_driver=False)
    context = ray.put(context)  # the archive's bytes, encoded once by generate
    spec = (sampler, startle, window_s, plan, chunk_size)
    # the workers compile with the driver's XLA flags (they are part of the program's identity
    # and of the compilation cache's keys)
    task = ray.remote(num_cpus=1, runtime_env={"env_vars": {"XLA_FLAGS": os.environ.get("XLA_FLAGS", "")}})(_ray_task)
    cache = jax.config.jax_compilation_cache_dir
    pending = [task.remote(context, spec, k, x64, cache) for k in todo]
    compile_s = write_s = 0.0
    while pending:
        done, pending = ray.wait(pending, num_returns=1)
        k, blob, digest, c_s = ray.get(done[0])
        if hashlib.sha256(blob).hexdigest() != digest:
            raise DatasetError(f"shard {k} arrived from its Ray task damaged (checksum mismatch)")
        compile_s = max(compile_s, c_s)
        t0 = time.perf_counter()
        write_bytes(os.path.join(out_dir, shard_name(k)), blob, fsync=fsync)
        _write_checksum(out_dir, k, digest, fsync)
        write_s += time.perf_counter() - t0  # the driver waits for its own writes
        written.append(k)
        if bar is not None:
            bar.update(len(plan.samples(k)))
    return compile_s, write_s


# ---------------------------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------------------------

class Dataset:
    """A finished dataset (see :func:`load_dataset`): ``header`` (dict), ``indices`` (the samples
    selected), ``rows`` (their manifest lines as dicts), ``columns`` (name to numpy array over the
    selected samples: ``threat/radius_m``, ``drawn/azimuth_deg``, ``metrics/min_margin_m``,
    ``timeline/active``, ``params/<sampled>``, ``solver/max_steps`` ...), and the per-sample
    arrays of the shards through :meth:`arrays`, :meth:`sample` and :meth:`motion`."""

    def __init__(self, path, header, rows, shards):
        self.path, self.header, self.rows, self._shards = path, header, rows, shards
        self.indices = np.asarray([r["index"] for r in rows], np.int64)
        self.columns = _columns(rows)
        self._context = None

    def __len__(self) -> int:
        return len(self.rows)

    def __repr__(self) -> str:
        return f"Dataset({self.path!r}: {len(self)} of {self.header['n']} samples, {self.header['num_shards']} shards)"

    @property
    def character(self):
        return self._load_context()[0]

    @property
    def clip(self):
        """The clip the responses were made on (in the dataset's dtype)."""
        return self._load_context()[1]

    def _load_context(self):
        if self._context is None:
            with open(os.path.join(self.path, CONTEXT), "rb") as f:
                self._context = _decode_context(f.read())
        return self._context

    def arrays(self, name: str) -> np.ndarray:
        """The shards' array ``name`` for the selected samples, stacked (read shard by shard)."""
        spec = self.header["arrays"].get(name)
        if spec is None:
            raise KeyError(f"{self.path}: no array {name!r}; the shards hold {', '.join(self.header['arrays'])}")
        out = np.empty((len(self),) + tuple(spec["shape"]), spec["dtype"])
        shard_of = np.asarray([r["shard"] for r in self.rows], np.int64)
        for k in np.unique(shard_of):
            sel = np.flatnonzero(shard_of == k)
            start = self._shards[int(k)]["samples"][0]
            with np.load(os.path.join(self.path, shard_name(int(k))), allow_pickle=False) as z:
                out[sel] = z[name][self.indices[sel] - start]
        return out

    def sample(self, i: int) -> dict:
        """Every array of sample ``i`` (its index in the dataset, selected or not)."""
        i = int(i)
        if not 0 <= i < self.header["n"]:
            raise IndexError(f"{self.path}: sample {i} is outside 0..{self.header['n'] - 1}")
        k = i // self.header["shard_size"]
        with np.load(os.path.join(self.path, shard_name(k)), allow_pickle=False) as z:
            j = i - k * self.header["shard_size"]
            return {name: z[name][j] for name in z.files}

    def motion(self, i: int):
        """Sample ``i``'s whole motion: the clip before the window, the response in it, and the
        clip moved by the response's ground shift after it (as :func:`respond` returns it)."""
        s = self.sample(i)
        clip = self.clip
        root = np.asarray(clip.root_positions).copy()
        rot = np.asarray(clip.rotations).copy()
        a, W = int(s["window_start"]), s["rotations"].shape[0]
        root[a + W:] += s["root_shift_m"]
        root[a:a + W], rot[a:a + W] = s["root_positions"], s["rotations"]
        return Motion(root, rot, clip.frame_time_s, clip.translations, None)


def _columns(rows) -> dict:
    cols: dict = {}
    if not rows:
        return cols
    for g, v in rows[0].items():
        if isinstance(v, dict):
            for f, x in v.items():
                if not isinstance(x, list):
                    cols[f"{g}/{f}"] = np.asarray([r[g][f] for r in rows])
        elif g != "shard":
            cols[g] = np.asarray([r[g] for r in rows])
    return cols


def _matches(rows, where) -> list:
    if where is None:
        return rows
    if callable(where):
        cols = _columns(rows)
        keep = np.asarray(where(cols), bool)
        if keep.shape != (len(rows),):
            raise ValueError(f"load_dataset: where(columns) must give one bool per sample ({len(rows)}); "
                             f"got shape {keep.shape}")
        return [r for r, k in zip(rows, keep) if k]
    if not isinstance(where, dict):
        raise TypeError("load_dataset: where is a dict of column to value or (lo, hi), or a function of the columns")
    cols = _columns(rows)
    keep = np.ones(len(rows), bool)
    for name, cond in where.items():
        if name not in cols:
            raise KeyError(f"load_dataset: no column {name!r}; columns: {', '.join(sorted(cols))}")
        c = cols[name]
        if isinstance(cond, (tuple, list)) and len(cond) == 2:
            lo, hi = cond
            keep &= (c >= lo if lo is not None else True) & (c <= hi if hi is not None else True)
        else:
            keep &= c == cond
    return [r for r, k in zip(rows, keep) if k]


def load_dataset(path, where=None, *, verify: bool = False) -> Dataset:
    """Read a finished dataset (its header and manifest; shards are read when asked for).

    ``where`` selects samples: a dict of column to a value (``{"timeline/active": True}``) or an
    inclusive range ``(lo, hi)`` (None for open: ``{"metrics/min_margin_m": (0.0, None)}``), or a
    function of the columns (dict of numpy arrays) returning one bool per sample. ``verify``
    checks every shard against its checksum first."""
    path = os.fspath(path)
    hpath = os.path.join(path, HEADER)
    if not os.path.isdir(path):
        raise DatasetError(f"{path}: no such folder")
    try:
        with open(hpath) as f:
            header = json.load(f)
    except FileNotFoundError:
        raise DatasetError(f"{path}: not a dataset (no {HEADER})") from None
    except json.JSONDecodeError as e:
        raise DatasetError(f"{hpath}: not valid JSON ({e})") from None
    if header.get("format") != FORMAT:
        raise DatasetError(f"{hpath}: format {header.get('format')!r}, expected {FORMAT!r}")
    mpath = os.path.join(path, MANIFEST)
    if not os.path.exists(mpath):
        done = sum(os.path.exists(os.path.join(path, f"shard-{k:05d}.sha256")) for k in range(header["num_shards"]))
        raise DatasetError(f"{path}: not finished ({done} of {header['num_shards']} shards, no {MANIFEST}); run the "
                           f"same generate command again to finish it")
    shards, rows = {}, []
    with open(mpath) as f:
        for lineno, line in enumerate(f, 1):
            try:
                doc = json.loads(line)
            except json.JSONDecodeError as e:
                raise DatasetError(f"{mpath}: line {lineno} is not JSON ({e.msg})") from None
            if "file" in doc:
                shards[doc["shard"]] = doc
            else:
                rows.append(doc)
    if len(rows) != header["n"] or len(shards) != header["num_shards"]:
        raise DatasetError(f"{mpath}: {len(rows)} samples and {len(shards)} shards listed; the header says "
                           f"{header['n']} and {header['num_shards']}")
    if verify:
        for k, doc in sorted(shards.items()):
            if sha256_file(os.path.join(path, doc["file"])) != doc["sha256"]:
                raise DatasetError(f"{os.path.join(path, doc['file'])}: checksum mismatch (corrupt)")
    return Dataset(path, header, _matches(rows, where), shards)


# ---------------------------------------------------------------------------------------------
# Configuration files
# ---------------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class GenerateConfig:
    """A generation configuration file: the sampler, the clip (``[clip]``: ``name`` of an
    embedded humanoid3d clip or ``bvh`` path relative to the file, with ``rig``, ``body_mass_kg``,
    ``duration_s``) and the run (``n``, ``shard_size``, ``chunk_size``, ``lanes``, ``startle``,
    ``window_s``)."""

    path: str
    sampler: Sampler
    clip: dict
    n: int | None
    shard_size: int
    chunk_size: int | None
    lanes: int
    startle: bool
    window_s: float | None

    def load_clip(self):
        """``(character, clip)``: the embedded clip repeated to cover the latest appearance and
        the window (or to ``duration_s``), or the BVH file."""
        return load_clip(self.clip, self.path, self.sampler.appear_s[1] + (self.window_s or self.sampler.window_s()) + 0.5)


def read_clip_table(top: Table, path: str) -> dict:
    """A configuration's ``[clip]`` table (``name`` of an embedded clip or ``bvh``, with ``rig``,
    ``body_mass_kg``, ``duration_s``; paths relative to the file), checked; see :func:`load_clip`."""
    c = top.table("clip")
    name, bvh = c.string("name"), c.string("bvh")
    if name and bvh:
        raise ConfigError(f"{c.where}: give name (an embedded clip) or bvh (a file), not both")
    base = os.path.dirname(os.path.abspath(path))
    rel = lambda p: p if p is None or os.path.isabs(p) else os.path.join(base, p)
    clip = {"name": name or "walk", "bvh": rel(bvh), "rig": rel(c.string("rig")),
            "body_mass_kg": c.number("body_mass_kg", 70.0, above=0.0),
            "duration_s": c.number("duration_s", None, above=0.0) if c.has("duration_s") else None}
    if clip["bvh"] and not os.path.exists(clip["bvh"]):
        raise ConfigError(f"{c.where} bvh: no such file {clip['bvh']}")
    c.finish()
    return clip


def load_clip(clip: dict, path: str, need_s: float):
    """``(character, motion)`` of a ``[clip]`` table (:func:`read_clip_table`): the BVH file, or the
    embedded clip repeated to ``need_s`` seconds (or to ``duration_s``)."""
    c = clip
    if c.get("bvh"):
        rig = None
        if c.get("rig"):
            try:
                with open(c["rig"]) as f:
                    rig = json.load(f)
            except (OSError, json.JSONDecodeError) as e:
                raise ConfigError(f"{path} [clip] rig: cannot read {c['rig']}: {e}") from None
        character, motion = load_bvh(c["bvh"], rig=rig, body_mass_kg=c["body_mass_kg"])
    else:
        try:
            character, motion = load_default(c["name"])
        except ValueError as e:
            raise ConfigError(f"{path} [clip] name: {e}") from None
        c_need = c.get("duration_s") or need_s
        if motion.duration_s < c_need:
            motion = cycle(motion, c_need)
    if c.get("duration_s") and c.get("bvh"):
        motion = cycle(motion, c["duration_s"])
    return character, motion


def read_generate_config(path) -> GenerateConfig:
    """Read a generation configuration (TOML or JSON; see :class:`GenerateConfig` and
    :mod:`anticipax.sampler`). Every error names the file, the table and the key."""
    path = os.fspath(path)
    doc = read_config(path)
    sampler = Sampler.from_dict(doc, path)
    top = Table(doc, path, allowed=("seed", "threat", "params"))
    n = top.number("n", None, minimum=1, integer=True) if top.has("n") else None
    shard_size = top.number("shard_size", 1024, minimum=1, integer=True)
    lanes = top.number("lanes", DEFAULT_LANES, minimum=1, integer=True)
    chunk = top.number("chunk_size", None, minimum=1, integer=True) if top.has("chunk_size") else None
    startle = top.boolean("startle", True)
    window_s = top.number("window_s", None, above=0.0) if top.has("window_s") else None
    clip = read_clip_table(top, path)
    top.finish()
    if shard_size % lanes:
        raise ConfigError(f"{path} shard_size: expected a multiple of lanes ({lanes}); got {shard_size}")
    return GenerateConfig(path, sampler, clip, n, shard_size, chunk, lanes, startle, window_s)
