"""The browser viewer: one standalone HTML page, drawn in 3-D by three.js (the package's pinned
bundle, ``vendor/three.min.js``, built by ``tools/three/build.sh``), its scripts and style inlined and its
data as JSON: nothing is fetched, so it works offline and can be mailed or archived with the
responses."""

from __future__ import annotations

import html
import json
import math
from importlib import resources

import numpy as np

from ..io.archive import write_text
from .scene import Scene

__all__ = ["scene_json", "viewer_html", "write_viewer"]

#: the metrics shown under each panel: (key, label, scale, unit, digits)
_SHOWN = (("min_margin_m", "min margin", 100.0, "cm", 1), ("foot_skate_cm", "skate", 1.0, "cm", 2),
          ("face_away_deg", "face away", 1.0, "°", 0), ("peak_angular_velocity_rps", "peak ω", 1.0, "rad/s", 1),
          ("converged_fraction", "converged", 100.0, "%", 0))
_LEGEND = (("startle", "#e0a100"), ("sustained", "#2f7ed8"), ("contact", "#d62728"), ("hold", "#9467bd"),
           ("recovery", "#2ca02c"), ("appearance", "#6c757d"))


def _round(a, digits=4):
    """Numbers for JSON: rounded (0.1 mm), NaN as null."""
    a = np.round(np.asarray(a, float), digits)
    return [None if not math.isfinite(x) else x for x in a.ravel().tolist()]


def _summary(scene: Scene) -> str:
    if not scene.hit:
        return "the object misses: the clip plays on"
    parts = []
    for key, label, scale, unit, digits in _SHOWN:
        v = scene.metrics.get(key)
        if isinstance(v, (int, float)) and math.isfinite(v):
            parts.append(f"{label} {v * scale:.{digits}f} {unit}")
    return " · ".join(parts)


def _ghost(scene: Scene) -> dict:
    """The clip's capsules for the frames ``[ghost_from, ghost_to)`` where they are apart from the
    response's by more than 1 mm (elsewhere the ghost would hide inside the body: not sent)."""
    if scene.ghost is None:
        return {"ghost": None, "ghost_from": 0, "ghost_to": 0}
    apart = np.flatnonzero(np.max(np.abs(scene.ghost - scene.capsules), axis=(1, 2, 3)) > 1e-3)
    if apart.size == 0:
        return {"ghost": None, "ghost_from": 0, "ghost_to": 0}
    a, b = int(apart[0]), int(apart[-1]) + 1
    return {"ghost": _round(scene.ghost[a:b]), "ghost_from": a, "ghost_to": b}


def scene_json(scene: Scene) -> dict:
    """What the page needs of one scene, as JSON-ready Python values (flat arrays, row-major).

    Arguments:
        scene: a :class:`Scene`.

    Returns:
        A dict of JSON-ready values.
    """
    T = scene.num_frames
    after = np.flatnonzero(scene.after_contact)
    ball = [[round(float(x), 4) for x in b] if np.all(np.isfinite(b)) else None for b in scene.ball]
    k = scene.impact_frame if scene.impact_frame is not None else T // 2
    stature = scene.stature_m
    return {
        "label": scene.label, "character": scene.character, "T": T,
        "dt": float(scene.times_s[1] - scene.times_s[0]) if T > 1 else 1 / 30,
        "pelvis": scene.pelvis, "parents": [int(p) for p in scene.parents], "end_parents": [int(p) for p in scene.end_parents],
        "bone_drawn": [bool(d) for d in scene.bone_drawn], "end_drawn": [bool(d) for d in scene.end_drawn],
        "joints": _round(scene.joints), "end_sites": _round(scene.end_sites), "capsules": _round(scene.capsules),
        "radii": _round(scene.radii), **_ghost(scene), "sides": [int(s) for s in scene.sides], "ball": ball,
        "ball_radius": round(scene.ball_radius, 4), "after_contact_frame": int(after[0]) if after.size else None,
        "com": _round(scene.com), "hulls": [_round(h) for h in scene.hulls], "margin": _round(scene.margin_m),
        "floor": round(scene.floor_m, 4), "stature": round(stature, 4),
        "target": [round(float(scene.joints[k, scene.pelvis, 0]), 4), round(scene.floor_m + 0.5 * stature, 4),
                   round(float(scene.joints[k, scene.pelvis, 2]), 4)],
        "phases": [{"name": p.name, "start": p.start_s, "end": p.end_s} for p in scene.phases],
        "hit": scene.hit, "summary": _summary(scene),
    }


def _asset(name: str) -> str:
    return resources.files("anticipax._src.viz").joinpath(name).read_text(encoding="utf-8")


def viewer_html(scenes: list[Scene], title: str = "anticipax", per_page: int = 3, start_s: float = 0.0) -> str:
    """The standalone page for ``scenes``, ``per_page`` side by side (a pager steps through the
    rest), starting at clip time ``start_s``.

    Arguments:
        scenes: the scenes to show.
        title: the page's title.
        per_page: scenes side by side.
        start_s: the clip time to start at, seconds.

    Returns:
        The page's HTML text (script and style inlined).
    """
    if not scenes:
        raise ValueError("viewer: no responses to show")
    if int(per_page) < 1:
        raise ValueError(f"viewer: per_page must be at least 1 (got {per_page})")
    data = {"scenes": [scene_json(s) for s in scenes], "per_page": int(per_page), "start_s": float(start_s)}
    payload = json.dumps(data, allow_nan=False, separators=(",", ":")).replace("</", "<\\/")
    legend = "".join(f'<span style="background:{c}"></span>{n}' for n, c in _LEGEND)
    chars = sorted({s.character for s in scenes})
    sub = f"{len(scenes)} response{'s' if len(scenes) != 1 else ''} · {', '.join(chars)}"
    return f"""<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>{html.escape(title)}</title>
<style>
{_asset("viewer.css")}
</style>
</head>
<body>
<header><h1>{html.escape(title)}</h1><span class="sub">{html.escape(sub)}</span>
<span class="sub hint">drag to orbit · wheel to zoom · space to play · arrows to step</span></header>
<div id="panels"></div>
<div id="controls">
<button id="play" type="button">Play</button>
<input id="scrub" type="range" min="0" max="1" step="0.001" value="0" aria-label="time">
<span id="clock"></span>
<label>speed <select id="speed"><option value="0.25">¼×</option><option value="0.5">½×</option>
<option value="1" selected>1×</option></select></label>
<label><input id="loop" type="checkbox" checked> loop</label>
<label title="the clip as it was, without the response"><input id="ghost" type="checkbox" checked> clip ghost</label>
<label title="the camera follows the pelvis, or stays where the impact is"><input id="follow" type="checkbox" checked> follow</label>
</div>
<canvas id="timeline" height="34"></canvas>
<div id="legend">phases:{legend}<span style="background:#111;border-radius:5px"></span>projected COM
<span style="background:rgba(44,160,44,0.4)"></span>support polygon
<span style="background:rgba(138,147,160,0.5)"></span>the clip (ghost)</div>
<div id="pager"><button id="prev" type="button">◀ previous</button> <span id="page"></span>
<button id="next" type="button">next ▶</button></div>
<script id="anticipax-data" type="application/json">{payload}</script>
<script>
{_asset("vendor/three.min.js")}
</script>
<script>
{_asset("viewer.js")}
</script>
</body>
</html>
"""


def write_viewer(path, scenes: list[Scene], **kwargs) -> str:
    """Write :func:`viewer_html` to ``path`` (atomically) and return the path.

    Arguments:
        path: the HTML file to write.
        scenes: the scenes to show.
        **kwargs: keyword arguments of :func:`viewer_html`.

    Returns:
        The path written.
    """
    return write_text(path, viewer_html(scenes, **kwargs))
