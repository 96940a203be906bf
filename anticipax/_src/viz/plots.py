"""Pictures of responses as PNG files (matplotlib, no display needed).

- :func:`filmstrip`: key frames side by side, as in the seed's Figure 1: clip frames blue,
  interpolated frames grey, the pose at impact orange, the object where it is at each.
- :func:`balance_plot`: the projected COM and the support polygon from above, and the balance
  margin over time with the phases.
- :func:`offsets_plot`: each joint's rotation away from the clip over time.
- :func:`metrics_plot`: distributions of the metrics over many responses.
- :func:`tuning_plot`: the loss and the objective's terms over a tuning run.
"""

from __future__ import annotations

import io
import math
import os

import numpy as np

from ..io.archive import write_bytes
from ..objectives import TERMS
from ..rig import helper_joints
from .scene import Scene

__all__ = ["filmstrip", "balance_plot", "offsets_plot", "metrics_plot", "plot_response", "tuning_plot",
           "PHASE_COLOURS"]

#: the seed's Figure 1: motion capture frames, interpolated frames, the pose at impact
KEY_COLOURS = ("#2f6fd0", "#8a8f98", "#f07f19")
PHASE_COLOURS = {"startle": "#e0a100", "sustained": "#2f7ed8", "hold": "#9467bd", "recovery": "#2ca02c"}


def _figure(w, h):
    from matplotlib.figure import Figure

    return Figure(figsize=(w, h), dpi=110, layout="constrained")


def _save(fig, path) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    write_bytes(path, buf.getvalue())
    return os.fspath(path)


def _shade_phases(ax, scene: Scene) -> None:
    for ph in scene.phases:
        if ph.end_s > ph.start_s and ph.name in PHASE_COLOURS:
            ax.axvspan(ph.start_s, ph.end_s, color=PHASE_COLOURS[ph.name], alpha=0.15, lw=0, label=ph.name)
        elif ph.end_s == ph.start_s:
            ax.axvline(ph.start_s, color="#d62728" if ph.name == "contact" else "#6c757d", lw=1, ls="--")


def _key_frames(scene: Scene, n: int = 9) -> list[int]:
    """Frames to show: clip frames before the response, interpolated frames through it (the
    impact among them) and clip frames after it."""
    T = scene.num_frames
    inside = np.flatnonzero(scene.key > 0)
    if inside.size == 0:
        return sorted(set(np.linspace(0, T - 1, n).round().astype(int).tolist()))
    a, b = inside[0], inside[-1]
    impact = scene.impact_frame
    span = max(b - a, 1)
    before = [max(0, a - round(span * 0.25)), a - 1] if a > 0 else []
    after = [min(T - 1, b + 1), min(T - 1, b + round(span * 0.25))] if b < T - 1 else []
    mid = np.linspace(a, b, n - len(before) - len(after)).round().astype(int).tolist()
    frames = sorted({f for f in before + mid + after if 0 <= f < T} | ({impact} if impact is not None else set()))
    return frames


def _view_axes(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """A three-quarter view: horizontal screen axis in the ground plane, 35 degrees off the
    character's left-right axis at the first frame of the response."""
    k = int(np.flatnonzero(scene.key > 0)[0]) if np.any(scene.key > 0) else 0
    left = next((c for c in range(len(scene.sides)) if scene.sides[c] == 0), None)
    right = next((c for c in range(len(scene.sides)) if scene.sides[c] == 1), None)
    if left is None or right is None:
        lr = np.array([1.0, 0.0, 0.0])
    else:
        lr = scene.capsules[k, right, 0] - scene.capsules[k, left, 0]
        lr[1] = 0.0
        lr = lr / (np.linalg.norm(lr) or 1.0)
    fwd = np.cross(np.array([0.0, 1.0, 0.0]), lr)
    a = math.radians(35.0)
    return math.cos(a) * lr + math.sin(a) * fwd, np.array([0.0, 1.0, 0.0])


def filmstrip(scene: Scene, path, frames: list[int] | None = None) -> str:
    """Key frames of the response side by side (Figure 1 of the seed), written to ``path``.

    Arguments:
        scene: a :class:`Scene` (:func:`make_scene`).
        path: the PNG file to write.
        frames: the frames to draw (default: key frames of the response).

    Returns:
        The path written.
    """
    frames = _key_frames(scene) if frames is None else list(frames)
    h_axis, v_axis = _view_axes(scene)
    stature = scene.stature_m
    gap = 0.75 * stature
    from matplotlib.collections import LineCollection

    fig = _figure(1.25 * len(frames) + 1.0, 3.4)
    ax = fig.add_subplot()
    on_screen = lambda x0, pts: np.stack([x0 + pts @ h_axis, pts @ v_axis - scene.floor_m], -1)
    widths = np.maximum(1.5, 130 * np.asarray(scene.radii) / stature)
    bones = np.flatnonzero(scene.bone_drawn)
    for i, f in enumerate(frames):
        colour = KEY_COLOURS[int(scene.key[f])]
        x0 = i * gap - scene.joints[f, scene.pelvis] @ h_axis
        # one collection per frame's capsules and one for its bones (drawn as the lines were, in
        # order and above the object; an artist per line took most of the figure's time)
        ax.add_collection(LineCollection(on_screen(x0, scene.capsules[f]), colors=colour, linewidths=widths,
                                         capstyle="round", alpha=0.9, zorder=2))
        ax.add_collection(LineCollection(on_screen(x0, scene.joints[f][np.stack([scene.parents[bones], bones], -1)]),
                                         colors="#333", linewidths=0.6, alpha=0.6, zorder=2))
        b = scene.ball[f]
        if np.all(np.isfinite(b)):
            ax.add_patch(_circle((x0 + b @ h_axis, b @ v_axis - scene.floor_m), scene.ball_radius,
                                 alpha=0.35 if scene.after_contact[f] else 0.9))
        ax.text(i * gap, -0.12 * stature, f"{scene.times_s[f]:.2f} s", ha="center", va="top", fontsize=8, color=colour)
    ax.axhline(0.0, color="#999", lw=0.8)
    ax.autoscale_view()
    ax.set_aspect("equal")
    ax.set_axis_off()
    ax.set_title(f"{scene.label}: clip frames (blue), interpolated frames (grey), pose at impact (orange)",
                 fontsize=9)
    return _save(fig, path)


def _circle(xy, r, alpha):
    from matplotlib.patches import Circle

    return Circle(xy, r, color="#c0392b", alpha=alpha, lw=0)


def balance_plot(scene: Scene, path) -> str:
    """The projected COM and support polygons from above, and the margin over time.

    Arguments:
        scene: a :class:`Scene` (:func:`make_scene`).
        path: the PNG file to write.

    Returns:
        The path written.
    """
    fig = _figure(9.0, 3.6)
    top, over = fig.subplots(1, 2, width_ratios=[1, 1.6])
    frames = np.flatnonzero(scene.key > 0)
    if frames.size == 0:
        frames = np.arange(scene.num_frames)
    for f in frames[:: max(1, len(frames) // 12)]:
        h = scene.hulls[f]
        if len(h) >= 3:
            ring = np.vstack([h, h[:1]])
            top.plot(ring[:, 0], ring[:, 1], color="#2ca02c", lw=0.8, alpha=0.5)
    com = scene.com[frames]
    inside = scene.margin_m[frames] >= 0
    top.plot(com[:, 0], com[:, 1], color="#333", lw=1.0)
    top.scatter(com[inside, 0], com[inside, 1], s=6, color="#111", zorder=3, label="COM, inside")
    if np.any(~inside):
        top.scatter(com[~inside, 0], com[~inside, 1], s=8, color="#d62728", zorder=3, label="COM, outside")
    b = scene.ball[frames]
    b = b[np.all(np.isfinite(b), axis=1)]
    if len(b):
        top.plot(b[:, 0], b[:, 2], color="#c0392b", lw=0.8, ls="--", label="object")
    ring = np.vstack([com] + [scene.hulls[f] for f in frames if len(scene.hulls[f])])
    lo, hi = ring.min(axis=0) - 0.25, ring.max(axis=0) + 0.25
    half = 0.5 * float(np.max(hi - lo))
    mid = 0.5 * (lo + hi)
    top.set_xlim(mid[0] - half, mid[0] + half)
    top.set_ylim(mid[1] - half, mid[1] + half)
    top.set_aspect("equal")
    top.set_xlabel("x (m)")
    top.set_ylabel("z (m)")
    top.set_title("from above: support polygons (green) and COM", fontsize=9)
    top.legend(fontsize=7, loc="best")
    _shade_phases(over, scene)
    over.plot(scene.times_s, 100 * scene.margin_m, color="#111", lw=1.2, label="margin")
    over.axhline(0.0, color="#d62728", lw=0.8)
    over.set_xlabel("clip time (s)")
    over.set_ylabel("balance margin (cm)")
    over.set_title("COM inside the support polygon (margin > 0)", fontsize=9)
    over.legend(fontsize=7, loc="lower right", ncol=3)
    fig.suptitle(scene.label, fontsize=10)
    return _save(fig, path)


def offsets_plot(scene: Scene, path, min_deg: float = 0.5) -> str:
    """Each joint's rotation away from the clip (degrees) over time, joints that move more than
    ``min_deg``.

    Arguments:
        scene: a :class:`Scene` (:func:`make_scene`).
        path: the PNG file to write.
        min_deg: leave out joints that move less, degrees.

    Returns:
        The path written.
    """
    if scene.offsets_deg is None:
        raise ValueError("offsets_plot: the scene has no clip to compare with (save the response with its clip)")
    off = scene.offsets_deg
    moved = np.flatnonzero(off.max(axis=0) > min_deg)
    if moved.size == 0:
        moved = np.arange(min(8, off.shape[1]))
    fig = _figure(9.0, 1.2 + 0.16 * len(moved))
    ax = fig.add_subplot()
    t = scene.times_s
    im = ax.imshow(off[:, moved].T, aspect="auto", origin="lower", cmap="magma_r", interpolation="nearest",
                   extent=(t[0], t[-1] + (t[1] - t[0] if len(t) > 1 else 0.0), -0.5, len(moved) - 0.5))
    ax.set_yticks(range(len(moved)), [scene.names[j] for j in moved], fontsize=6)
    for ph in scene.phases:
        ax.axvline(ph.start_s, color="#2f7ed8" if ph.name != "contact" else "#d62728", lw=0.7, ls=":")
    ax.set_xlabel("clip time (s)")
    ax.set_title(f"{scene.label}: joint rotation away from the clip", fontsize=9)
    fig.colorbar(im, ax=ax, label="degrees", pad=0.01)
    return _save(fig, path)


def response_picture_paths(out_dir, stem: str = "response") -> dict[str, str]:
    """Where :func:`plot_response` writes each picture: ``{kind: path}`` for the filmstrip, the
    balance plot and the offsets plot."""
    return {kind: os.path.join(out_dir, f"{stem}_{kind}.png") for kind in ("filmstrip", "balance", "offsets")}


def plot_response(scene: Scene, out_dir, stem: str = "response") -> list[str]:
    """All the pictures of one response into ``out_dir`` as ``{stem}_filmstrip.png``,
    ``{stem}_balance.png`` and (with the clip) ``{stem}_offsets.png``.

    Arguments:
        scene: a :class:`Scene`.
        out_dir: the folder to write into.
        stem: the files' name stem.

    Returns:
        The paths written.
    """
    os.makedirs(out_dir, exist_ok=True)
    paths = response_picture_paths(out_dir, stem)
    out = [filmstrip(scene, paths["filmstrip"]), balance_plot(scene, paths["balance"])]
    if scene.offsets_deg is not None:
        out.append(offsets_plot(scene, paths["offsets"]))
    return out


#: metrics shown in the distributions: (key, label, scale)
_DISTRIBUTIONS = (("min_margin_m", "min balance margin (cm)", 100.0), ("foot_skate_cm", "foot skate (cm)", 1.0),
                  ("face_away_deg", "face turned away (deg)", 1.0),
                  ("peak_angular_velocity_rps", "peak joint speed (rad/s)", 1.0),
                  ("startle_latency_s", "startle latency (ms)", 1000.0),
                  ("converged_fraction", "frames converged (%)", 100.0))


def metrics_plot(summaries: list[dict], path, title: str = "") -> str:
    """Histograms of the metrics of many responses (``summaries``: :func:`anticipax.metrics.summary`
    dicts, with a ``hit`` key), over the responses that hit.

    Arguments:
        summaries: the metrics of many responses (:func:`~anticipax.metrics.summary` dicts with ``hit``).
        path: the PNG file to write.
        title: the figure's title.

    Returns:
        The path written.
    """
    hits = [s for s in summaries if s.get("hit", True)]
    fig = _figure(10.0, 5.2)
    axes = fig.subplots(2, 3).ravel()
    for ax, (key, label, scale) in zip(axes, _DISTRIBUTIONS):
        v = np.asarray([s[key] for s in hits if isinstance(s.get(key), (int, float))], float) * scale
        v = v[np.isfinite(v)]
        if v.size:
            ax.hist(v, bins=min(30, max(5, v.size // 3)), color="#2f7ed8", alpha=0.85)
            ax.axvline(np.median(v), color="#111", lw=1, ls="--")
            ax.set_title(f"{label}\nmedian {np.median(v):.3g}, n = {v.size}", fontsize=8)
        else:
            ax.set_title(f"{label}\nno values", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.ticklabel_format(axis="x", useOffset=False)
    fig.suptitle(title or f"{len(hits)} of {len(summaries)} responses hit", fontsize=10)
    return _save(fig, path)


def tuning_plot(result, path, title: str | None = None) -> str:
    """The course of a tuning run (:class:`~anticipax.TuneResult`): the loss on the training and
    held-out threats over the steps, the best step marked, and each objective term (training, mean
    over threats). Returns the path written.

    Arguments:
        result: a :class:`~anticipax.TuneResult`.
        path: the PNG file to write.
        title: the figure's title.

    Returns:
        The path written.
    """
    h = result.history
    steps = np.arange(len(h["loss"]))
    fig = _figure(9.0, 3.4)
    ax1, ax2 = fig.subplots(1, 2)
    ax1.plot(steps, h["loss"], color=KEY_COLOURS[0], lw=1.5, label="training")
    if np.isfinite(h["holdout_loss"]).any():
        ax1.plot(steps, h["holdout_loss"], color=KEY_COLOURS[2], lw=1.5, label="held out")
    ax1.axvline(result.best_step, color="#6c757d", lw=1, ls="--", label=f"best (step {result.best_step})")
    ax1.set_xlabel("step")
    ax1.set_ylabel("loss")
    ax1.set_title(title or f"tuning {len(result.free)} fields: stopped ({result.stopped})", fontsize=9)
    ax1.legend(fontsize=8)
    weights = np.asarray(result.objective.weights)
    for k, name in enumerate(TERMS):
        if weights[k] != 0:
            ax2.plot(steps, h["terms"][:, k], lw=1.2, label=f"{name} (weight {weights[k]:g})")
    ax2.set_xlabel("step")
    ax2.set_ylabel("term, mean over the training threats")
    ax2.legend(fontsize=8)
    for a in (ax1, ax2):
        a.grid(alpha=0.3)
    return _save(fig, path)


#: Role groups of the rig picture and their colours: left limbs, right limbs, the trunk and head.
ROLE_COLOURS = {"left": "#2f6fd0", "right": "#d62728", "trunk": "#2ca02c"}


def rig_plot(character, positions, path, title: str = "") -> str:
    """The skeleton in one pose (``positions (J, 3)``, metres, Y up) from the front and from the
    side, every joint of a role marked in its side's colour and labelled with its role, the joints
    of no role (helpers, twist bones, fingers) in grey: how a rig was resolved, to check by eye."""
    p = np.asarray(positions, np.float64)
    rig, skel = character.rig, character.skeleton
    roles = rig.as_index_dict()
    colour = {}
    for role, j in roles.items():
        for k in (j if isinstance(j, tuple) else (j,)):
            if k >= 0:
                colour[k] = ROLE_COLOURS["left" if role.startswith("left_") else "right" if role.startswith("right_")
                                         else "trunk"]
    label = {}
    for role, j in roles.items():
        if isinstance(j, tuple):
            for n, k in enumerate(j):
                label.setdefault(k, f"spine {n}")
        elif j >= 0:
            label[j] = f"{label[j]}, {role}" if j in label else role
    # the character's own axes: left from its right hip to its left hip, forward = left x up
    lr = p[rig.thighs[0]] - p[rig.thighs[1]] if rig.resolved else np.array([1.0, 0.0, 0.0])
    lr[1] = 0.0
    lr = lr / (np.linalg.norm(lr) or 1.0)
    fwd = np.cross(lr, np.array([0.0, 1.0, 0.0]))
    fig = _figure(8.0, 5.2)
    above = helper_joints(skel.parents, rig.pelvis)  # a root at the floor: not drawn
    floor = float(np.delete(p, sorted(above), axis=0)[:, 1].min())
    for n, (h_axis, name) in enumerate(((lr, "front (the character's left on the right)"), (fwd, "side (facing right)"))):
        ax = fig.add_subplot(1, 2, n + 1)
        for j in range(1, skel.num_joints):
            if skel.parents[j] in above:
                continue
            a, b = p[skel.parents[j]], p[j]
            ax.plot([a @ h_axis, b @ h_axis], [a[1] - floor, b[1] - floor], color=colour.get(j, "#bbbbbb"),
                    lw=2.0 if j in colour else 0.8, solid_capstyle="round")
        for j in sorted(set(range(skel.num_joints)) - above):
            ax.plot(p[j] @ h_axis, p[j, 1] - floor, "o", ms=3.5 if j in colour else 1.5, color=colour.get(j, "#bbbbbb"))
        if n == 0:
            for j, text in label.items():
                ax.annotate(text, (p[j] @ h_axis, p[j, 1] - floor), xytext=(4, 2), textcoords="offset points",
                            fontsize=6, color=colour.get(j, "#333"))
        ax.axhline(0.0, color="#999", lw=0.8)
        ax.set_aspect("equal")
        ax.set_axis_off()
        ax.set_title(name, fontsize=8)
    fig.suptitle(title or f"{character.summary().splitlines()[0]}: roles ({rig.family})", fontsize=9)
    return _save(fig, path)
