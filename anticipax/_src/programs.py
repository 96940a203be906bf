"""Traced programs kept on disk, so that a new process runs a program it has run before without
tracing it again.

JAX's persistent compilation cache keeps compiled programs, but each new process still traces and
lowers the Python function before it can look one up: about five seconds for a response, every
time the command line starts. :func:`keep_traced_programs` names a folder where the entry points
that use :func:`run` keep each program they trace as a serialized ``jax.export`` artifact
(StableHLO), with the structure of its output. A later process with the same folder deserializes
it (milliseconds) and calls it; its compilation is then a hit in the persistent cache.

A program is stored under a key made of everything that could change it: the source of this
package, the versions of jax, jaxlib and equinox, the backend, ``jax_enable_x64``, the program's
name and static arguments, the structure of its inputs (which carries the character's topology and
every other static field) and their shapes and dtypes. Inputs whose description is not stable
across processes (an object printed with its address) are not stored. Traced inputs (a call inside
``jit``, ``vmap`` or ``grad``) are traced inline as always. Anything that fails (a damaged or
foreign file, a program that cannot be exported, a call the stored program refuses) falls back to
the ordinary program, so the store can only make a call faster, never change its result: a stored
program is the same StableHLO, and gives the same bits.

A program run with ``always=True`` (the tuning program: half a minute of tracing) is that
exported program in every process, a folder set or not; the folder only keeps it. So the program
one process compiled is the one another finds in the persistent compilation cache, kept or traced.

The command line keeps programs in ``anticipax-programs/`` inside its compilation cache folder.
"""

from __future__ import annotations

import hashlib
import io
import os
import pathlib
import pickle
import sys
import tempfile
import warnings

import equinox as eqx
import jax
import jaxlib
import numpy as np

__all__ = ["keep_traced_programs", "run", "counts"]

_FORMAT = 1
_folder: pathlib.Path | None = None
_programs: dict = {}  # key -> (callable on the input leaves, output structure), for this process
_source: str | None = None
#: programs this process read from the folder (the command line reports it)
counts = {"loaded": 0}


def keep_traced_programs(folder) -> None:
    """Keep the traced programs of :func:`~anticipax.respond` and of :func:`~anticipax.tune`
    (its loss and gradient) in ``folder`` (created if needed), so that a later process with the
    same folder runs them without tracing (see
    ``docs/guide/cli.md``; the command line keeps them beside its compilation cache). ``None``
    stops keeping them.

    Arguments:
        folder: a folder path, or ``None``.

    Returns:
        None.
    """
    global _folder
    if folder is None:
        _folder = None
        return
    path = pathlib.Path(folder)
    path.mkdir(parents=True, exist_ok=True)
    _folder = path


def _source_digest() -> str:
    """A digest of this package's Python files (a changed line is another program)."""
    global _source
    if _source is None:
        root = pathlib.Path(__file__).resolve().parents[1]
        h = hashlib.sha256()
        for p in sorted(root.rglob("*.py")):
            h.update(str(p.relative_to(root)).encode())
            h.update(p.read_bytes())
        _source = h.hexdigest()
    return _source


def _key(name, treedef, static, leaves, kwargs) -> str | None:
    with np.printoptions(threshold=sys.maxsize, precision=17):  # static arrays in full, never "..."
        text = "\n".join([
            f"format {_FORMAT}", _source_digest(), jax.__version__, jaxlib.__version__, eqx.__version__,
            jax.default_backend(), str(bool(jax.config.jax_enable_x64)), name, repr(sorted(kwargs.items())),
            str(treedef), repr(jax.tree_util.tree_flatten(static)),
            repr([(tuple(x.shape), str(x.dtype), bool(getattr(x, "weak_type", False))) for x in leaves]),
        ])
    if " at 0x" in text:  # an object described by its address: no key that a new process would find
        return None
    return hashlib.sha256(text.encode()).hexdigest()


def _prefix(name: str) -> str:
    """The start of the file names this source of the package keeps ``name``'s programs under."""
    return f"{name}-{_source_digest()[:8]}-"


class _Pickler(pickle.Pickler):
    # equinox marks absent fields with a sentinel compared by identity: pickle it as a name
    def persistent_id(self, obj):
        from equinox._module._flatten import MISSING

        return "equinox.MISSING" if obj is MISSING else None


class _Unpickler(pickle.Unpickler):
    def persistent_load(self, pid):
        from equinox._module._flatten import MISSING

        if pid != "equinox.MISSING":
            raise pickle.UnpicklingError(f"unknown reference {pid!r}")
        return MISSING


def _load(path: pathlib.Path, compiler_options=None):
    """``(call, output structure, exported)`` of the program kept in ``path``, or None."""
    try:
        with open(path, "rb") as f:
            doc = _Unpickler(f).load()
        if not (isinstance(doc, dict) and doc.get("format") == _FORMAT):
            return None
        exported = jax.export.deserialize(bytearray(doc["exported"]))
        entry = jax.jit(exported.call, compiler_options=compiler_options), doc["out_tree"], None
        counts["loaded"] += 1
        return entry
    except FileNotFoundError:
        return None
    except Exception as e:  # a damaged or foreign file: trace again, and replace it
        warnings.warn(f"{path}: a stored program could not be read ({type(e).__name__}); tracing it again",
                      RuntimeWarning, stacklevel=3)
        return None


def _save(path: pathlib.Path, exported, out_tree) -> None:
    buf = io.BytesIO()
    _Pickler(buf).dump({"format": _FORMAT, "exported": bytes(exported.serialize()), "out_tree": out_tree})
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", dir=path.parent)  # O_EXCL: never follows a planted link
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(buf.getvalue())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def _export(fn, treedef, static, leaves, kwargs, compiler_options=None):
    """``(call, output structure, exported)``: ``fn`` traced and exported, or None where
    ``jax.export`` cannot serialize it."""
    out_trees = []

    def flat(*lv):
        out = fn(*eqx.combine(jax.tree_util.tree_unflatten(treedef, lv), static), **kwargs)
        leaves_out, out_tree = jax.tree_util.tree_flatten(out)
        out_trees.append(out_tree)
        return leaves_out

    flat.__name__ = flat.__qualname__ = f"kept_{fn.__name__}"  # what traces and profiles call it
    specs = [jax.ShapeDtypeStruct(x.shape, x.dtype, weak_type=bool(getattr(x, "weak_type", False))) for x in leaves]
    try:
        exported = jax.export.export(jax.jit(flat))(*specs)
    except Exception:  # a program jax.export cannot serialize: run it the ordinary way
        return None
    return jax.jit(exported.call, compiler_options=compiler_options), out_trees[0], exported


def _keep(name: str, path: pathlib.Path, exported, out_tree) -> None:
    try:
        _save(path, exported, out_tree)
    except Exception as e:  # a read-only or full folder: this process still uses the program
        warnings.warn(f"{path}: could not keep the traced program ({e})", RuntimeWarning, stacklevel=4)
        return
    _forget_older(name)


def _forget_older(name: str) -> None:
    """Remove the programs that an earlier source of this package kept under ``name`` (no
    process of this source can use them; each edit or upgrade would otherwise add a file)."""
    for p in _folder.glob(f"{name}-*.jaxexport"):
        if not p.name.startswith(_prefix(name)):
            try:
                p.unlink()
            except OSError:
                pass


def run(name: str, fn, args: tuple, kwargs: dict, program, compiler_options=None, always=False):
    """``program(*args, **kwargs)`` (the ordinary compiled program of ``fn``), or the stored
    program of ``fn`` with the same result where a folder is set (see the module docstring).
    ``kwargs`` are static; ``compiler_options``: XLA's options for compiling the stored program,
    as ``program`` has them; ``always``: run the exported program with no folder too (kept in
    this process), so that every process compiles the same program."""
    if _folder is None and not always:
        return program(*args, **kwargs)
    dyn, static = eqx.partition(args, eqx.is_array)
    leaves, treedef = jax.tree_util.tree_flatten(dyn)
    if any(isinstance(x, jax.core.Tracer) for x in leaves):
        return program(*args, **kwargs)
    key = _key(name, treedef, static, leaves, kwargs)
    if key is None:
        return program(*args, **kwargs)
    path = None if _folder is None else _folder / f"{_prefix(name)}{key[:32]}.jaxexport"
    entry = _programs.get(key)
    if entry is None and path is not None:
        entry = _load(path, compiler_options)
    if entry is None:
        entry = _export(fn, treedef, static, leaves, kwargs, compiler_options)
        if entry is None:
            return program(*args, **kwargs)
    call, out_tree, exported = entry
    if path is not None and exported is not None and not path.exists():
        _keep(name, path, exported, out_tree)  # traced in this process: kept for the next
    _programs[key] = entry
    try:
        out = call(*leaves)
    except Exception:  # refused (another device, a layout): the ordinary program decides
        return program(*args, **kwargs)
    return jax.tree_util.tree_unflatten(out_tree, out)
