"""The Ray back end: one task per shard on a cluster (or a local one); the driver writes."""

from __future__ import annotations

import hashlib
import os
import time

import jax

from ..io.archive import npz_bytes, write_bytes
from .layout import DatasetError, decode_context, shard_name, write_checksum
from .program import build_program, compute_shard


def _ray_task(context: bytes, spec, k, x64, cache_dir):
    """On a Ray worker: shard ``k`` as npz bytes, its checksum and the compile time. The
    character and clip come as the context archive's bytes, read once the worker has the
    driver's precision (arrays sent as arrays would arrive in the worker's default one)."""
    jax.config.update("jax_enable_x64", x64)
    if cache_dir:
        jax.config.update("jax_compilation_cache_dir", cache_dir)
    character, clip, library = decode_context(context)
    sampler, startle, window_s, plan, chunk_size = spec
    devices = jax.local_devices()
    t0 = time.perf_counter()
    program, arrays = build_program(character, clip, library, sampler, startle, window_s, plan.lanes)
    compiled = program.bind(arrays, devices)
    compile_s = time.perf_counter() - t0
    blob = npz_bytes(compute_shard(compiled, devices, plan, k, chunk_size, None))
    return k, blob, hashlib.sha256(blob).hexdigest(), compile_s


def run_ray(out_dir, todo, plan, context, sampler, startle, window_s, chunk_size, address, x64, bar, fsync,
             written):
    try:
        import ray
    except ImportError:
        raise ImportError("backend 'ray' needs Ray: pip install 'anticipax[ray]'") from None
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
        write_checksum(out_dir, k, digest, fsync)
        write_s += time.perf_counter() - t0  # the driver waits for its own writes
        written.append(k)
        if bar is not None:
            bar.update(len(plan.samples(k)))
    return compile_s, write_s
