"""Numpy archives (``.npz``, no pickle) of anticipax results: responses and anything built from
the library's own modules.

The archive holds one array per leaf, named by its path (``motion/rotations``), and a JSON
description, ``__tree__``, of the structure: each node's class (from the library's modules only)
and its static fields. Reading rebuilds the same classes without running their constructors, so a
saved result loads back exactly, batched or not.

Every archive is written by :func:`write_npz`: to a temporary name, then renamed, so a reader never
sees half a file; and byte for byte the same for the same arrays (members in name order, stored
uncompressed, with fixed dates), so archives can be compared and checksummed.

An archive may carry named ``extras`` beside its main tree (a response carries the character and
the clip it was made from, so it can be viewed and plotted on its own); their arrays are named
``@name/path``.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import importlib
import io
import json
import os
import tempfile
import zipfile
import zlib

import jax
import numpy as np

__all__ = ["CLASSES", "save_tree", "load_tree", "encode_tree", "npz_bytes", "write_bytes", "write_text", "write_npz", "sha256_file", "ArchiveError", "FORMAT"]

FORMAT = "anticipax-archive/1"
#: Every class an archive may hold: the name archives store (``"anticipax:<name>"``, independent of
#: where the class is implemented) and the module of ``anticipax._src`` it lives in now. Archives
#: written by anticipax 0.1 name classes by their module paths then (``"anticipax.rules:RuleParams"``);
#: they are found here by the class name, so they load after the move. Nothing outside this table
#: is ever rebuilt from an archive.
CLASSES = {
    "Response": "respond", "Timeline": "timeline", "Weights": "timeline", "Metrics": "metrics",
    "Motion": "motion", "Pose": "motion", "Threat": "threat", "ThreatFeatures": "threat",
    "RuleParams": "params", "Anticipation": "anticipation", "BlockInfo": "rules",
    "Support": "support", "BalanceResult": "balance", "SupportPolygon": "kinematics",
    "Character": "character", "JointLimits": "limits", "Skeleton": "skeleton", "Rig": "rig",
    "Body": "body", "Shapes": "body", "SimulatedResponse": "dynamics.transition",
    "MotionLibrary": "dynamics.library",
}


class ArchiveError(ValueError):
    """An archive that cannot be read: names the file and what is wrong."""

    def __init__(self, path, message):
        super().__init__(f"{os.fspath(path)}: {message}")


def _static(f) -> bool:
    return bool(f.metadata.get("static", False))


def _encode(obj, name, arrays):
    if obj is None:
        return None
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        cls = type(obj)
        if CLASSES.get(cls.__qualname__) is None or _class("<writing>", f"anticipax:{cls.__qualname__}") is not cls:
            raise TypeError(f"{cls.__module__}.{cls.__qualname__} cannot be archived (not in anticipax's archive "
                            f"class table)")
        node = {"class": f"anticipax:{cls.__qualname__}", "fields": {}, "static": {}}
        for f in dataclasses.fields(obj):
            v = getattr(obj, f.name)
            if _static(f):
                node["static"][f.name] = v.tolist() if isinstance(v, np.ndarray) else v
            else:
                node["fields"][f.name] = _encode(v, f"{name}/{f.name}" if name else f.name, arrays)
        return node
    arrays[name] = np.asarray(obj)
    return {"array": name}


def encode_tree(tree, kind: str, extras: dict | None = None) -> dict:
    """The arrays of an archive of ``tree`` (see :func:`save_tree`), ``__tree__`` included, for
    :func:`npz_bytes`."""
    arrays: dict[str, np.ndarray] = {}
    node = _encode(tree, "", arrays)
    more = {k: _encode(v, f"@{k}", arrays) for k, v in (extras or {}).items() if v is not None}
    meta = json.dumps({"format": FORMAT, "kind": kind, "tree": node, "extras": more})
    return {"__tree__": np.asarray(meta), **arrays}


def save_tree(path, tree, kind: str, extras: dict | None = None) -> str:
    """Write ``tree`` (a dataclass of the library, arrays at its leaves) to ``path``, with any
    ``extras`` (name to tree; None values are left out). Returns the file's SHA-256.

    Arguments:
        path: the ``.npz`` file to write (atomically).
        tree: a dataclass of the library with arrays at its leaves.
        kind: the kind of archive.
        extras: other trees to store beside it, by name.

    Returns:
        The path written.
    """
    return write_npz(path, encode_tree(tree, kind, extras))


_EPOCH = (1980, 1, 1, 0, 0, 0)  # the zip format's earliest date: no clock in the bytes


def npz_bytes(arrays: dict) -> bytes:
    """``arrays`` (name to array; no object arrays) as the bytes of an ``.npz`` that
    ``numpy.load`` reads: members in name order, stored, with fixed dates (the same arrays give the
    same bytes)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
        for name in sorted(arrays):
            a = np.asarray(arrays[name])
            if a.dtype == object:
                raise TypeError(f"{name} is not a numeric array")
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_EPOCH)
            info.external_attr = 0o644 << 16
            with zf.open(info, "w", force_zip64=True) as member:
                np.lib.format.write_array(member, a if a.flags.c_contiguous else a.copy(order="C"), allow_pickle=False)
    return buf.getvalue()


def write_bytes(path, data: bytes, *, fsync: bool = False) -> None:
    """Write ``data`` to ``path`` atomically: a temporary file made beside it with
    :func:`tempfile.mkstemp` (created exclusively, so a link planted at its name is never
    followed), then a rename over ``path`` (which replaces a link at ``path`` rather than writing
    through it), so ``path`` is either absent or whole. The file gets the usual permissions (those
    of ``open`` under the process's umask); ``fsync`` flushes it to the disk first."""
    path = os.fspath(path)
    folder, name = os.path.split(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{name}.", suffix=".tmp", dir=folder or ".")
    try:
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            if fsync:
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.lexists(tmp):
            os.remove(tmp)
        raise


def write_text(path, text: str) -> str:
    """Write ``text`` (UTF-8, newlines as given) to ``path`` with :func:`write_bytes`; returns the path."""
    write_bytes(path, text.encode("utf-8"))
    return os.fspath(path)


@functools.cache
def _umask() -> int:
    """The process's umask, read once (reading it means setting it, which is not thread-safe, so
    not on every write)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def write_npz(path, arrays: dict, *, fsync: bool = False) -> str:
    """Write ``arrays`` as :func:`npz_bytes` to ``path`` with :func:`write_bytes`. Returns the
    file's SHA-256 (hex)."""
    try:
        data = npz_bytes(arrays)
    except TypeError as e:
        raise TypeError(f"{os.fspath(path)}: {e}") from None
    write_bytes(path, data, fsync=fsync)
    return hashlib.sha256(data).hexdigest()


def sha256_file(path, block: int = 1 << 20) -> str:
    """SHA-256 (hex) of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(block):
            h.update(chunk)
    return h.hexdigest()


def _class(path, spec):
    """The class an archive's ``spec`` names (``anticipax:Name``, or a 0.1 module path
    ``anticipax.module:Name``), from :data:`CLASSES` only."""
    module, _, name = spec.partition(":") if isinstance(spec, str) else ("", "", "")
    if not (module == "anticipax" or module.startswith("anticipax.")) or name not in CLASSES:
        raise ArchiveError(path, f"refusing to rebuild class {spec!r}: not one of anticipax's archive classes")
    try:
        return getattr(importlib.import_module(f"anticipax._src.{CLASSES[name]}"), name)
    except (ImportError, AttributeError):  # pragma: no cover - the table is checked by the tests
        raise ArchiveError(path, f"class {spec!r} does not exist in this version of anticipax") from None


def _tuples(v):
    """Static fields are hashable: JSON gives lists back where the library had tuples."""
    return tuple(_tuples(x) for x in v) if isinstance(v, list) else v


def _decode(path, node, data):
    if node is None:
        return None
    if "array" in node:
        key = node["array"]
        if key not in data:
            raise ArchiveError(path, f"array {key!r} is missing")
        return data[key]
    cls = _class(path, node["class"])
    obj = object.__new__(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    names = set(fields)
    given = set(node["fields"]) | set(node["static"])
    # an archive from before a field with a default existed (Body.shapes) takes the default
    missing = {k for k in names - given if fields[k].default is not dataclasses.MISSING}
    if names - missing != given:
        raise ArchiveError(path, f"{node['class']} has fields {sorted(names)}, the archive {sorted(given)}")
    for k in missing:
        object.__setattr__(obj, k, fields[k].default)
    for k, v in node["static"].items():
        object.__setattr__(obj, k, _tuples(v))
    for k, v in node["fields"].items():
        object.__setattr__(obj, k, _decode(path, v, data))
    check = getattr(cls, "__check_init__", None)
    if check is not None:  # the class's own checks (shapes, parents before children ...)
        try:
            check(obj)
        except ValueError as e:
            raise ArchiveError(path, f"its {cls.__qualname__} is not one ({e})") from None
    return obj


#: The largest member an archive may expand to (a crafted one could claim terabytes).
MAX_MEMBER_BYTES = 4 * 2 ** 30
#: How far an archive's members may expand beyond the bytes they take in the file, in all.
#: anticipax stores members uncompressed; a deflated member that expands a thousandfold (a
#: "zip bomb": 4 MB on disk, 4 GiB in memory) is refused before it is read.
MAX_EXPANSION_BYTES = 256 * 2 ** 20


def open_npz(source, path=None):
    """``numpy.load`` of the archive ``source`` (a path or a file object; ``path``, by default
    ``source``, names it in errors), refused with an :class:`ArchiveError` where it is not a readable ``.npz``, a member
    claims more than :data:`MAX_MEMBER_BYTES`, or its members expand more than
    :data:`MAX_EXPANSION_BYTES` beyond their stored size. Members are read when asked for."""
    path = source if path is None else path
    try:
        data = np.load(source, allow_pickle=False)
    except FileNotFoundError:
        raise ArchiveError(path, "no such file") from None
    except IsADirectoryError:
        raise ArchiveError(path, "a folder, not an archive") from None
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise ArchiveError(path, f"not a numpy archive ({e})") from None
    if not hasattr(data, "zip"):  # np.load read a single .npy array
        raise ArchiveError(path, "a single numpy array (.npy), not an archive of named arrays (.npz)")
    infos = data.zip.infolist()
    big = [i for i in infos if i.file_size > MAX_MEMBER_BYTES]
    grown = sum(max(0, i.file_size - i.compress_size) for i in infos)
    if big or grown > MAX_EXPANSION_BYTES:
        data.close()
        if big:
            raise ArchiveError(path, f"member {big[0].filename!r} expands to {big[0].file_size / 2 ** 30:.1f} GiB, "
                                     f"more than an archive of anticipax holds ({MAX_MEMBER_BYTES / 2 ** 30:.0f} GiB)")
        raise ArchiveError(path, f"its members expand {grown / 2 ** 20:,.0f} MiB beyond their "
                                 f"{sum(i.compress_size for i in infos) / 2 ** 20:,.1f} MiB in the file (at most "
                                 f"{MAX_EXPANSION_BYTES / 2 ** 20:.0f} MiB; anticipax stores its archives uncompressed)")
    return data


class _Members:
    """An open ``.npz``'s members by name, read when asked for."""

    def __init__(self, data):
        self.data, self.names = data, {n for n in data.files if n != "__tree__"}

    def __contains__(self, key):
        return key in self.names

    def __getitem__(self, key):
        return self.data[key]


def load_tree(path, kind: str, extra: str | None = None):
    """Read an archive written by :func:`save_tree` (``kind`` must match), from a path or a file
    object: its main tree, or the extra called ``extra`` (None where the archive has none of that
    name).

    Arguments:
        path: the ``.npz`` file, or a file object of its bytes.
        kind: the kind of archive expected (``"response"``, ...).
        extra: the name of an extra to read instead of the main tree.

    Returns:
        The tree (JAX arrays at its leaves), or None where there is no such extra.
    """
    if hasattr(path, "read"):  # a file object (the bytes of an archive)
        path.seek(0)
        source, path = path, "<archive bytes>"
    else:
        source = os.fspath(path)
    data = open_npz(source, path)
    try:
        with data:
            if "__tree__" not in data:
                raise ArchiveError(path, "not an anticipax archive (no __tree__ entry)")
            try:
                meta = json.loads(str(data["__tree__"]))
            except json.JSONDecodeError as e:
                raise ArchiveError(path, f"its __tree__ entry is not JSON ({e})") from None
            if not isinstance(meta, dict):
                raise ArchiveError(path, "its __tree__ entry is not a JSON object")
            if meta.get("format") != FORMAT:
                raise ArchiveError(path, f"format {meta.get('format')!r}, expected {FORMAT!r}")
            if meta.get("kind") != kind:
                raise ArchiveError(path, f"holds a {meta.get('kind')!r}, expected a {kind!r}")
            extras = meta.get("extras", {})
            node = meta.get("tree") if extra is None else (extras.get(extra) if isinstance(extras, dict) else None)
            if node is None:
                if extra is None:
                    raise ArchiveError(path, "its __tree__ entry has no tree")
                return None
            tree = _decode(path, node, _Members(data))  # reads only the members the tree names
    except ArchiveError:
        raise
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error, KeyError, TypeError, AttributeError,
            IndexError, RecursionError, MemoryError) as e:
        raise ArchiveError(path, f"damaged or not written by anticipax ({type(e).__name__}: {e})") from None
    # device_put, not jnp.asarray: the same arrays (the default precision's dtypes) without compiling
    # a program per leaf's shape outside jit
    return jax.tree_util.tree_map(jax.device_put, tree)
