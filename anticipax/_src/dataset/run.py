"""Generating a dataset on this machine's devices (or through the Ray back end): checks, the
folder prepared, shards computed and written beside the computation, the manifest."""

from __future__ import annotations

import concurrent.futures
import dataclasses
import hashlib
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from ..respond import window_frames
from ..sampler import Sampler
from .layout import (Plan, context_bytes, decode_context, header_doc, is_finished, parse_shards, prepare,
                     read_header, write_manifest, write_shard)
from ..dynamics.library import MotionLibrary
from .program import DEFAULT_LANES, build_program, cast_floats, compute_shard, sim_frames
from .ray_backend import run_ray
from ..rig import needs_roles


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


@needs_roles
def generate(character, motion, sampler: Sampler, n: int, out_dir, *, shard_size: int = 1024,
             chunk_size: int | None = None, lanes: int = DEFAULT_LANES, startle: bool = True,
             window_s: float | None = None, devices=None, shards=None, backend: str = "local",
             ray_address: str | None = None, repair: bool = False, progress: bool = True,
             fsync: bool = False, simulate: bool = False, library: MotionLibrary | None = None) -> Report:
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
    ``simulate``: take each impact physically (:func:`~anticipax.simulate` at its default timings
    and :class:`~anticipax.dynamics.SimParams`), returning to a clip of ``library`` (a
    :class:`~anticipax.MotionLibrary` of the character; default the clip alone); the shards gain
    the ``sim/`` arrays (the simulated frames from ``sim/frames_from``, the clips and frames
    returned to, the impulse, penetration, foot skate, steps and falls) and the manifest a
    ``simulation`` entry per sample.
    Returns a :class:`Report`; prints progress (tqdm) and the summary with ``progress``.

    Arguments:
        character: the character.
        motion: the clip it plays.
        sampler: the :class:`~anticipax.Sampler` the threats (and parameters) are drawn from.
        n: the number of responses.
        out_dir: the dataset's folder (created; an unfinished one is resumed).
        shard_size: samples per shard file.
        chunk_size: samples computed between transfers to the host.
        lanes: responses per device per call.
        startle: include the startle.
        window_s: the response window, seconds.
        devices: the devices to run on.
        shards: ``"i:j"`` or ``(i, j)``: only those shards.
        backend: ``"local"`` or ``"ray"``.
        ray_address: the Ray cluster to join.
        repair: set corrupt shards aside and redo them.
        progress: show a progress bar and the summary.
        fsync: flush every file to the disk before renaming it.
        simulate: simulate each impact.
        library: with ``simulate``, the clips to return to (default the clip alone).

    Returns:
        A :class:`Report` of what the call did.
    """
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
    plan = Plan(n, shard_size, lanes)
    todo_range = parse_shards(shards, plan.num_shards)
    if sampler.appear_s[1] >= motion.duration_s:
        raise ValueError(f"generate: the sampler's latest appearance ({sampler.appear_s[1]} s) is not inside the "
                         f"clip ({motion.duration_s:.2f} s)")
    if library is not None and not simulate:
        raise ValueError("generate: a library (the clips to return to after the impact) needs simulate=True")
    if library is not None and not isinstance(library, MotionLibrary):
        raise TypeError(f"generate: library must be an anticipax MotionLibrary; got {type(library).__name__}")
    if library is not None and library.num_joints != character.skeleton.num_joints:
        raise ValueError(f"generate: the library's clips have {library.num_joints} joints; the character has "
                         f"{character.skeleton.num_joints}")
    dtype = jnp.result_type(float)
    clip = cast_floats(motion, dtype)
    if simulate:
        library = cast_floats(MotionLibrary.from_clips(character, {"clip": clip}) if library is None else library, dtype)
    window_s = float(sampler.window_s() if window_s is None else window_s)
    W = window_frames(clip, None, window_s)

    out_dir = os.fspath(out_dir)
    os.makedirs(out_dir, exist_ok=True)
    read_header(out_dir)  # a folder holding something else is refused before the program is traced
    context = context_bytes(character, clip, library)
    context_sha = hashlib.sha256(context).hexdigest()
    t0 = time.perf_counter()
    program, program_args = build_program(*decode_context(context), sampler, startle, window_s, lanes)
    out_info = program.lowered(devices[0]).out_info
    compile_s = time.perf_counter() - t0  # tracing counts as compiling
    arrays = {k: {"shape": list(v.shape[1:]), "dtype": str(v.dtype)} for k, v in sorted(out_info.items())}
    sim = None if library is None else {"library": list(library.names), "frames": sim_frames(clip.frame_time_s)}
    header = header_doc(plan, sampler, startle, window_s, W, str(np.dtype(dtype)), context_sha, character, clip, arrays,
                        sim)
    notes, finished = prepare(out_dir, header, context, plan, repair, todo_range, fsync)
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
            bar = progress_bar(total, progress)
            c_s, write_s = run_ray(out_dir, todo, plan, context, sampler, startle, window_s, chunk_size,
                                    ray_address, bool(jax.config.jax_enable_x64), bar, fsync, written)
            compile_s, writing_s = compile_s + c_s, write_s
        elif todo:
            t0 = time.perf_counter()
            compiled = program.bind(program_args, devices)
            compile_s += time.perf_counter() - t0
            bar = progress_bar(total, progress)
            with concurrent.futures.ThreadPoolExecutor(1) as pool:  # writes shard k while k + 1 is computed
                pending = None
                for k in todo + [None]:
                    data = None if k is None else compute_shard(compiled, devices, plan, k, chunk_size, bar)
                    t0 = time.perf_counter()
                    if pending is not None:
                        writing_s += pending[1].result()
                        written.append(pending[0])
                    write_s += time.perf_counter() - t0
                    pending = None if k is None else (k, pool.submit(write_shard, out_dir, k, data, fsync))
    finally:
        if bar is not None:
            bar.close()
    complete = all(is_finished(out_dir, k, verify=False) for k in range(plan.num_shards))
    if complete:
        t0 = time.perf_counter()
        write_manifest(out_dir, plan, fsync)
        writing_s += time.perf_counter() - t0
        write_s += time.perf_counter() - t0
    report = Report(out_dir, written, kept, total, time.perf_counter() - t_start, compile_s, write_s, writing_s,
                    complete, notes)
    if progress:
        print(report.summary(), file=sys.stderr)
    return report


def progress_bar(total, progress):
    if not progress or total == 0:
        return None
    return tqdm(total=total, unit="resp", desc="responses", smoothing=0.1, file=sys.stderr)


