"""Reading a finished dataset: its header and manifest, samples selected by column, shards read
when asked for."""

from __future__ import annotations

import json
import os
import zipfile
import zlib

import numpy as np

from ..io.archive import open_npz, sha256_file
from ..motion import Motion
from ..respond import resumed_clip
from .layout import CONTEXT, FORMAT, HEADER, MANIFEST, DatasetError, decode_context, shard_name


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

    @property
    def library(self):
        """The :class:`~anticipax.MotionLibrary` a simulated dataset returned to (None for others)."""
        return self._load_context()[2]

    def _load_context(self):
        if self._context is None:
            with open(os.path.join(self.path, CONTEXT), "rb") as f:
                self._context = decode_context(f.read())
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
            with self._shard(int(k)) as z:
                out[sel] = self._member(z, int(k), name)[self.indices[sel] - start]
        return out

    def sample(self, i: int) -> dict:
        """Every array of sample ``i`` (its index in the dataset, selected or not)."""
        i = int(i)
        if not 0 <= i < self.header["n"]:
            raise IndexError(f"{self.path}: sample {i} is outside 0..{self.header['n'] - 1}")
        k = i // self.header["shard_size"]
        with self._shard(k) as z:
            j = i - k * self.header["shard_size"]
            return {name: self._member(z, k, name)[j] for name in z.files}

    def _shard(self, k: int):
        return open_npz(os.path.join(self.path, shard_name(k)))

    def _member(self, z, k: int, name: str) -> np.ndarray:
        """Shard ``k``'s array ``name``, as the header describes it (one row per sample)."""
        where = os.path.join(self.path, shard_name(k))
        try:
            a = z[name]
        except KeyError:
            raise DatasetError(f"{where}: no array {name!r}, which the header lists") from None
        except (ValueError, OSError, EOFError, zipfile.BadZipFile, zlib.error, MemoryError) as e:
            raise DatasetError(f"{where}: array {name!r} is damaged ({type(e).__name__}: {e})") from None
        start, stop = self._shards[k]["samples"]  # layout and specs were checked on loading
        spec = self.header["arrays"].get(name)
        if spec is not None and a.shape != (stop - start, *spec["shape"]):
            raise DatasetError(f"{where}: array {name!r} has shape {a.shape}; the header says "
                               f"{(stop - start, *spec['shape'])} (a sample per row)")
        return a

    def motion(self, i: int):
        """Sample ``i``'s whole motion: the clip before the window, the response in it, and the
        clip resumed after it (``resume_delay_s`` behind its clock, moved by the response's ground
        shift; as :func:`respond` returns it). Datasets written before the delay existed resumed
        the clip on its clock (a delay of zero)."""
        s = self.sample(i)
        clip = self.clip
        arrays = [clip.root_positions, clip.rotations, clip.translations]
        arrays = [None if x is None else np.asarray(x).copy() for x in arrays]
        a, W = int(s["window_start"]), s["rotations"].shape[0]
        delay = s.get("resume_delay_s", np.zeros((), arrays[0].dtype))
        later = resumed_clip(Motion(*arrays[:2], clip.frame_time_s, arrays[2]), delay, s["root_shift_m"])
        window = (s["root_positions"], s["rotations"], s.get("translations"))
        for x, r, w in zip(arrays, (later.root_positions, later.rotations, later.translations), window):
            if x is not None:
                x[a + W:] = np.asarray(r, x.dtype)[a + W:]
                if w is not None:  # datasets written before the window kept its translations: the clip's
                    x[a:a + W] = w
        return Motion(*arrays[:2], clip.frame_time_s, arrays[2], None)


#: The most one sample's array may hold (a response of a minute at 120 fps on a 200-joint rig is 46 MB).
_MAX_SAMPLE_BYTES = 2 ** 30


def _check_spec(hpath, name, spec) -> None:
    """A header's description of a per-sample array: a shape of whole numbers and a numeric dtype."""
    ok = isinstance(spec, dict) and isinstance(spec.get("shape"), list) and \
        all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in spec["shape"])
    try:
        dtype = np.dtype(spec["dtype"]) if ok and isinstance(spec.get("dtype"), str) else None
    except TypeError:
        dtype = None
    if dtype is None or dtype.kind not in "biuf":
        raise DatasetError(f"{hpath}: arrays.{name} must be {{\"shape\": [whole numbers], \"dtype\": a numeric "
                           f"dtype}}; got {spec!r}")
    if int(np.prod(spec["shape"], dtype=float)) * dtype.itemsize > _MAX_SAMPLE_BYTES:
        raise DatasetError(f"{hpath}: arrays.{name} of shape {spec['shape']} is more than "
                           f"{_MAX_SAMPLE_BYTES / 2 ** 30:.0f} GiB a sample")


def _check_row(mpath, lineno, row, header, first) -> None:
    """A sample line names a sample of the dataset (``index`` in ``0..n-1``, in the shard the
    header lays it in) and has the columns ``first`` (:func:`_row_columns` of the first line)."""
    i, k = row.get("index"), row.get("shard")
    if not all(isinstance(v, int) and not isinstance(v, bool) for v in (i, k)) or not 0 <= i < header["n"]:
        raise DatasetError(f"{mpath}: line {lineno}: index and shard must be whole numbers, index in "
                           f"0..{header['n'] - 1}; got index {i!r}, shard {k!r}")
    if k != i // header["shard_size"]:
        raise DatasetError(f"{mpath}: line {lineno}: sample {i} is in shard {i // header['shard_size']}, "
                           f"not {k}")
    if first is not None and _row_columns(row) != first:
        raise DatasetError(f"{mpath}: line {lineno}: its columns differ from the first sample line's")


def _row_columns(row) -> dict:
    """A sample line's groups and the columns in each (what every line of a manifest shares)."""
    return {g: sorted(v) if isinstance(v, dict) else None for g, v in row.items()}


def _columns(rows) -> dict:
    cols: dict = {}
    if not rows:
        return cols
    for g, v in rows[0].items():
        if isinstance(v, dict):
            for f, x in v.items():
                if not isinstance(x, list):
                    vals = [r[g][f] for r in rows]  # null (a miss's hit time): NaN
                    cols[f"{g}/{f}"] = np.asarray([np.nan if v is None else v for v in vals]) \
                        if any(v is None for v in vals) else np.asarray(vals)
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
    checks every shard against its checksum first.

    Arguments:
        path: the dataset's folder.
        where: a dict of column to value or ``(lo, hi)``, or a function of the columns.
        verify: check every shard against its checksum first.

    Returns:
        A :class:`Dataset` of the selected samples.
    """
    path = os.fspath(path)
    hpath = os.path.join(path, HEADER)
    if not os.path.isdir(path):
        raise DatasetError(f"{path}: no such folder")
    try:
        with open(hpath) as f:
            header = json.load(f)
    except FileNotFoundError:
        raise DatasetError(f"{path}: not a dataset (no {HEADER})") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(f"{hpath}: not valid JSON ({e})") from None
    except RecursionError:
        raise DatasetError(f"{hpath}: nested too deeply to be a dataset header") from None
    if not isinstance(header, dict):
        raise DatasetError(f"{hpath}: not a dataset header (a JSON object)")
    if header.get("format") != FORMAT:
        raise DatasetError(f"{hpath}: format {header.get('format')!r}, expected {FORMAT!r}")
    for key, kind in (("n", int), ("num_shards", int), ("shard_size", int), ("arrays", dict)):
        if not isinstance(header.get(key), kind) or isinstance(header.get(key), bool):
            raise DatasetError(f"{hpath}: {key} must be {'a whole number' if kind is int else 'an object'}; "
                               f"got {header.get(key)!r}")
    if header["n"] < 1 or header["shard_size"] < 1 or header["num_shards"] != -(-header["n"] // header["shard_size"]):
        raise DatasetError(f"{hpath}: n ({header['n']}), shard_size ({header['shard_size']}) and num_shards "
                           f"({header['num_shards']}) do not describe a dataset (n and shard_size positive, "
                           f"num_shards = ceil(n / shard_size))")
    for name, spec in header["arrays"].items():
        _check_spec(hpath, name, spec)
    mpath = os.path.join(path, MANIFEST)
    if not os.path.exists(mpath):
        done = sum(os.path.exists(os.path.join(path, f"shard-{k:05d}.sha256")) for k in range(header["num_shards"]))
        raise DatasetError(f"{path}: not finished ({done} of {header['num_shards']} shards, no {MANIFEST}); run the "
                           f"same generate command again to finish it")
    shards, rows, first = {}, [], None
    with open(mpath) as f:
        for lineno, line in enumerate(f, 1):
            try:
                doc = json.loads(line)
            except json.JSONDecodeError as e:
                raise DatasetError(f"{mpath}: line {lineno} is not JSON ({e.msg})") from None
            except RecursionError:
                raise DatasetError(f"{mpath}: line {lineno} is nested too deeply to be a manifest line") from None
            if not isinstance(doc, dict) or ("file" in doc and "shard" not in doc) or \
                    ("file" not in doc and "index" not in doc):
                raise DatasetError(f"{mpath}: line {lineno} is not a shard or a sample line")
            if "file" in doc:
                if not isinstance(doc["shard"], int) or isinstance(doc["shard"], bool):
                    raise DatasetError(f"{mpath}: line {lineno}: shard must be a whole number; got {doc['shard']!r}")
                shards[doc["shard"]] = doc
            else:
                _check_row(mpath, lineno, doc, header, first)
                first = _row_columns(doc) if first is None else first
                rows.append(doc)
    if len(rows) != header["n"] or len(shards) != header["num_shards"]:
        raise DatasetError(f"{mpath}: {len(rows)} samples and {len(shards)} shards listed; the header says "
                           f"{header['n']} and {header['num_shards']}")
    for k, doc in shards.items():  # a manifest names the dataset's own shards, nothing else
        if not (isinstance(k, int) and 0 <= k < header["num_shards"]) or doc.get("file") != shard_name(k):
            raise DatasetError(f"{mpath}: shard line {doc!r} does not name shard {k!r} as {FORMAT} lays it out "
                               f"(shard-NNNNN.npz in the dataset's folder)")
        span = [k * header["shard_size"], min(header["n"], (k + 1) * header["shard_size"])]
        if doc.get("samples") != span:
            raise DatasetError(f"{mpath}: shard {k}'s samples are {doc.get('samples')!r}; the header lays out {span}")
    if len({r["index"] for r in rows}) != len(rows):
        raise DatasetError(f"{mpath}: a sample is listed twice")
    if verify:
        for k, doc in sorted(shards.items()):
            if sha256_file(os.path.join(path, shard_name(k))) != doc["sha256"]:
                raise DatasetError(f"{os.path.join(path, doc['file'])}: checksum mismatch (corrupt)")
    return Dataset(path, header, _matches(rows, where), shards)
