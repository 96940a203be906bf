"""A dataset folder: its files and names, the header, checksums, the manifest, and checking a
folder against a run (see :mod:`anticipax._src.dataset`)."""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os
import re
import time

import jax
import jaxlib
import numpy as np

from ..io.archive import encode_tree, load_tree, npz_bytes, open_npz, sha256_file, write_bytes
from ..version import __version__


FORMAT = "anticipax-dataset/1"


HEADER = "dataset.json"


CONTEXT = "context.npz"


MANIFEST = "manifest.jsonl"


_SHARD = re.compile(r"^shard-(\d{5,})\.(npz|sha256)$")


_TMP = re.compile(r"^\.(shard-(\d{5,})\.(?:npz|sha256)|dataset\.json|context\.npz|manifest\.jsonl)\.tmp[0-9a-f-]+$")


#: A temporary file this old belongs to a run that stopped (a live write takes milliseconds).
_STALE_S = 600.0


class DatasetError(ValueError):
    """A dataset folder that cannot be used as asked: names the folder or file and what is wrong."""


def shard_name(k: int) -> str:
    return f"shard-{k:05d}.npz"


@dataclasses.dataclass(frozen=True)
class Plan:
    n: int
    shard_size: int
    lanes: int

    @property
    def num_shards(self) -> int:
        return -(-self.n // self.shard_size)

    def samples(self, k: int) -> range:
        return range(k * self.shard_size, min(self.n, (k + 1) * self.shard_size))


def context_bytes(character, clip, library=None) -> bytes:
    return npz_bytes(encode_tree(character, kind="dataset-context", extras={"clip": clip, "library": library}))


def decode_context(context: bytes):
    """``(character, clip, library)`` read back from the context archive's bytes (``library``: the
    :class:`~anticipax.MotionLibrary` of a simulated dataset, else None). Every run builds its
    program from these, not from the objects it was given: the same bytes trace to the same
    program (and the same compilation-cache key) in this process, a CLI run and a Ray worker."""
    read = lambda extra=None: load_tree(io.BytesIO(context), "dataset-context", extra)
    return read(), read("clip"), read("library")


def _versions() -> dict:
    return {"anticipax": __version__, "jax": jax.__version__, "jaxlib": jaxlib.__version__, "numpy": np.__version__}


def header_doc(plan: Plan, sampler, startle, window_s, W, dtype, context_sha, character, clip, arrays,
               simulate: dict | None = None) -> dict:
    doc = {"format": FORMAT, "n": plan.n, "shard_size": plan.shard_size, "lanes": plan.lanes,
            "num_shards": plan.num_shards, "dtype": dtype, "startle": startle, "window_s": window_s,
            "window_frames": W, "sampler": sampler.to_dict(), "context_sha256": context_sha,
            "character": {"joints": character.num_joints, "mass_kg": float(np.sum(character.body.masses_kg)),
                          "stature_m": float(character.body.stature_m)},
            "clip": {"frames": clip.num_frames, "fps": float(clip.fps)},
            "versions": _versions(), "arrays": arrays}
    if simulate is not None:  # a simulated dataset (the key is absent from the others' headers)
        doc["simulate"] = simulate
    return doc


def dump_json(doc) -> bytes:
    return (json.dumps(doc, indent=1, sort_keys=True) + "\n").encode()


def first_difference(a, b, path=""):
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if k not in a or k not in b:
                return f"{path}{k}"
            d = first_difference(a[k], b[k], f"{path}{k}.")
            if d:
                return d
        return None
    return None if a == b else path.rstrip(".")


def lookup(doc, key):
    for part in key.split("."):
        if not isinstance(doc, dict) or part not in doc:
            return None
        doc = doc[part]
    return doc


def parse_shards(shards, num_shards) -> range:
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


def write_shard(out_dir, k, data, fsync) -> float:
    """Write shard ``k`` and then its checksum (both atomically): the checksum marks it finished.
    Returns the seconds it took."""
    t0 = time.perf_counter()
    blob = npz_bytes(data)
    write_bytes(os.path.join(out_dir, shard_name(k)), blob, fsync=fsync)
    write_checksum(out_dir, k, hashlib.sha256(blob).hexdigest(), fsync)
    return time.perf_counter() - t0


def write_checksum(out_dir, k, digest, fsync) -> None:
    write_bytes(os.path.join(out_dir, f"shard-{k:05d}.sha256"), f"{digest}  {shard_name(k)}\n".encode(), fsync=fsync)


def recorded_checksum(out_dir, k) -> str | None:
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


def is_finished(out_dir, k, verify=True) -> bool:
    """Shard ``k`` is there with its checksum (and, with ``verify``, matches it)."""
    digest = recorded_checksum(out_dir, k)
    path = os.path.join(out_dir, shard_name(k))
    if digest is None or not os.path.exists(path):
        return False
    if verify and sha256_file(path) != digest:
        raise DatasetError(f"{path}: its checksum does not match {shard_name(k)[:-4]}.sha256 (corrupt)")
    return True


def read_header(out_dir):
    """The header a dataset folder holds already (a dict), or None where it has none; a header
    that is not one is a :class:`DatasetError` (checked before a run compiles anything)."""
    hpath = os.path.join(out_dir, HEADER)
    if not os.path.exists(hpath):
        return None
    try:
        with open(hpath) as f:
            old = json.load(f)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DatasetError(f"{hpath}: not a dataset header ({e}); move the folder's files away or choose "
                           f"another folder") from None
    except RecursionError:
        raise DatasetError(f"{hpath}: nested too deeply to be a dataset header; move the folder's files away "
                           f"or choose another folder") from None
    if not isinstance(old, dict):
        raise DatasetError(f"{hpath}: not a dataset header (a JSON object); move the folder's files away or "
                           f"choose another folder")
    return old


def prepare(out_dir, header, context, plan, repair, todo_range, fsync=False) -> tuple[list, set]:
    """Check the folder against this run: the same dataset (or none yet), corrupt shards stopped
    (or set aside with ``repair``), leftovers of a stopped run removed, foreign files reported;
    the header and the context written (``fsync``: flushed to the disk first).
    Returns the notes and the shards found finished. Temporary files of this run's shards are a
    stopped run's; others may be a concurrent run's (``--shards`` jobs share a folder) and are
    removed only when stale."""
    notes = []
    hpath = os.path.join(out_dir, HEADER)
    old = read_header(out_dir)
    if old is not None:
        if old != json.loads(dump_json(header)):
            key = first_difference(old, json.loads(dump_json(header))) or "?"
            raise DatasetError(f"{out_dir} holds a different dataset ({HEADER} differs at {key!r}: "
                               f"{lookup(old, key)!r} there, {lookup(header, key)!r} here); choose another "
                               f"folder or the same settings")
    else:
        listed = [f for f in os.listdir(out_dir) if not f.startswith(".")]
        ours = [f for f in listed if _SHARD.match(f) or f in (CONTEXT, MANIFEST)]
        if ours:
            raise DatasetError(f"{out_dir} holds dataset files ({ours[0]} ...) but no {HEADER}: not resuming "
                               f"into an unknown dataset; choose another folder")
        write_bytes(hpath, dump_json(header), fsync=fsync)
    cpath = os.path.join(out_dir, CONTEXT)
    if not os.path.exists(cpath) or sha256_file(cpath) != header["context_sha256"]:
        if os.path.exists(cpath):
            notes.append(f"{CONTEXT} did not match its checksum in {HEADER}: rewritten")
        write_bytes(cpath, context, fsync=fsync)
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
                if is_finished(out_dir, k):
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


def _column(v) -> list:
    """A numpy array as plain JSON values (floats exactly as their doubles print)."""
    v = np.asarray(v)
    return (v if v.dtype == bool or np.issubdtype(v.dtype, np.integer) else v.astype(np.float64)).tolist()


#: A simulated dataset's scalars in its manifest's ``simulation`` entries (besides ``hit``,
#: ``hit_time_s`` and the clips by name).
_SIM_MANIFEST = ("tracked_frame", "clip_frame", "impulse_ns", "match_error", "penetration_m", "foot_skate_cm", "steps",
                 "fell")


_SIM_COLUMNS = {f"sim/{f}" for f in (*_SIM_MANIFEST, "hit", "hit_time_s", "tracked_clip", "library_clip")}


def _manifest_rows(data, k, ranged, library=None) -> list[str]:
    """One JSON line per sample of a shard's arrays ``data`` (converted column by column);
    ``library``: a simulated dataset's library clip names."""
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
    if library is not None:
        hit = _column(data["sim/hit"])
        names = lambda key: [library[int(c)] for c in np.asarray(data[key])]
        sim = {f: _column(data[f"sim/{f}"]) for f in _SIM_MANIFEST}
        sim.update({"hit": hit, "hit_time_s": [t if h else None for t, h in zip(_column(data["sim/hit_time_s"]), hit)],
                    "tracked_clip": names("sim/tracked_clip"), "library_clip": names("sim/library_clip")})
        cols["simulation"] = sim
    rows = []
    for i, index in enumerate(_column(data["index"])):
        row = {"index": index, "shard": k}
        for g, fields in cols.items():
            row[g] = {f: c[i] for f, c in fields.items()}
        row["solver"] = {"frames": frames, **{f: c[i] for f, c in solver.items()}}
        rows.append(json.dumps(row, sort_keys=True))
    return rows


def write_manifest(out_dir, plan, fsync) -> None:
    with open(os.path.join(out_dir, HEADER)) as f:
        header = json.load(f)
    ranged = sorted(header["sampler"]["params"])
    library = header["simulate"]["library"] if header.get("simulate") else None
    lines = []
    for k in range(plan.num_shards):
        lines.append(json.dumps({"shard": k, "file": shard_name(k), "sha256": recorded_checksum(out_dir, k),
                                 "samples": [plan.samples(k).start, plan.samples(k).stop]}, sort_keys=True))
    for k in range(plan.num_shards):
        with open_npz(os.path.join(out_dir, shard_name(k))) as z:
            keep = [n for n in z.files if n.split("/")[0] in ("index", "threat", "drawn", "metrics", "timeline",
                                                               "params", "solver") or n in _SIM_COLUMNS]
            lines += _manifest_rows({n: z[n] for n in keep}, k, ranged, library)
    write_bytes(os.path.join(out_dir, MANIFEST), ("\n".join(lines) + "\n").encode(), fsync=fsync)
