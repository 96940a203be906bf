"""The embedded default: DeepMimic ``humanoid3d`` and its clips, read from the installed
``pybullet`` wheel's ``pybullet_data`` folder (zlib licence) at run time."""

from __future__ import annotations

import functools
import os

from .character import Character
from .io.deepmimic import load_deepmimic_motion, load_humanoid_urdf
from .motion import Motion

__all__ = ["pybullet_data_path", "default_clips", "load_default"]


def pybullet_data_path() -> str:
    """The ``pybullet_data`` folder of the installed pybullet (without loading the engine)."""
    try:
        import pybullet_data
    except ImportError:  # pragma: no cover - pybullet is a hard dependency
        raise RuntimeError("the default character needs the pybullet package: pip install pybullet") from None
    return pybullet_data.getDataPath()


def default_clips() -> tuple[str, ...]:
    """Names of the humanoid3d clips shipped in pybullet_data (``walk``, ``run``, ``punch`` ...).

    Returns:
        The clip names, a tuple of strings.
    """
    folder = os.path.join(pybullet_data_path(), "data", "motions")
    return tuple(sorted(f[len("humanoid3d_"):-4] for f in os.listdir(folder)
                        if f.startswith("humanoid3d_") and f.endswith(".txt")))


@functools.lru_cache(maxsize=1)
def _default_character() -> Character:
    return load_humanoid_urdf(os.path.join(pybullet_data_path(), "humanoid", "humanoid.urdf"))


def load_default(clip: str = "walk") -> tuple[Character, Motion]:
    """The DeepMimic humanoid3d character (45 kg) and one of its clips (default ``walk``).

    Arguments:
        clip: the name of an embedded humanoid3d clip (:func:`~anticipax.default_clips` lists them).

    Returns:
        ``(character, motion)``: the DeepMimic humanoid3d character and the clip.
    """
    clips = default_clips()
    if clip not in clips:
        raise ValueError(f"no humanoid3d clip named {clip!r}; pybullet_data has {', '.join(clips)}")
    character = _default_character()
    path = os.path.join(pybullet_data_path(), "data", "motions", f"humanoid3d_{clip}.txt")
    return character, load_deepmimic_motion(path, character)
