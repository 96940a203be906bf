"""BVH (Biovision Hierarchy) reader and writer.

Reads files from CMU, Mixamo, Blender, MotionBuilder, Character Creator and game studios:
``ROOT``/``JOINT``/``End Site`` blocks, any channel order and count on any joint (position channels
below the root included), tabs or spaces, CRLF, ``#`` and ``//`` comments, blank lines, zero-length
bones, any ``Frame Time`` precision. Position channels *replace* the matching component of the
joint's OFFSET (the convention of Blender and bvhio); rotation channels are intrinsic Euler angles
in degrees in the order listed (``Zrotation Yrotation Xrotation`` means ``R = Rz Ry Rx``).

Units and up axis are converted at this edge only:

* ``scale``: metres per file unit, or ``"auto"``: the rest pose's largest extent decides, under 5
  units is metres (1.0), under 500 centimetres (0.01), else millimetres (0.001). Inches and feet
  need an explicit ``scale`` (0.0254, 0.3048).
* ``up``: ``"x"``, ``"y"``, ``"z"`` (optionally with ``-``), or ``"auto"``: the world axis nearest
  to the median over frames of head minus mean of feet (the rig's roles). A non-Y up axis is turned
  onto +Y by rotating the root; offsets are untouched.

Bad input raises :class:`BVHError` naming the file and line; size limits (``max_joints``,
``max_depth``, ``max_frames``) stop hostile files before they exhaust memory.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field

import numpy as np

from .. import quaternion as quat
from ..body import Reference, stance_sole_normals
from .archive import write_text
from ..character import Character, make_character
from ..rig import Rig, RigError, RigWarning, detect_rig
from ..motion import Motion
from ..skeleton import POSITION_CHANNELS, ROTATION_CHANNELS, make_skeleton

__all__ = ["read_rig_mapping", "BVHError", "BVHData", "read_bvh_data", "load_bvh", "save_bvh", "bvh_text",
           "ChannelLossWarning"]

KNOWN_CHANNELS = POSITION_CHANNELS + ROTATION_CHANNELS


class BVHError(ValueError):
    """A BVH file that cannot be read; ``path`` and ``line`` (1-based) say where."""

    def __init__(self, path: str, line: int | None, message: str):
        self.path, self.line, self.reason = path, line, message
        where = f"{path}, line {line}" if line is not None else path
        super().__init__(f"{where}: {message}")


@dataclass
class BVHData:
    """A BVH file as read, in file units: the hierarchy and the raw channel values."""

    names: list[str] = field(default_factory=list)
    parents: list[int] = field(default_factory=list)
    offsets: list[tuple[float, float, float]] = field(default_factory=list)
    channels: list[tuple[str, ...]] = field(default_factory=list)
    end_site_parents: list[int] = field(default_factory=list)
    end_offsets: list[tuple[float, float, float]] = field(default_factory=list)
    frame_time: float = 0.0
    values: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))  # (T, C)

    @property
    def num_channels(self) -> int:
        return sum(len(c) for c in self.channels)


def _strip_comment(line: str) -> str:
    for mark in ("#", "//"):
        k = line.find(mark)
        if k >= 0:
            line = line[:k]
    return line


class _Lines:
    """Line iterator with 1-based numbers, comments stripped, braces split into their own tokens."""

    def __init__(self, f, path):
        self.f, self.path, self.lineno = f, path, 0
        self.pending: list[tuple[str, int]] = []

    def raw_line(self):
        line = self.f.readline()
        if not line:
            return None
        self.lineno += 1
        return line

    def token(self, expected: str) -> tuple[str, int]:
        while not self.pending:
            line = self.raw_line()
            if line is None:
                raise BVHError(self.path, self.lineno, f"unexpected end of file; expected {expected}")
            toks = _strip_comment(line).replace("{", " { ").replace("}", " } ").split()
            self.pending = [(t, self.lineno) for t in toks]
        return self.pending.pop(0)

    def name(self, expected: str) -> tuple[str, int]:
        """A joint name: the rest of its line up to a ``{`` (names may hold spaces, as 3ds Max
        writes them; runs of blanks read as one space)."""
        tok, ln = self.token(expected)
        if tok in ("{", "}"):
            return tok, ln
        parts = [tok]
        while self.pending and self.pending[0][1] == ln and self.pending[0][0] not in ("{", "}"):
            parts.append(self.pending.pop(0)[0])
        return " ".join(parts), ln

    def number(self, what: str) -> float:
        tok, ln = self.token(what)
        try:
            v = float(tok)
        except ValueError:
            raise BVHError(self.path, ln, f"expected {what}, got {tok!r}") from None
        if not np.isfinite(v):
            raise BVHError(self.path, ln, f"{what} is {tok!r}; expected a finite number")
        return v


def read_bvh_data(path: str | os.PathLike, max_joints: int = 4096, max_depth: int = 256,
                  max_frames: int = 2_000_000) -> BVHData:
    """Parse a BVH file into :class:`BVHData` (file units, raw channel values).

    Arguments:
        path: the BVH file.
        max_joints: refuse files with more joints.
        max_depth: refuse hierarchies nested deeper.
        max_frames: refuse files with more frames.

    Returns:
        The :class:`BVHData`: names, parents, offsets, channels, End Sites and the frames' values.
    """
    path = os.fspath(path)
    try:
        f = open(path, "r", encoding="utf-8-sig", errors="replace", newline=None)
    except OSError as e:
        raise BVHError(path, None, f"cannot open: {e.strerror or e}") from None
    with f:
        return _parse(f, path, max_joints, max_depth, max_frames)


def _parse(f, path, max_joints, max_depth, max_frames) -> BVHData:
    L = _Lines(f, path)
    data = BVHData()
    tok, ln = L.token("'HIERARCHY'")
    if tok.upper() != "HIERARCHY":
        raise BVHError(path, ln, f"expected 'HIERARCHY' at the start of the file, got {tok!r}")
    first_line: dict[str, int] = {}
    # stack of (joint index or -2 for an End Site, line of its '{')
    stack: list[tuple[int, int]] = []

    def read_offset(owner: str) -> tuple[float, float, float]:
        tok, ln = L.token(f"OFFSET of {owner}")
        if tok != "OFFSET":
            raise BVHError(path, ln, f"expected 'OFFSET' in {owner}, got {tok!r}")
        return tuple(L.number(f"OFFSET {a} of {owner}") for a in "xyz")  # type: ignore[return-value]

    def open_brace(owner: str):
        tok, ln = L.token(f"'{{' after {owner}")
        if tok != "{":
            raise BVHError(path, ln, f"expected '{{' after {owner}, got {tok!r}")
        return ln

    def start_joint(kind: str, ln: int):
        name, nln = L.name(f"a name after {kind}")
        if name in ("{", "}"):
            raise BVHError(path, nln, f"{kind} without a name")
        if name in first_line:
            raise BVHError(path, nln, f"duplicate joint name {name!r} (first defined on line {first_line[name]})")
        if len(data.names) >= max_joints:
            raise BVHError(path, nln, f"more than max_joints={max_joints} joints; pass a larger max_joints= to read this file")
        if len(stack) >= max_depth:
            raise BVHError(path, nln, f"hierarchy deeper than max_depth={max_depth}; pass a larger max_depth= to read this file")
        first_line[name] = nln
        parent = stack[-1][0] if stack else -1
        bl = open_brace(f"{kind} {name}")
        j = len(data.names)
        data.names.append(name)
        data.parents.append(parent)
        data.offsets.append(read_offset(f"joint {name!r}"))
        tok, cl = L.token(f"CHANNELS of joint {name!r}")
        if tok != "CHANNELS":
            raise BVHError(path, cl, f"expected 'CHANNELS' in joint {name!r}, got {tok!r}")
        ctok, cl = L.token(f"channel count of joint {name!r}")
        try:
            n = int(ctok)
        except ValueError:
            raise BVHError(path, cl, f"channel count of joint {name!r} must be a whole number, got {ctok!r}") from None
        if not 0 <= n <= 6:
            raise BVHError(path, cl, f"joint {name!r} declares {n} channels; expected 0 to 6")
        chans = []
        for _ in range(n):
            c, cln = L.token(f"{n} channel names for joint {name!r}")
            if c not in KNOWN_CHANNELS:
                raise BVHError(path, cln, f"unknown channel {c!r} in joint {name!r}; expected one of {', '.join(KNOWN_CHANNELS)}")
            if c in chans:
                raise BVHError(path, cln, f"channel {c!r} listed twice in joint {name!r}")
            chans.append(c)
        data.channels.append(tuple(chans))
        stack.append((j, bl))

    tok, ln = L.token("'ROOT'")
    if tok != "ROOT":
        raise BVHError(path, ln, f"expected 'ROOT' after HIERARCHY, got {tok!r}")
    start_joint("ROOT", ln)
    while stack:
        tok, ln = L.token(f"'JOINT', 'End Site' or '}}' closing the block opened on line {stack[-1][1]}")
        if tok == "JOINT":
            if stack[-1][0] == -2:
                raise BVHError(path, ln, "JOINT inside an End Site block")
            start_joint("JOINT", ln)
        elif tok == "End":
            site, sln = L.token("'Site' after 'End'")
            if site != "Site":
                raise BVHError(path, sln, f"expected 'End Site', got 'End {site}'")
            owner = stack[-1][0]
            if owner == -2:
                raise BVHError(path, ln, "End Site inside an End Site block")
            bl = open_brace("End Site")
            data.end_site_parents.append(owner)
            data.end_offsets.append(read_offset(f"the End Site of {data.names[owner]!r}"))
            tok, cl = L.token(f"'}}' closing the End Site opened on line {bl}")
            if tok != "}":
                raise BVHError(path, cl, f"expected '}}' closing the End Site opened on line {bl}, got {tok!r}")
        elif tok == "}":
            stack.pop()
        elif tok in ("MOTION", "ROOT"):
            raise BVHError(path, ln, f"unbalanced braces: {tok!r} while {len(stack)} block(s) are still open "
                                     f"(the innermost opened on line {stack[-1][1]})")
        else:
            raise BVHError(path, ln, f"expected 'JOINT', 'End Site' or '}}', got {tok!r}")

    tok, ln = L.token("'MOTION'")
    if tok == "}":
        raise BVHError(path, ln, "unbalanced braces: '}' without a matching '{'")
    if tok == "ROOT":
        raise BVHError(path, ln, "a second ROOT: files with several skeletons are not supported")
    if tok != "MOTION":
        raise BVHError(path, ln, f"expected 'MOTION' after the hierarchy, got {tok!r}")
    tok, ln = L.token("'Frames:'")
    if tok == "Frames":  # "Frames :" written with a space
        tok2, _ = L.token("':'")
        tok = tok + tok2
    if tok != "Frames:":
        raise BVHError(path, ln, f"expected 'Frames:', got {tok!r}")
    ftok, frames_line = L.token("the number of frames")
    try:
        n_frames = int(ftok)
    except ValueError:
        raise BVHError(path, frames_line, f"'Frames:' must be followed by a whole number, got {ftok!r}") from None
    if n_frames < 0:
        raise BVHError(path, frames_line, f"'Frames:' is {n_frames}; expected a count >= 0")
    if n_frames > max_frames:
        raise BVHError(path, frames_line, f"'Frames: {n_frames}' exceeds max_frames={max_frames}; pass a larger max_frames= to read this file")
    t1, ln = L.token("'Frame Time:'")
    t2, ln2 = L.token("'Time:'")
    if (t1, t2) == ("Frame", "Time"):
        t3, ln3 = L.token("':'")
        if t3 != ":":
            raise BVHError(path, ln3, f"expected 'Frame Time:', got 'Frame Time {t3}'")
    elif (t1, t2) != ("Frame", "Time:"):
        raise BVHError(path, ln, f"expected 'Frame Time:', got {t1 + ' ' + t2!r}")
    data.frame_time = L.number("the frame time in seconds")
    if data.frame_time <= 0:
        raise BVHError(path, L.lineno, f"Frame Time is {data.frame_time}; expected a positive number of seconds")
    if L.pending:
        raise BVHError(path, L.pending[0][1], f"unexpected {L.pending[0][0]!r} after the frame time")

    C = data.num_channels
    values = np.empty((n_frames, C), np.float64)
    k = 0
    while True:
        line = L.raw_line()
        if line is None:
            break
        parts = _strip_comment(line).split()
        if not parts:
            continue
        if k >= n_frames:
            raise BVHError(path, L.lineno, f"more frames than 'Frames: {n_frames}' on line {frames_line} declares")
        if len(parts) != C:
            raise BVHError(path, L.lineno, f"frame {k} has {len(parts)} values; the hierarchy declares {C} channels")
        try:
            row = np.array(parts, dtype=np.float64)
        except ValueError:
            bad = next((i, p) for i, p in enumerate(parts) if not _is_float(p))
            raise BVHError(path, L.lineno, f"frame {k}, value {bad[0] + 1} ({bad[1]!r}) is not a number") from None
        if not np.all(np.isfinite(row)):
            i = int(np.argmin(np.isfinite(row)))
            raise BVHError(path, L.lineno, f"frame {k}, value {i + 1} ({parts[i]!r}) is not finite")
        values[k] = row
        k += 1
    if k != n_frames:
        raise BVHError(path, L.lineno, f"file ends after {k} frames, but 'Frames: {n_frames}' on line {frames_line} declares {n_frames} (truncated file?)")
    data.values = values
    return data


def _is_float(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


# ---------------------------------------------------------------------------------------------
# From raw data to Character and Motion
# ---------------------------------------------------------------------------------------------

_UP_AXES = {"x": (0, 1.0), "-x": (0, -1.0), "y": (1, 1.0), "-y": (1, -1.0), "z": (2, 1.0), "-z": (2, -1.0)}


def _up_to_y_quat(up: str) -> np.ndarray:
    """Quaternion turning the file's ``up`` axis onto +Y (a quarter or half turn)."""
    s = 0.5**0.5
    return {
        "y": np.array([1.0, 0, 0, 0]),
        "-y": np.array([0.0, 1.0, 0, 0]),  # half turn about X
        "z": np.array([s, -s, 0, 0]),  # -90 deg about X: +Z -> +Y
        "-z": np.array([s, s, 0, 0]),
        "x": np.array([s, 0, 0, s]),  # +90 deg about Z: +X -> +Y
        "-x": np.array([s, 0, 0, -s]),
    }[up]


def _channel_arrays(data: BVHData, scale: float, add: bool = False):
    """Split raw values into root positions, local translations (or None) and rotations.

    Position channels replace the OFFSET's components, or with ``add`` are added to them."""
    T, J = data.values.shape[0], len(data.names)
    offsets = np.asarray(data.offsets, np.float64).reshape(J, 3) * scale
    trans = np.broadcast_to(offsets, (T, J, 3)).copy()
    rot = np.zeros((T, J, 4))
    rot[..., 0] = 1.0
    ref = np.zeros((T, J, 3))
    col = 0
    has_lower_pos = False
    for j, chans in enumerate(data.channels):
        order = "".join(c[0] for c in chans if c in ROTATION_CHANNELS)
        rcols = []
        for c in chans:
            if c in POSITION_CHANNELS:
                a = POSITION_CHANNELS.index(c)
                trans[:, j, a] = data.values[:, col] * scale + (offsets[j, a] if add else 0.0)
                has_lower_pos |= j > 0
            else:
                rcols.append(col)
            col += 1
        if rcols:
            e = data.values[:, rcols]
            rot[:, j] = quat.euler_to_quat_np(e, order)
            ref[:, j, : len(rcols)] = e
    return trans[:, 0].copy(), (trans if has_lower_pos else None), rot, ref


def _guess_scale(data: BVHData) -> float:
    skel = make_skeleton(data.names, data.parents, data.offsets, data.channels,
                         end_site_parents=data.end_site_parents, end_offsets_m=data.end_offsets)
    pts = np.vstack([skel.rest_positions_np(), skel.rest_end_positions_np()])
    extent = float(np.max(pts.max(0) - pts.min(0)))
    if extent < 5.0:
        return 1.0
    if extent < 500.0:
        return 0.01
    return 0.001


def _guess_up(skeleton, rig, root, trans, rot) -> str:
    T = rot.shape[0]
    if T == 0:
        return "y"
    idx = np.unique(np.linspace(0, T - 1, min(T, 16)).astype(int))
    v = []
    for i in idx:
        _, p, _ = skeleton.world_np(rot[i], root[i], None if trans is None else trans[i])
        v.append(p[rig.head] - 0.5 * (p[rig.feet[0]] + p[rig.feet[1]]))
    v = np.median(np.array(v), axis=0)
    a = int(np.argmax(np.abs(v)))
    return ("-" if v[a] < 0 else "") + "xyz"[a]


def _ground_error(skeleton, rig, root, trans, rot) -> float:
    """How far (m) the feet's lowest point over the clip is from the ground, up axis unknown."""
    T = rot.shape[0]
    idx = np.unique(np.linspace(0, T - 1, min(T, 16)).astype(int))
    lows = []
    for i in idx:
        _, p, _ = skeleton.world_np(rot[i], root[i], None if trans is None else trans[i])
        v = p[rig.head] - 0.5 * (p[rig.feet[0]] + p[rig.feet[1]])
        a = int(np.argmax(np.abs(v)))
        lows.append(min(p[rig.feet[0], a], p[rig.feet[1], a]) * np.sign(v[a]))
    return float(abs(np.median(lows)))


def read_rig_mapping(path: str | os.PathLike) -> dict:
    """A rig file: JSON of role to joint name (``spine`` a list), as ``anticipax rig --write``
    writes it. Errors name the file and what is wrong."""
    path = os.fspath(path)
    try:
        with open(path, encoding="utf-8") as f:
            doc = json.load(f)
    except OSError as e:
        raise ValueError(f"{path}: cannot read the rig file: {e.strerror or e}") from None
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as e:
        raise ValueError(f"{path}: not a JSON rig file ({e})") from None
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: a rig file is a JSON object of role to joint name; got {type(doc).__name__}")
    for role, v in doc.items():
        ok = isinstance(v, str) or v is None or (role == "spine" and isinstance(v, list)
                                                 and all(isinstance(x, str) for x in v))
        if not ok:
            raise ValueError(f"{path}: role {role!r} must name a joint (a string{', or a list for spine' if role == 'spine' else ''}); "
                             f"got {v!r}")
    return doc


#: The smallest skeleton :func:`load_bvh` accepts, metres across its reference pose (one smaller
#: than this has lost its bone lengths, or its units are wrong by far more than the millimetre
#: guess can fix).
MIN_SIZE_M = 0.05


def load_bvh(path: str | os.PathLike, scale: float | str = "auto", up: str = "auto",
             rig: dict | str | os.PathLike | None = None,
             body_mass_kg: float = 70.0, reference_frame: int | str = 0, position_channels: str = "auto",
             max_joints: int = 4096, max_depth: int = 256, max_frames: int = 2_000_000) -> tuple[Character, Motion]:
    """Read a BVH file as ``(Character, Motion)`` in metres, Y up.

    ``rig`` maps roles to joint names for skeletons whose naming is not recognised. Masses come from
    de Leva (1996) scaled to ``body_mass_kg`` and, like the soles and the stature, are measured in
    ``reference_frame``: a frame where the character stands on flat feet (CMU/iClone files put a
    T-pose at frame 0), or ``"rest"`` for the hierarchy's own pose with every rotation at zero.
    ``position_channels``: ``"replace"`` (they replace the OFFSET, as Blender, MotionBuilder and
    bvhio read them), ``"add"`` (added to it, as some exporters write root motion), or ``"auto"``:
    for a root with a non-zero OFFSET, whichever reading puts the feet on the ground.
    See the module docstring for ``scale`` and ``up``.

    Arguments:
        path: the BVH file.
        scale: metres per file unit, or ``"auto"`` (decided by the rest pose's extent).
        up: the file's up axis (``"y"``, ``"z"``, ...) or ``"auto"``.
        rig: a role mapping (``{"pelvis": "Hips", ...}``) or the path of a rig file
            (:func:`read_rig_mapping`), or None to resolve the roles from the names or the structure.
        body_mass_kg: the body's mass, spread over the segments by de Leva's table.
        reference_frame: the frame (or ``"rest"``) whose pose defines the body's segments.
        position_channels: how non-root position channels combine with the offsets (``"auto"``).
        max_joints: refuse files with more joints.
        max_depth: refuse hierarchies nested deeper.
        max_frames: refuse files with more frames.

    Returns:
        ``(character, motion)``: the :class:`~anticipax.Character` (metres, Y up) and its
        :class:`~anticipax.Motion`.
    """
    path = os.fspath(path)
    if isinstance(rig, (str, os.PathLike)):
        rig = read_rig_mapping(rig)
    data = read_bvh_data(path, max_joints, max_depth, max_frames)
    if isinstance(scale, str):
        if scale != "auto":
            raise ValueError(f"scale must be a number of metres per file unit or 'auto', got {scale!r}")
        scale = _guess_scale(data)
    elif not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"scale must be a positive number of metres per file unit, got {scale!r}")
    up_arg = up.lower() if isinstance(up, str) else up
    if up_arg != "auto" and up_arg not in _UP_AXES:
        raise ValueError(f"up must be one of 'auto', {', '.join(map(repr, _UP_AXES))}; got {up!r}")
    T, J = data.values.shape[0], len(data.names)
    if reference_frame != "rest" and not (isinstance(reference_frame, (int, np.integer)) and -max(T, 1) <= reference_frame < max(T, 1)):
        raise ValueError(f"reference_frame must be 'rest' or a frame index below {T}, got {reference_frame!r}")
    joint_types = ["free" if j == 0 else ("ball" if any(c in ROTATION_CHANNELS for c in ch) else "fixed")
                   for j, ch in enumerate(data.channels)]
    skel = make_skeleton(
        data.names, data.parents, np.asarray(data.offsets, np.float64).reshape(J, 3) * scale, data.channels,
        joint_types, data.end_site_parents, np.asarray(data.end_offsets, np.float64).reshape(-1, 3) * scale,
    )
    if position_channels not in ("auto", "replace", "add"):
        raise ValueError(f"position_channels must be 'auto', 'replace' or 'add', got {position_channels!r}")
    root, trans, rot, ref = _channel_arrays(data, scale, add=position_channels == "add")
    # the pose the roles are read from when no naming family fits: the reference frame (rest
    # poses of many exports are not standing poses), in the file's axes
    if reference_frame == "rest" or T == 0:
        _, pose_p, pose_e = skel.world_np()
    else:
        i = int(reference_frame)
        _, pose_p, pose_e = skel.world_np(rot[i], root[i], None if trans is None else trans[i])
    points = np.concatenate([pose_p, pose_e.reshape(-1, 3)])
    size = float(np.max(np.ptp(points, axis=0)))
    if not (np.isfinite(size) and size >= MIN_SIZE_M):
        zero = not np.any(np.asarray(data.offsets, np.float64)) and not np.any(np.asarray(data.end_offsets, np.float64))
        raise BVHError(path, None, f"the skeleton measures {size:.3g} m across in its reference pose"
                       f"{' (every OFFSET is zero)' if zero else ''}: no body to model; a character needs its bone lengths")
    try:
        rig_ = detect_rig(skel.names, skel.parents, mapping=rig, positions=pose_p,
                          end_site_parents=skel.end_site_parents, end_positions=pose_e)
    except RigError as e:
        if rig is not None:  # the mapping given does not fit the file
            raise BVHError(path, None, str(e)) from None
        # not a humanoid the roles can be read from: load it anyway (FK, COM, save and view work);
        # what needs the roles says so
        rig_ = Rig.none(f"{path}: {e}")
        import warnings

        warnings.warn(f"{path}: no roles resolved, loaded without them (FK, COM, saving and viewing work; "
                      f"responding needs roles){'' if up_arg != 'auto' else ', up axis taken as +Y'}: {e}",
                      RigWarning, stacklevel=2)
        if up_arg == "auto":
            up_arg = "y"
    if position_channels == "auto" and rig_.resolved and np.linalg.norm(np.asarray(data.offsets[0])) * scale > 0.05 and T:
        # Some exporters write root motion relative to the OFFSET. Take the reading that puts the
        # feet on the ground (nearest to the lowest point of the reference frame's sole).
        root_add, trans_add, _, _ = _channel_arrays(data, scale, add=True)
        if _ground_error(skel, rig_, root_add, trans_add, rot) < _ground_error(skel, rig_, root, trans, rot):
            root, trans, position_channels = root_add, trans_add, "add"
    if up_arg == "auto":
        up_arg = _guess_up(skel, rig_, root, trans, rot)
    if up_arg != "y":
        q = _up_to_y_quat(up_arg)
        root = root @ quat.quat_to_matrix_np(q).T
        rot[:, 0] = quat.multiply_np(np.broadcast_to(q, rot[:, 0].shape), rot[:, 0])
    # the soles square to the feet as they stand in the clip (a reference frame can catch a foot
    # at toe-off)
    soles = stance_sole_normals(skel, rig_, rot, root, trans, float(data.frame_time)) if T >= 2 and rig_.resolved else None
    if reference_frame == "rest" or T == 0:
        reference = Reference(skel, sole_up_local=soles)
    else:
        i = int(reference_frame)
        reference = Reference(skel, rot[i], root[i], None if trans is None else trans[i], up=np.array([0.0, 1.0, 0.0]),
                              sole_up_local=soles)
    name = os.path.splitext(os.path.basename(path))[0]
    try:
        character = make_character(skel, rig=rig_, body_mass_kg=body_mass_kg, name=name, file_scale_m=scale,
                                   file_up=up_arg, reference=reference,
                                   file_positions_add=position_channels == "add")
    except ValueError as e:
        raise BVHError(path, None, str(e)) from None
    return character, Motion(root, rot, float(data.frame_time), trans, ref)


# ---------------------------------------------------------------------------------------------
# Writing
# ---------------------------------------------------------------------------------------------

def _fmt(v: float, precision: int) -> str:
    s = f"{v:.{precision}f}"
    return "0." + "0" * precision if s.lstrip("-").strip("0.") == "" else s


#: What the rig's channels may lose of a motion before :func:`bvh_text` calls it a loss: radians
#: of joint rotation, and metres of joint position.
CHANNEL_LOSS_RAD = 1e-4
CHANNEL_LOSS_M = 1e-5
REDUCED_CHANNELS = ("extend", "drop", "error")


class ChannelLossWarning(UserWarning):
    """The rig's channels could not carry a motion as it was: says what was added, or dropped."""


def _channel_needs(chans, t, offset, rot, scale):
    """The channels a joint's motion needs beyond ``chans``, and what leaving them out loses.

    ``t (T, 3)`` the joint's local position in file units, ``offset (3,)`` its OFFSET, ``rot (T, 4)``
    its local rotation. Returns ``(missing channel names, lost metres, lost radians)``."""
    missing, lost_rad = [], 0.0
    absent = [c for c, name in enumerate(POSITION_CHANNELS) if name not in chans]
    lost_m = max((float(np.max(np.abs(t[:, c] - offset[c]), initial=0.0)) * scale for c in absent), default=0.0)
    if lost_m > CHANNEL_LOSS_M:  # all three, as files write them, rather than an odd subset
        missing = [POSITION_CHANNELS[c] for c in absent]
    else:
        lost_m = 0.0
    order = "".join(c[0] for c in chans if c in ROTATION_CHANNELS)
    if len(order) < 3 and len(rot):
        kept = quat.euler_to_quat_np(quat.quat_to_euler_np(rot, order), order)
        err = 2.0 * np.arccos(np.clip(np.abs(np.sum(kept * rot, -1)), 0.0, 1.0))
        if float(err.max()) > CHANNEL_LOSS_RAD:
            missing += [f"{a}rotation" for a in quat._complete_order(order)[len(order):]]
            lost_rad = float(err.max())
    return missing, lost_m, lost_rad


def _carried_channels(skel, dfs, root, trans, offsets, rot, scale, reduced):
    """Each joint's channels for writing: the rig's own, extended (``reduced="extend"``) with those
    the motion needs, warning what was added or (``"drop"``) what is lost; ``"error"`` raises."""
    if reduced not in REDUCED_CHANNELS:
        raise ValueError(f"reduced_channels must be one of {', '.join(map(repr, REDUCED_CHANNELS))}; got {reduced!r}")
    channels = list(skel.channels)
    found = []
    for j in dfs:
        t = root / scale if j == 0 else (trans[:, j] if trans is not None else np.broadcast_to(offsets[j], root.shape))
        missing, lost_m, lost_rad = _channel_needs(skel.channels[j], t, offsets[j], rot[:, j], scale)
        if missing:
            found.append((skel.names[j], missing, lost_m, lost_rad))
            if reduced == "extend":  # positions first, then rotations (the order BVH files write them)
                pos = [c for c in POSITION_CHANNELS if c in skel.channels[j] or c in missing]
                channels[j] = tuple(pos) + tuple(c for c in skel.channels[j] if c in ROTATION_CHANNELS) + \
                    tuple(c for c in missing if c in ROTATION_CHANNELS)
    if found:
        def loss(lm, lr):
            parts = ([f"{lm * 100:.1f} cm"] if lm else []) + ([f"{np.rad2deg(lr):.1f} deg"] if lr else [])
            return " and ".join(parts)

        what = "; ".join(f"{n} needs {' '.join(m)} ({loss(lm, lr)} otherwise lost)" for n, m, lm, lr in found[:6])
        if len(found) > 6:
            what += f"; and {len(found) - 6} more joints"
        if reduced == "error":
            raise ValueError(f"the rig's channels cannot carry this motion: {what}")
        import warnings

        act = ("wrote the extra channels (reduced_channels='drop' keeps the rig's and loses this)"
               if reduced == "extend" else "dropped what they cannot carry")
        warnings.warn(f"the rig's channels cannot carry this motion: {what}; {act}", ChannelLossWarning, stacklevel=4)
    return channels


def bvh_text(character: Character, motion: Motion, precision: int = 6, scale_m: float | None = None,
             up: str | None = None, reduced_channels: str = "extend") -> str:
    """The BVH file text for ``motion`` on ``character`` (see :func:`save_bvh`).

    Arguments:
        character: the character (its skeleton, channels and file units).
        motion: the :class:`~anticipax.Motion`.
        precision: decimals of every number.
        scale_m: metres per file unit (default the character's).
        up: the file's up axis (default the character's).
        reduced_channels: what to do where a joint's channels cannot carry its motion (a root
            without position channels that the motion moves, a one-channel knee the motion turns
            about another axis): ``"extend"`` writes the channels needed, ``"drop"`` keeps the
            rig's and loses the rest, both with a :class:`ChannelLossWarning` naming the joints;
            ``"error"`` raises ``ValueError``.

    Returns:
        The file's text.
    """
    skel = character.skeleton
    scale = character.file_scale_m if scale_m is None else float(scale_m)
    up = character.file_up if up is None else up.lower()
    if up not in _UP_AXES:
        raise ValueError(f"up must be one of {', '.join(map(repr, _UP_AXES))}; got {up!r}")
    if motion.num_joints != skel.num_joints:
        raise ValueError(f"motion has {motion.num_joints} joints, character {character.name!r} has {skel.num_joints}")
    J = skel.num_joints
    offsets = np.asarray(skel.offsets_m, np.float64) / scale
    ends = np.asarray(skel.end_offsets_m, np.float64).reshape(-1, 3) / scale
    children: list[list[int]] = [[] for _ in range(J)]
    for j, p in enumerate(skel.parents[1:], start=1):
        children[p].append(j)
    ends_of: list[list[int]] = [[] for _ in range(J)]
    for e, p in enumerate(skel.end_site_parents):
        ends_of[p].append(e)

    # the file lists joints depth first: channel columns follow that order
    dfs, stack = [], [0]
    while stack:
        j = stack.pop()
        dfs.append(j)
        stack.extend(reversed(children[j]))

    T = motion.num_frames
    root = np.asarray(motion.root_positions, np.float64).reshape(T, 3)
    rot = np.asarray(motion.rotations, np.float64).reshape(T, J, 4)
    if up != "y":
        q_inv = _up_to_y_quat(up) * np.array([1.0, -1.0, -1.0, -1.0])
        root = root @ quat.quat_to_matrix_np(q_inv).T
        rot = rot.copy()
        rot[:, 0] = quat.multiply_np(np.broadcast_to(q_inv, rot[:, 0].shape), rot[:, 0])
    trans = None if motion.translations is None else np.asarray(motion.translations, np.float64) / scale
    ref = None if motion.euler_reference_deg is None else np.asarray(motion.euler_reference_deg, np.float64)
    channels = _carried_channels(skel, dfs, root, trans, offsets, rot, scale, reduced_channels)

    out = ["HIERARCHY"]

    def vec(v):
        return " ".join(_fmt(float(x), precision) for x in v)

    def write(j, depth):
        ind = "\t" * depth
        out.append(f"{ind}{'ROOT' if j == 0 else 'JOINT'} {skel.names[j]}")
        out.append(f"{ind}{{")
        out.append(f"{ind}\tOFFSET {vec(offsets[j])}")
        out.append(f"{ind}\tCHANNELS {len(channels[j])}{''.join(' ' + c for c in channels[j])}")
        for c in children[j]:
            write(c, depth + 1)
        for e in ends_of[j]:
            out.append(f"{ind}\tEnd Site")
            out.append(f"{ind}\t{{")
            out.append(f"{ind}\t\tOFFSET {vec(ends[e])}")
            out.append(f"{ind}\t}}")
        out.append(f"{ind}}}")

    import sys

    sys.setrecursionlimit(max(sys.getrecursionlimit(), 4 * J + 100))
    write(0, 0)
    cols = []
    for j in dfs:
        chans = channels[j]
        order = "".join(c[0] for c in chans if c in ROTATION_CHANNELS)
        euler = None
        if order:
            r = ref[:, j, : len(order)] if ref is not None and chans == skel.channels[j] else None
            euler = quat.quat_to_euler_np(rot[:, j], order, r)
            if r is None and T > 1:  # keep curves continuous across +-180
                euler = np.rad2deg(np.unwrap(np.deg2rad(euler), axis=0))
        t = root / scale if j == 0 else (trans[:, j] if trans is not None else np.broadcast_to(offsets[j], (T, 3)))
        if character.file_positions_add:
            t = t - offsets[j]
        k = 0
        for c in chans:
            if c in POSITION_CHANNELS:
                cols.append(t[:, POSITION_CHANNELS.index(c)])
            else:
                cols.append(euler[:, k])
                k += 1
    values = np.stack(cols, axis=1) if cols else np.zeros((T, 0))
    out.append("MOTION")
    out.append(f"Frames: {T}")
    out.append(f"Frame Time: {motion.frame_time_s!r}")
    fmt = f"%.{precision}f"
    for row in values:
        out.append(" ".join(fmt % v for v in row))
    return "\n".join(out) + "\n"


def save_bvh(path: str | os.PathLike, character: Character, motion: Motion, precision: int = 6,
             scale_m: float | None = None, up: str | None = None, reduced_channels: str = "extend") -> None:
    """Write ``motion`` as BVH with the character's joint names, channel orders and End Sites.

    By default in the units and up axis of the file the character came from (``scale_m`` metres
    per unit and ``up`` override), with ``precision`` decimals. The file is written to a temporary
    name and renamed, so a failed write never leaves half a file.

    Arguments:
        path: the file to write (replaced atomically).
        character: the character the motion belongs to (its skeleton, channels and file units).
        motion: the :class:`~anticipax.Motion` to write.
        precision: decimals of every number.
        scale_m: metres per file unit (default: the unit the character was read in).
        up: the file's up axis (default: the axis it was read with).
        reduced_channels: where a joint's channels cannot carry its motion, ``"extend"`` (write
            the channels needed), ``"drop"`` (keep the rig's) or ``"error"``; see :func:`bvh_text`.

    Returns:
        None.
    """
    path = os.fspath(path)
    text = bvh_text(character, motion, precision, scale_m, up, reduced_channels)
    write_text(path, text)
