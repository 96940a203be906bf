"""Generation configuration files (TOML or JSON): the sampler, the clip and the run."""

from __future__ import annotations

import dataclasses
import os

from .clips import load_clip, load_library, read_clip_table
from .config import ConfigError, Table, read_config
from ..sampler import Sampler
from ..dataset.program import DEFAULT_LANES


@dataclasses.dataclass(frozen=True)
class GenerateConfig:
    """A generation configuration file: the sampler, the clip (``[clip]``: ``name`` of an
    embedded humanoid3d clip or ``bvh`` path relative to the file, with ``rig``, ``body_mass_kg``,
    ``duration_s``) and the run (``n``, ``shard_size``, ``chunk_size``, ``lanes``, ``startle``,
    ``window_s``, ``simulate``, and with it ``library``: the clips to return to after the impact,
    embedded clip names or BVH files relative to the file)."""

    path: str
    sampler: Sampler
    clip: dict
    n: int | None
    shard_size: int
    chunk_size: int | None
    lanes: int
    startle: bool
    window_s: float | None
    simulate: bool = False
    library: tuple[str, ...] = ()

    def load_clip(self):
        """``(character, clip)``: the embedded clip repeated to cover the latest appearance and
        the window (or to ``duration_s``), or the BVH file."""
        return load_clip(self.clip, self.path, self.sampler.appear_s[1] + (self.window_s or self.sampler.window_s()) + 0.5)

    def load_library(self, character, clip):
        """The :class:`~anticipax.MotionLibrary` of a simulated run (the clip and ``library``), or
        None without ``simulate``."""
        if not self.simulate:
            return None
        try:
            return load_library(list(self.library), character, clip, f"{self.path} library",
                                embedded=not self.clip.get("bvh"), rig=self.clip.get("rig"),
                                body_mass_kg=self.clip["body_mass_kg"], own="with [clip] bvh",
                                base=os.path.dirname(os.path.abspath(self.path)))
        except (ValueError, FileNotFoundError) as e:
            raise ConfigError(str(e)) from None


#: Where the embedded default configuration is documented (``anticipax generate`` without --config).
DEFAULT_CONFIG_DOC = "the embedded default: humanoid3d walk, the default sampler (docs/guide/datasets.md)"


def read_generate_config(path=None, *, seed: int | None = None) -> GenerateConfig:
    """Read a generation configuration (TOML or JSON; see :class:`GenerateConfig` and
    :mod:`anticipax.sampler`); with no ``path``, the embedded default (every key at its
    documented default: the humanoid3d walk, threats from the default sampler). ``seed``
    overrides the file's. Every error names the file, the table and the key.

    Arguments:
        path: the ``.toml`` or ``.json`` file, or None for the embedded default.
        seed: the sampler's seed, over the file's.

    Returns:
        A :class:`GenerateConfig`.
    """
    if path is None:
        doc, path = {}, DEFAULT_CONFIG_DOC
    else:
        path = os.fspath(path)
        doc = read_config(path)
    if seed is not None:
        doc = dict(doc, seed=seed)
    sampler = Sampler.from_dict(doc, path)
    top = Table(doc, path, allowed=("seed", "threat", "params"))
    n = top.number("n", None, minimum=1, integer=True) if top.has("n") else None
    shard_size = top.number("shard_size", 1024, minimum=1, integer=True)
    lanes = top.number("lanes", DEFAULT_LANES, minimum=1, integer=True)
    chunk = top.number("chunk_size", None, minimum=1, integer=True) if top.has("chunk_size") else None
    startle = top.boolean("startle", True)
    window_s = top.number("window_s", None, above=0.0) if top.has("window_s") else None
    simulate = top.boolean("simulate", False)
    library = top.strings("library", []) if top.has("library") else []
    if library and not simulate:
        raise ConfigError(f"{path} library: the clips to return to after the impact need simulate = true")
    clip = read_clip_table(top, path)
    top.finish()
    if shard_size % lanes:
        raise ConfigError(f"{path} shard_size: expected a multiple of lanes ({lanes}); got {shard_size}")
    return GenerateConfig(path, sampler, clip, n, shard_size, chunk, lanes, startle, window_s, simulate, tuple(library))
