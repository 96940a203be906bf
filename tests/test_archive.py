"""Archives: written by anticipax 0.1 (before the implementation moved to ``anticipax._src``,
class paths such as ``anticipax.rules:RuleParams``) they still load into today's classes; the
class table is complete and closed to anything else."""

import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import anticipax as ax
from anticipax.io import load_tree, save_tree

OLD = pathlib.Path(__file__).parent / "data" / "response-0.1.0.npz"


def test_an_archive_from_before_the_move_loads_into_todays_classes(tmp_path):
    """``tests/data/response-0.1.0.npz`` was written by anticipax 0.1 (commit 4fa51ed): a response
    of the humanoid3d walk to a ball at the head, with its character and clip. It loads, its
    classes are today's, and its character and clip respond again to the same threat with the
    same key poses (1e-5 in float32, but for the lifted leg's recoil, which has changed)."""
    with np.load(OLD, allow_pickle=False) as z:
        tree = str(z["__tree__"])
    assert '"anticipax.rules:RuleParams"' in tree and '"anticipax.respond:Response"' in tree  # the old paths
    r, character, clip = ax.load_response(OLD, with_context=True)
    assert isinstance(r, ax.Response) and isinstance(r.params, ax.RuleParams) and isinstance(r.motion, ax.Motion)
    assert isinstance(character, ax.Character) and isinstance(character.rig, ax.Rig)
    assert isinstance(clip, ax.Motion) and r.motion.num_frames == clip.num_frames
    # the old archive kept the stature as a static number; it loads as an array
    assert abs(float(character.body.stature_m) - 1.619) < 1e-3
    f64 = lambda tree: jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64)
                                              if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating) else x, tree)
    character, clip, threat = f64(character), f64(clip), f64(r.threat)
    a = ax.anticipate(character, ax.halt(character, clip, threat.appear_time_s, ax.RuleParams().plant_lookahead_s), threat)
    d = np.abs(np.abs(np.sum(np.asarray(a.sustained.rotations) * np.asarray(r.anticipation.sustained.rotations), -1)) - 1)
    # since the recoil measures a lifted foot from the lower foot (c2941e8), not from y = 0, the
    # lifted leg's recoil differs by about 1e-3 (two joints); everything else is as written
    assert np.sort(d)[-3] < 1e-5 and d.max() < 2e-3, np.sort(d)[-3:]
    # written again, it names its classes by their stable names
    path = tmp_path / "again.npz"
    r.save(path, character, clip)
    with np.load(path, allow_pickle=False) as z:
        classes = set(__import__("re").findall(r'"class": "([^"]+)"', str(z["__tree__"])))
    assert classes and all(c.startswith("anticipax:") for c in classes), classes


def test_the_class_table_is_complete_and_closed(tmp_path):
    from anticipax._src.io.archive import CLASSES, _class

    for name in CLASSES:
        assert _class("t", f"anticipax:{name}").__name__ == name
    # anything else is refused, by name or by module
    np.savez(tmp_path / "evil.npz", __tree__=np.asarray(json.dumps(
        {"format": "anticipax-archive/1", "kind": "response", "tree": {"class": "os:system", "fields": {}, "static": {}},
         "extras": {}})))
    with pytest.raises(ax.ArchiveError, match="not one of anticipax's archive classes"):
        ax.load_response(tmp_path / "evil.npz")
    with pytest.raises(TypeError, match="cannot be archived"):
        save_tree(tmp_path / "x.npz", ax.Sampler(), kind="x")
    assert load_tree is not None
