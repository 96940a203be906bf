"""The ``[clip]`` table of a configuration file (generation, tuning): an embedded clip or a BVH
file with its rig, read and checked, and loaded."""

from __future__ import annotations

import os

from ..data import load_default
from ..dynamics.library import MotionLibrary, embedded_clip
from ..motion import cycle
from .bvh import load_bvh, read_rig_mapping
from .config import ConfigError, Table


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
                rig = read_rig_mapping(c["rig"])
            except ValueError as e:
                raise ConfigError(f"{path} [clip] rig: {e}") from None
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


def load_library(items, character, clip, where: str, *, embedded: bool, rig=None, body_mass_kg: float = 70.0,
                 own: str = "with a BVH clip", base: str | None = None) -> MotionLibrary:
    """The :class:`~anticipax.MotionLibrary` of ``clip`` (named "clip") and ``items``: embedded
    humanoid3d clip names (where ``embedded``: the clip is the embedded character's) or BVH files
    of the clip's skeleton (relative to ``base``), at the clip's frame time. Errors start with
    ``where`` (the option or the configuration key) and name the item."""
    clips = {"clip": clip}
    for item in items:
        if not item:
            raise ValueError(f"{where} {','.join(items)!r}: an empty name; give clip names or BVH files")
        if item.lower().endswith(".bvh"):
            path = item if base is None or os.path.isabs(item) else os.path.join(base, item)
            if not os.path.exists(path):
                raise FileNotFoundError(f"{where} {item}: no such file")
            other, m = load_bvh(path, rig=rig, body_mass_kg=body_mass_kg)
            if other.skeleton.names != character.skeleton.names:
                raise ValueError(f"{where} {item}: its skeleton ({other.skeleton.num_joints} joints) is not the "
                                 f"clip's ({character.skeleton.num_joints} joints); a library holds clips of one skeleton")
            name = os.path.basename(item)
        elif not embedded:
            raise ValueError(f"{where} {item}: {own}, give BVH files of its skeleton (the embedded clips "
                             "animate the humanoid3d character)")
        else:
            try:
                m, name = embedded_clip(item), item
            except ValueError as e:
                raise ValueError(f"{where}: {e}") from None
        if name in clips:
            raise ValueError(f"{where} {item}: named twice")
        clips[name] = m
    return MotionLibrary.from_clips(character, clips, frame_time_s=clip.frame_time_s)
