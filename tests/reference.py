"""Second implementations in plain numpy, for the tests' reference side: quaternions, sampling a
clip, forward kinematics, the centre of mass, sole points, the support polygon's signed distance and a
threat's closest approach to the body.

Nothing here imports the package's kinematics, threat or support code: a property the package
claims is measured by these and compared with what the package reports. What is read from the
package is data (the skeleton's parents and offsets, the body's masses, segment centres, sole
points and capsule radii), the description being tested against, not the code under test.
"""

from __future__ import annotations

import numpy as np

G_MPS2 = 9.81


# --- quaternions (w, x, y, z), unit, Hamilton product -------------------------------------------

def qmul(a, b):
    aw, ax_, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax_ * bx - ay * by - az * bz,
                     aw * bx + ax_ * bw + ay * bz - az * by,
                     aw * by - ax_ * bz + ay * bw + az * bx,
                     aw * bz + ax_ * by - ay * bx + az * bw], -1)


def qrot(q, v):
    """``v`` rotated by ``q``: the vector part of q (0, v) q*."""
    w, u = q[..., :1], q[..., 1:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def qslerp(a, b, u):
    """Spherical interpolation on the shorter arc; ``u`` broadcasts against ``a[..., 0]``."""
    dot = np.sum(a * b, -1)
    b = np.where(dot[..., None] < 0, -b, b)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    s = np.sin(theta)
    small = s < 1e-9
    wa = np.where(small, 1.0 - u, np.sin((1.0 - u) * theta) / np.where(small, 1.0, s))
    wb = np.where(small, u, np.sin(u * theta) / np.where(small, 1.0, s))
    q = wa[..., None] * a + wb[..., None] * b
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


# --- a clip and its kinematics -------------------------------------------------------------------

def sample(motion, t, joints=None):
    """``(root (..., 3), rotations (..., J, 4), translations or None)`` at times ``t`` (s): the two
    nearest frames interpolated, times outside the clip holding its end frames. ``joints``: only
    these joints' rotations (the others identity)."""
    rot = np.asarray(motion.rotations, np.float64)
    root = np.asarray(motion.root_positions, np.float64)
    T = rot.shape[0]
    f = np.clip(np.asarray(t, np.float64) / float(motion.frame_time_s), 0.0, T - 1.0)
    i0 = np.clip(np.floor(f).astype(int), 0, max(T - 2, 0))
    i1 = np.minimum(i0 + 1, T - 1)
    u = f - i0
    r = root[i0] + u[..., None] * (root[i1] - root[i0])
    if joints is None:
        q = qslerp(rot[i0], rot[i1], np.broadcast_to(u[..., None], rot[i0].shape[:-1]))
    else:
        q = np.zeros(u.shape + rot.shape[1:])
        q[..., 0] = 1.0
        sub = rot[:, joints]
        a, b = sub[i0], sub[i1]
        q[..., joints, :] = qslerp(a, b, np.broadcast_to(u[..., None], a.shape[:-1]))
    tr = None
    if motion.translations is not None:
        tt = np.asarray(motion.translations, np.float64)
        tr = tt[i0] + u[..., None, None] * (tt[i1] - tt[i0])
    return r, q, tr


def resumed_clip(motion, delay_s, shift_m):
    """``(root (T, 3), rotations (T, J, 4))``: the clip as a response resumes it after its return,
    ``delay_s`` behind its clock (interpolated, :func:`sample`) and moved by ``shift_m`` on the
    ground; the clip's own frames, moved, for no delay."""
    rot = np.asarray(motion.rotations, np.float64)
    root = np.asarray(motion.root_positions, np.float64)
    if float(delay_s) == 0.0:
        return root + np.asarray(shift_m, np.float64), rot
    r, q, _ = sample(motion, np.arange(rot.shape[0]) * float(motion.frame_time_s) - float(delay_s))
    return r + np.asarray(shift_m, np.float64), q


def with_ancestors(parents, joints):
    """``joints`` and every joint above them, sorted."""
    out = set()
    for j in joints:
        while j >= 0 and j not in out:
            out.add(j)
            j = parents[j]
    return sorted(out)


def fk(skeleton, root, rotations, translations=None, only=None):
    """World rotations ``(..., J, 4)`` and positions ``(..., J, 3)``, joint by joint in file order
    (each joint's parent comes before it in a BVH hierarchy). ``only``: joints wanted (with their
    ancestors); the others are left undefined."""
    need = None if only is None else set(with_ancestors(skeleton.parents, only))
    rotations = np.asarray(rotations, np.float64)
    offsets = np.broadcast_to(np.asarray(skeleton.offsets_m, np.float64), rotations.shape[:-1] + (3,)) \
        if translations is None else np.asarray(translations, np.float64)
    qw = np.full_like(rotations, np.nan)
    pw = np.full(rotations.shape[:-1] + (3,), np.nan)
    for j, par in enumerate(skeleton.parents):
        if need is not None and j not in need:
            continue
        if par < 0:
            qw[..., j, :], pw[..., j, :] = rotations[..., j, :], np.asarray(root, np.float64)
            continue
        assert par < j, "parents must come before their children"
        qw[..., j, :] = qmul(qw[..., par, :], rotations[..., j, :])
        pw[..., j, :] = pw[..., par, :] + qrot(qw[..., par, :], offsets[..., j, :])
    return qw, pw


def motion_fk(character, motion, frames=None):
    """:func:`fk` of a motion's frames (all, or the index array ``frames``)."""
    rot = np.asarray(motion.rotations, np.float64)
    root = np.asarray(motion.root_positions, np.float64)
    tr = None if motion.translations is None else np.asarray(motion.translations, np.float64)
    if frames is not None:
        rot, root = rot[frames], root[frames]
        tr = None if tr is None else tr[frames]
    return fk(character.skeleton, root, rot, tr)


def com(character, qw, pw):
    """Whole-body centre of mass ``(..., 3)``: segment centres (body-local offsets from each joint)
    weighted by the segment masses."""
    body = character.body
    m = np.asarray(body.masses_kg, np.float64)
    local = np.broadcast_to(np.asarray(body.com_local_m, np.float64), pw.shape)
    seg = pw + qrot(qw, local)
    return np.einsum("...jk,j->...k", seg, m) / m.sum()


def sole_points(character, foot_q, foot_p):
    """Sole contact points ``(..., 2, P, 3)`` of feet at world rotations ``foot_q (..., 2, 4)`` and
    positions ``foot_p (..., 2, 3)`` (left, right)."""
    local = np.asarray(character.body.foot_contacts_local_m, np.float64)  # (2, P, 3)
    q = np.asarray(foot_q, np.float64)[..., None, :]
    p = np.asarray(foot_p, np.float64)[..., None, :]
    return p + qrot(np.broadcast_to(q, q.shape[:-2] + (local.shape[1], 4)), np.broadcast_to(local, p.shape[:-3] + local.shape))


def soles(character, qw, pw):
    """Sole contact points ``(..., 2, P, 3)`` of the feet (left, right) of a posed body."""
    feet = list(character.rig.feet)
    return sole_points(character, qw[..., feet, :], pw[..., feet, :])


# --- the support polygon ---------------------------------------------------------------------------

def support_sdf(point, points):
    """Signed distance (m) from ``point (2,)`` to the boundary of the convex hull of ``points
    (N, 2)`` (scipy's hull): negative inside. The balance margin is its negative."""
    from scipy.spatial import ConvexHull

    point, points = np.asarray(point, np.float64), np.asarray(points, np.float64)
    hull = ConvexHull(points)
    verts = points[hull.vertices]
    a, b = verts, np.roll(verts, -1, axis=0)
    ab = b - a
    u = np.clip(np.sum((point - a) * ab, -1) / np.sum(ab * ab, -1), 0.0, 1.0)
    d = np.linalg.norm(point - (a + u[:, None] * ab), axis=-1).min()
    inside = np.all(hull.equations[:, :2] @ point + hull.equations[:, 2] <= 0)
    return float(-d if inside else d)


# --- a threat against the body ------------------------------------------------------------------

def threat_position(threat, t):
    """World centre ``(..., 3)`` of one threat (fields unbatched) at times ``t``."""
    dt = np.asarray(t, np.float64)[..., None] - float(threat.appear_time_s)
    g = np.array([0.0, -G_MPS2 * float(threat.gravity), 0.0])
    return np.asarray(threat.position_m, np.float64) + dt * np.asarray(threat.velocity_mps, np.float64) + 0.5 * g * dt * dt


def _point_segment_distance(p, a, b):
    ab = b - a
    u = np.clip(np.sum((p - a) * ab, -1) / np.maximum(np.sum(ab * ab, -1), 1e-300), 0.0, 1.0)
    return np.linalg.norm(p - (a + u[..., None] * ab), axis=-1)


_CAPSULES = {}


def _capsules(character):
    """The body's capsules as numpy, from their static description
    (``anticipax._src.body.body_capsules``: joint and local offset of each end, data only)."""
    key = id(character)
    if key not in _CAPSULES:
        from anticipax._src.body import body_capsules

        ends, radii, region = body_capsules(character)
        ends = [[(j, None if off is None else np.asarray(off, np.float64)) for j, off in e] for e in ends]
        # the capsules' joints and the body frame's (pelvis, thighs), with the joints above them
        need = with_ancestors(character.skeleton.parents,
                              {j for e in ends for j, _ in e} | {*character.rig.thighs, character.rig.pelvis})
        _CAPSULES[key] = (character, ends, np.asarray(radii, np.float64), np.asarray(region), need)
    return _CAPSULES[key][1:]


def _pose_at(character, motion, t):
    """World transforms at times ``t``, of the capsules' and the body frame's joints only."""
    need = _capsules(character)[3]
    return fk(character.skeleton, *sample(motion, t, need), only=need)


def capsule_ends(character, qw, pw):
    """World endpoints ``(..., C, 2, 3)`` of the body's capsules, their radii and regions."""
    ends, radii, region = _capsules(character)[:3]
    pts = []
    for e in ends:
        for j, off in e:
            p = pw[..., j, :]
            pts.append(p if off is None else p + qrot(qw[..., j, :], np.broadcast_to(off, p.shape)))
    P = np.stack(pts, -2)
    return P.reshape(P.shape[:-2] + (len(ends), 2, 3)), radii, region


def closest_approach(character, motion, threat, horizon_s, n=4001):
    """Brute force over ``n`` times from the threat's appearance to ``horizon_s`` later: the
    smallest surface-to-surface gap between the threat and the body's capsules ``(m)``, the first
    time the gap closes (or the time of the smallest gap, for a miss), the region index of the
    capsule reached then, and the time of the smallest gap."""
    t = float(threat.appear_time_s) + np.linspace(0.0, float(horizon_s), n)
    qw, pw = _pose_at(character, motion, t)
    seg, radii, region = capsule_ends(character, qw, pw)
    c = threat_position(threat, t)[:, None, :]
    gap = _point_segment_distance(c, seg[..., 0, :], seg[..., 1, :]) - radii - float(threat.radius_m)  # (n, C)
    d = gap.min(-1)
    k = int(np.argmax(d <= 0)) if np.any(d <= 0) else int(np.argmin(d))
    return float(d.min()), float(t[k]), int(region[np.argmin(gap[k])]), float(t[np.argmin(d)])


def incoming_direction(character, motion, threat, t):
    """``(azimuth, elevation)`` (rad) of where the threat comes from relative to the pelvis at time
    ``t`` (the pelvis velocity a central difference over one frame), in the body frame at the
    threat's appearance: forward perpendicular to the horizontal left-to-right thigh line, up +Y,
    azimuth from forward toward the right."""
    t0 = float(threat.appear_time_s)
    h = float(motion.frame_time_s)
    pel = lambda s: _pose_at(character, motion, np.asarray([s]))[1][0, character.rig.pelvis]
    v_body = (pel(t + 0.5 * h) - pel(t - 0.5 * h)) / h
    v_threat = np.asarray(threat.velocity_mps, np.float64) + np.array([0.0, -G_MPS2 * float(threat.gravity), 0.0]) * (t - t0)
    rel = (v_threat - v_body) / np.linalg.norm(v_threat - v_body)
    _, pw = _pose_at(character, motion, np.asarray([t0]))
    right = pw[0, character.rig.thighs[1]] - pw[0, character.rig.thighs[0]]
    right[1] = 0.0
    right /= np.linalg.norm(right)
    up = np.array([0.0, 1.0, 0.0])
    fwd = np.cross(up, right)
    incoming = -np.array([fwd @ rel, up @ rel, right @ rel])
    return float(np.arctan2(incoming[2], incoming[0])), float(np.arcsin(np.clip(incoming[1], -1.0, 1.0)))


def assert_features_match(character, motion, threat, features, params, samples, n=20001):
    """Check one threat's :class:`~anticipax.ThreatFeatures` (``features``, fields unbatched)
    against a brute-force closest approach on ``n`` times over the look-ahead.

    The package samples the clip ``samples`` times and tests the threat's path between samples
    against the body as it stands at the earlier one, so its gaps may differ from the true ones
    by as much as a capsule end moves in one interval (measured here next to the closest
    approach, plus the threat's travel in one step of this grid): that is the tolerance on the
    closest gap, on the region reached (a different region only where its gap is within it of
    the nearest) and on ``will_hit`` (different only that close to the miss margin). The contact
    time is within two look-ahead intervals (one for the interpolation, one because the body held
    at an interval's start can meet the threat's path an interval before the moving one does:
    measured 1.5 on the CMU walk); the direction, read at the package's contact time,
    within 1e-9 rad."""
    look = float(params.lookahead_s)
    d, t_c, reg, t_min = closest_approach(character, motion, threat, look, n)
    t0 = float(threat.appear_time_s)
    ts = t0 + look * np.linspace(0.0, 1.0, samples)
    qw, pw = _pose_at(character, motion, ts)
    seg, radii, region_of = capsule_ends(character, qw, pw)
    k = int(np.clip(np.searchsorted(ts, t_min), 1, samples - 1))
    moved = np.linalg.norm(np.diff(seg[max(k - 2, 0):k + 2], axis=0), axis=-1).max()
    speed = np.linalg.norm(np.asarray(threat.velocity_mps, np.float64)) + G_MPS2 * float(threat.gravity) * look
    bound = moved + speed * look / (n - 1)
    got = float(features.closest_distance_m)
    assert abs(got - d) <= bound, f"closest gap {got:.4f} m, brute force {d:.4f} (tolerance {bound:.4f})"
    margin = float(params.miss_margin_m)
    if abs(d - margin) > bound:
        assert bool(features.will_hit) == (d <= margin), f"will_hit {bool(features.will_hit)}, brute force gap {d:.4f} m"
    if d <= 0 and got <= 0:
        got_t = float(features.contact_time_s)
        tol_t = 2 * look / (samples - 1)
        assert abs(got_t - t_c) <= tol_t, f"contact at {got_t:.4f} s, brute force {t_c:.4f} (tolerance {tol_t:.4f})"
        qc, pc = _pose_at(character, motion, np.asarray([t_c]))
        seg_c = capsule_ends(character, qc, pc)[0][0]
        c = threat_position(threat, np.asarray([t_c]))[0]
        gaps = _point_segment_distance(c, seg_c[:, 0], seg_c[:, 1]) - radii - float(threat.radius_m)
        r = int(features.region)
        # a graze (the deepest overlap within the tolerance of none) may be first touched on
        # another capsule in another interval, as the package holds the body at each interval's start
        graze = gaps.min() >= -bound
        assert r == reg or graze or gaps[region_of == r].min() - gaps.min() <= bound, \
            f"region {r}, brute force {reg} (gaps {gaps[region_of == r].min():.4f} and {gaps.min():.4f} m)"
    az, el = incoming_direction(character, motion, threat, float(features.contact_time_s))
    da = abs(float(features.azimuth_rad) - az)
    assert min(da, 2 * np.pi - da) <= 1e-9 or abs(el) > np.pi / 2 - 1e-6, f"azimuth {float(features.azimuth_rad)}, reference {az}"
    assert abs(float(features.elevation_rad) - el) <= 1e-9, f"elevation {float(features.elevation_rad)}, reference {el}"


# --- a motion library's search (Zordan et al. 2005's return to motion capture) -----------------

def _scipy(q):
    from scipy.spatial.transform import Rotation

    q = np.asarray(q, np.float64)
    return Rotation.from_quat(np.concatenate([q[..., 1:], q[..., :1]], -1).reshape(-1, 4))


def _unturned(root_q):
    """The heading (twist about +Y, radians) of root rotations ``(..., 4)`` and the rotations with it removed."""
    from scipy.spatial.transform import Rotation

    h = 2.0 * np.arctan2(root_q[..., 2], root_q[..., 0])
    unturn = Rotation.from_rotvec(np.stack([np.zeros_like(h), -h, np.zeros_like(h)], -1).reshape(-1, 3))
    return h, unturn, unturn * _scipy(root_q)


def library_frames(clips, frame_time_s):
    """Every clip of ``clips`` (name to Motion) at ``frame_time_s``: ``[(root (n, 3), rotations (n, J, 4))]``
    (the clip's own frames where its rate is the library's, else sampled by :func:`sample`)."""
    out = []
    for m in clips.values():
        if abs(m.frame_time_s - frame_time_s) <= 1e-9 * frame_time_s:
            out.append((np.asarray(m.root_positions, np.float64), np.asarray(m.rotations, np.float64)))
        else:
            n = int(np.floor(m.duration_s / frame_time_s + 1e-9)) + 1
            root, rot, _ = sample(m, np.arange(n) * frame_time_s)
            out.append((root, rot))
    return out


def library_costs(clips, frame_time_s, velocity_s, previous, current, dt, height_scale_m=0.1):
    """The feature distance of every frame of every clip to the state that went from ``previous``
    to ``current`` (each ``(root (3,), rotations (J, 4))``) in ``dt`` s, by brute force with scipy
    rotations: squared angles of the joints and of the root with its heading removed, the root height
    in units of ``height_scale_m``, and the velocities (the root's in its heading frame, each joint's
    local angular one) as the pose differences they make over ``velocity_s``. Returns a list of
    ``(n,)`` arrays, one per clip."""
    def features(root, rot, prev_root, prev_rot, step):
        J = rot.shape[-2]
        h, unturn, free_root = _unturned(rot[..., 0, :])
        rel = _scipy(prev_rot).inv() * _scipy(rot)
        rates = rel.as_rotvec().reshape(rot.shape[:-1] + (3,)) / step
        vel = unturn.apply(((root - prev_root) / step).reshape(-1, 3)).reshape(root.shape)
        return free_root, _scipy(rot[..., 1:, :]), root[..., 1], vel, rates, J

    q_free, q_joints, q_h, q_v, q_w, J = features(current[0][None], current[1][None], previous[0][None],
                                                  previous[1][None], dt)
    out = []
    for root, rot in library_frames(clips, frame_time_s):
        prev_rot = np.concatenate([rot[:1], rot[:-1]], 0)
        prev_rot[0] = qmul(rot[0], qmul(rot[1] * np.array([1, -1, -1, -1]), rot[0]))  # 0 -> 1 taken as the step before 0
        prev_root = np.concatenate([2 * root[:1] - root[1:2], root[:-1]], 0)
        free, joints, hgt, vel, rates, _ = features(root, rot, prev_root, prev_rot, frame_time_s)
        n = root.shape[0]
        pose = (free.inv() * _concat(q_free, n)).magnitude() ** 2
        pose = pose + np.sum(((joints.inv() * _concat(q_joints, n)).magnitude() ** 2).reshape(n, J - 1), 1)
        cost = pose + ((hgt - q_h) / height_scale_m) ** 2
        cost = cost + np.sum(((vel - q_v) * velocity_s / height_scale_m) ** 2, -1)
        cost = cost + np.sum(((rates - q_w) * velocity_s) ** 2, (-1, -2))
        out.append(cost)
    return out


def _concat(r, n):
    """Scipy rotations ``r`` repeated ``n`` times, in order."""
    from scipy.spatial.transform import Rotation

    return Rotation.concatenate([r] * n)


def library_search(clips, frame_time_s, velocity_s, previous, current, dt, min_left_s=0.0, tie=1e-6):
    """The brute-force argmin of :func:`library_costs` among the frames with at least ``min_left_s``
    of their clip after them, the first (clip, then frame) of those within ``tie`` (relative) of
    the least cost (the documented tie rule: a cycled clip's copies of a frame differ by rounding):
    ``(clip index, frame, cost, costs)``."""
    costs = library_costs(clips, frame_time_s, velocity_s, previous, current, dt)
    allowed = []
    for c, cost in enumerate(costs):
        left = (len(cost) - 1 - np.arange(len(cost))) * frame_time_s
        allowed += [(c, int(f), float(cost[f])) for f in np.flatnonzero(left >= min_left_s - 1e-9)]
    least = min(x[2] for x in allowed)
    first = next(x for x in allowed if x[2] <= least + tie * (1.0 + least))
    return first + (costs,)
