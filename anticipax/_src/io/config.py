"""Configuration files (TOML or JSON, by extension): read them, and check their values with
errors that name the file, the table and the key.

A value is either a number or a range ``[lo, hi]`` (``lo <= hi``; a number is the range ``[x, x]``).
"""

from __future__ import annotations

import json
import math
import os
import tomllib

__all__ = ["ConfigError", "read_config", "Table"]


class ConfigError(ValueError):
    """A configuration that cannot be used: the message names the file, the key and what was
    expected."""


def read_config(path) -> dict:
    """The contents of a ``.toml`` or ``.json`` file as a dict (errors name the file and line).

    Arguments:
        path: the ``.toml`` or ``.json`` file.

    Returns:
        The document, a dict.
    """
    path = os.fspath(path)
    ext = os.path.splitext(path)[1].lower()
    if ext not in (".toml", ".json"):
        raise ConfigError(f"{path}: a configuration is a .toml or .json file")
    try:
        with open(path, "rb") as f:
            raw = f.read()
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except OSError as e:
        raise ConfigError(f"{path}: cannot read it ({e.strerror})") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not UTF-8 text") from None
    if ext == ".toml":
        try:
            doc = tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"{path}: not valid TOML: {e}") from None
        except RecursionError:
            raise ConfigError(f"{path}: nested too deeply to be a configuration") from None
    else:
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as e:
            raise ConfigError(f"{path}: not valid JSON: line {e.lineno}: {e.msg}") from None
        except RecursionError:
            raise ConfigError(f"{path}: nested too deeply to be a configuration") from None
        if not isinstance(doc, dict):
            raise ConfigError(f"{path}: the JSON must be an object of keys, not a {type(doc).__name__}")
    return doc


class Table:
    """One table of a configuration (``where`` names it in errors: ``gen.toml [threat]``), read
    key by key; :meth:`finish` rejects keys nobody asked for."""

    def __init__(self, doc, where: str, allowed=None, file: str | None = None):
        if not isinstance(doc, dict):
            raise ConfigError(f"{where}: expected a table of keys; got {doc!r}")
        self.doc, self.where, self.used = doc, where, set()
        self.allowed, self.file = allowed, file or where

    def has(self, key) -> bool:
        return key in self.doc

    def _get(self, key, default):
        self.used.add(key)
        return self.doc.get(key, default)

    def error(self, key, expected, value) -> ConfigError:
        return ConfigError(f"{self.where} {key}: expected {expected}; got {value!r}")

    def number(self, key, default, *, minimum=None, maximum=None, above=None, integer=False):
        v = self._get(key, default)
        kind = "an integer" if integer else "a number"
        bounds = _bounds(minimum, maximum, above)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or (integer and not isinstance(v, int)):
            raise self.error(key, kind + bounds, v)
        if not _within(v, minimum, maximum, above):
            raise self.error(key, kind + bounds, v)
        return int(v) if integer else float(v)

    def boolean(self, key, default) -> bool:
        v = self._get(key, default)
        if not isinstance(v, bool):
            raise self.error(key, "true or false", v)
        return v

    def string(self, key, default=None):
        v = self._get(key, default)
        if v is not None and not isinstance(v, str):
            raise self.error(key, "a string", v)
        return v

    def strings(self, key, default=None):
        """A list of strings (a single string is a list of one)."""
        v = self._get(key, default)
        if v is None:
            return None
        items = [v] if isinstance(v, str) else v
        if not (isinstance(items, list) and all(isinstance(x, str) for x in items)):
            raise self.error(key, "a string or a list of strings", v)
        return list(items)

    def tables(self, key) -> list["Table"]:
        """An array of tables (``[[key]]``), each as a Table (``where`` numbers them from 1)."""
        self.used.add(key)
        v = self.doc.get(key, [])
        if not (isinstance(v, list) and all(isinstance(x, dict) for x in v)):
            raise self.error(key, f"an array of tables ([[{key}]])", v)
        return [Table(x, f"{self.file} [[{key}]] {i + 1}", file=self.file) for i, x in enumerate(v)]

    def range(self, key, default, *, minimum=None, maximum=None, above=None) -> tuple[float, float]:
        """``[lo, hi]`` with ``lo <= hi`` (a single number is ``[x, x]``), each within bounds."""
        v = self._get(key, default)
        expected = "a number or a range [lo, hi] of numbers" + _bounds(minimum, maximum, above)
        pair = [v, v] if isinstance(v, (int, float)) and not isinstance(v, bool) else v
        if not (isinstance(pair, (list, tuple)) and len(pair) == 2
                and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in pair)):
            raise self.error(key, expected, v)
        lo, hi = float(pair[0]), float(pair[1])
        if not (_within(lo, minimum, maximum, above) and _within(hi, minimum, maximum, above)):
            raise self.error(key, expected, v)
        if lo > hi:
            raise self.error(key, "a range [lo, hi] with lo <= hi (this one is empty)", v)
        return lo, hi

    def table(self, key) -> "Table":
        self.used.add(key)
        return Table(self.doc.get(key, {}), f"{self.file} [{key}]", file=self.file)

    def finish(self) -> None:
        unknown = sorted(set(self.doc) - self.used - set(self.allowed or ()))
        if unknown:
            known = ", ".join(sorted(self.used | set(self.allowed or ())))
            raise ConfigError(f"{self.where}: unknown key {unknown[0]!r} (known keys: {known})")


def _within(v, minimum, maximum, above) -> bool:
    return (math.isfinite(v) and (minimum is None or v >= minimum) and (maximum is None or v <= maximum)
            and (above is None or v > above))


def _bounds(minimum, maximum, above) -> str:
    parts = []
    if above is not None:
        parts.append(f"> {above:g}")
    if minimum is not None:
        parts.append(f">= {minimum:g}")
    if maximum is not None:
        parts.append(f"<= {maximum:g}")
    return (" " + " and ".join(parts)) if parts else ""
