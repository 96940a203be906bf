"""Rule parameters as JSON: what :func:`anticipax.tune` saves and ``anticipax respond --params``
reads.

The file is one object::

    {"format": "anticipax-rule-params/1",
     "params": {"lookahead_s": 1.5, ..., "step_height_m": 0.06},
     "tuning": {...}}

``params`` holds every :class:`~anticipax.RuleParams` field by name (a file may leave fields out:
they take their defaults); ``tuning``, optional, says how they were found (objective, loss,
steps). Reading checks every name and value and says which one is wrong.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os

from ..params import RuleParams
from .archive import write_bytes

__all__ = ["save_params", "load_params", "params_to_dict", "params_from_dict", "PARAMS_FORMAT"]

PARAMS_FORMAT = "anticipax-rule-params/1"


def params_to_dict(params) -> dict:
    """``{field: float}`` of a RuleParams (one set, not a batch)."""
    out = {}
    for f in dataclasses.fields(params):
        v = getattr(params, f.name)
        try:
            out[f.name] = float(v)
        except TypeError:
            raise ValueError(f"params {f.name}: one value expected (this RuleParams is batched)") from None
    return out


def params_from_dict(doc, where: str = "params"):
    """A RuleParams from ``{field: number}`` (fields left out keep their defaults); errors name
    ``where`` and the field."""
    if not isinstance(doc, dict):
        raise ValueError(f"{where}: expected an object of RuleParams fields; got {type(doc).__name__}")
    names = [f.name for f in dataclasses.fields(RuleParams)]
    values = {}
    for key, v in doc.items():
        if key not in names:
            raise ValueError(f"{where}: unknown RuleParams field {key!r} (known: {', '.join(names)})")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ValueError(f"{where} {key}: expected a finite number; got {v!r}")
        values[key] = float(v)
    try:
        return RuleParams(**values)
    except ValueError as e:  # a field outside its physical bounds
        raise ValueError(f"{where}: {e}") from None


def save_params(path, params, **tuning) -> None:
    """Write ``params`` (a RuleParams) as JSON, with ``tuning`` (JSON-able facts: objective, loss,
    steps) beside them. The file is written whole or not at all.

    Arguments:
        path: the JSON file to write.
        params: the :class:`~anticipax.RuleParams`.
        **tuning: facts to store beside them.

    Returns:
        None.
    """
    doc = {"format": PARAMS_FORMAT, "params": params_to_dict(params)}
    if tuning:
        doc["tuning"] = tuning
    write_bytes(path, (json.dumps(doc, indent=2, allow_nan=False) + "\n").encode())


def load_params(path):
    """The RuleParams in a file written by :func:`save_params` (or a bare object of fields).

    Arguments:
        path: the JSON file.

    Returns:
        The :class:`~anticipax.RuleParams`.
    """
    path = os.fspath(path)
    try:
        with open(path, "rb") as f:
            doc = json.loads(f.read().decode("utf-8"))
    except FileNotFoundError:
        raise ValueError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: cannot read it ({e})") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON: line {e.lineno}: {e.msg}") from None
    except RecursionError:
        raise ValueError(f"{path}: nested too deeply to be a parameter file") from None
    if isinstance(doc, dict) and "format" in doc:
        if doc["format"] != PARAMS_FORMAT:
            raise ValueError(f"{path}: format {doc['format']!r}, expected {PARAMS_FORMAT!r}")
        if "params" not in doc:
            raise ValueError(f"{path}: no \"params\" object")
        doc = doc["params"]
    return params_from_dict(doc, f"{path} params")
