"""Response archives and dataset samples on disk, as scenes to draw."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from ..dataset.layout import HEADER
from ..metrics import Metrics
from ..respond import load_response
from ..threat import Threat
from ..timeline import Timeline
from .scene import Scene, make_scene, motion_scene, played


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
    """One scene per response archive (see :func:`response_files`), labelled with its file's name
    (and its folder's, where two have the same name); each archive must carry the
    character it was made with (``Response.save(path, character, clip)``, as the command line
    writes them).

    Arguments:
        paths: archive files and folders of them.

    Returns:
        One :class:`Scene` per archive.
    """
    files = response_files(paths)
    stems = [p.stem for p in files]
    scenes = []
    for p, stem in zip(files, stems):
        response, character, clip = load_response(p, with_context=True)
        if character is None:
            raise ValueError(f"{p}: saved without its character; write it with Response.save(path, character, clip)")
        label = stem if stems.count(stem) == 1 else f"{p.parent.name}/{stem}"  # two folders' response.npz
        scenes.append(make_scene(character, response, clip, label=label))
    return scenes


def is_dataset(path) -> bool:
    """Whether ``path`` is a dataset folder (it holds a dataset header)."""
    return Path(path, HEADER).is_file()


def _module(cls, sample: dict, prefix: str):
    """``cls`` (a Threat, Timeline or Metrics) from a shard's ``prefix/field`` arrays, in field order."""
    return cls(*(sample[f"{prefix}/{f.name}"] for f in dataclasses.fields(cls)))


def dataset_scenes(dataset, indices) -> list[Scene]:
    """One scene per dataset sample: the whole motion rebuilt from its shard and the dataset's
    clip (:meth:`~anticipax.Dataset.motion`), with the threat, timeline and metrics the shard kept.

    Arguments:
        dataset: a :class:`~anticipax.Dataset` (:func:`~anticipax.load_dataset`).
        indices: the samples' indices in the dataset.

    Returns:
        One :class:`Scene` per sample, labelled ``sample <index>``.
    """
    character, clip = dataset.character, dataset.clip
    scenes = []
    for i in indices:
        s = dataset.sample(i)
        tl = _module(Timeline, s, "timeline")
        # compared frame by frame with the clip as the response plays it (resumed after its return)
        clip_s = played(clip, tl.end_s, s.get("resume_delay_s", 0.0), s["root_shift_m"])
        scenes.append(motion_scene(character, dataset.motion(i), _module(Threat, s, "threat"), tl,
                                   s["window_start"], s["planted"], _module(Metrics, s, "metrics"), clip=clip_s,
                                   label=f"sample {int(i)}"))
    return scenes
