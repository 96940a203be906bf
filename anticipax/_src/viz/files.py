"""Response archives on disk, as scenes to draw."""

from __future__ import annotations

import os
from pathlib import Path

from ..respond import load_response
from .scene import Scene, make_scene


def response_files(paths) -> list[Path]:
    """The response archives named by ``paths``: files as given, folders for every ``*.npz`` in
    them (sorted by name).

    Arguments:
        paths: archive files and folders of them.

    Returns:
        The archives' paths, a list.
    """
    out = []
    for p in map(Path, paths):
        if p.is_dir():
            found = sorted(p.glob("*.npz"))
            if not found:
                raise ValueError(f"{p}: no response archives (*.npz) in this folder")
            out += found
        elif p.exists():
            out.append(p)
        else:
            raise FileNotFoundError(f"{p}: no such file or folder")
    return out


def scenes_from_files(paths) -> list[Scene]:
    """One scene per response archive (see :func:`response_files`); each archive must carry the
    character it was made with (``Response.save(path, character, clip)``, as the command line
    writes them).

    Arguments:
        paths: archive files and folders of them.

    Returns:
        One :class:`Scene` per archive.
    """
    scenes = []
    for p in response_files(paths):
        response, character, clip = load_response(p, with_context=True)
        if character is None:
            raise ValueError(f"{p}: saved without its character; write it with Response.save(path, character, clip)")
        scenes.append(make_scene(character, response, clip, label=os.path.splitext(p.name)[0]))
    return scenes
