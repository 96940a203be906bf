"""A numpy implementation of the balance objective, written from the method (not from the JAX code
path; it shares only the project's numpy FK, ``Skeleton.world_np``): the baseline of ``benchmarks/balance.py`` (scipy BFGS loops over it) and a second
implementation that ``tests/test_balance.py`` checks the JAX residuals against.

One problem at a time: ``problem`` holds numpy arrays for the fields of
``anticipax.balance._Problem`` (the input pose's world transforms, planted feet, targets, poles,
reaches and softness): :func:`numpy_problem` builds it from the pose, the support and the targets
(numpy FK and the method's constants), :func:`problem_dict` copies the package's.
"""

from __future__ import annotations

import numpy as np

from anticipax._src.quaternion import multiply_np as _np_mul


def qmul(a, b):
    return _np_mul(a, b)


def qconj(q):
    return np.concatenate([q[:1], -q[1:]])


def qrot(q, v):
    t = 2.0 * np.cross(q[1:], v)
    return v + q[0] * t + np.cross(q[1:], t)


def qaxis(axis, angle):
    n = np.linalg.norm(axis)
    axis = axis / n if n > 1e-9 else np.zeros(3)
    return np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis])


def unit(v):
    n = np.linalg.norm(v)
    return v / n if n > 1e-9 else np.zeros_like(v)


def shortest_arc(a, b):
    a, b = unit(a), unit(b)
    d = a @ b
    if d < -1.0 + 1e-6:
        alt = np.cross(a, [1.0, 0, 0])
        if alt @ alt < 1e-6:
            alt = np.cross(a, [0, 1.0, 0])
        return np.concatenate([[0.0], unit(alt)])
    q = np.concatenate([[1.0 + d], np.cross(a, b)])
    return q / np.linalg.norm(q)


def smoothstep(x):
    x = min(max(x, 0.0), 1.0)
    return x * x * (3.0 - 2.0 * x)


def bend_normal(u, pole):
    """The normal of the plane through ``u`` that bends a limb's middle joint toward ``pole``."""
    n = np.cross(pole, u)
    if n @ n <= 1e-12 * (u @ u) * (pole @ pole):
        n = np.cross([1.0, 0, 0], u)
        if n @ n < 1e-6 * (u @ u):
            n = np.cross([0, 0, 1.0], u)
    return unit(n)


def two_bone(root, mid, end, target, pole, hinge=None, margin=1e-4, bend_pole=None, fade_half_turn=False):
    """Law-of-cosines bend at ``mid`` (about ``hinge`` if given; a ball joint in its own plane,
    turning to the plane toward ``bend_pole`` within 0.2 rad of straight), aim from ``root``,
    swivel to the pole (by ``psi (1 + cos psi) / 2`` of the angle ``psi`` to it with
    ``fade_half_turn``). Returns world rotations (root, mid) and where the end lands."""
    u, f = mid - root, end - mid
    a, b = np.linalg.norm(u), np.linalg.norm(f)
    to_t = target - root
    d = np.clip(np.linalg.norm(to_t), abs(a - b) + margin, a + b - margin)
    cur = np.arccos(np.clip(unit(u) @ unit(f), -1 + 1e-12, 1 - 1e-12))
    want = np.pi - np.arccos(np.clip((a * a + b * b - d * d) / (2 * a * b), -1 + 1e-12, 1 - 1e-12))
    plane = np.cross(u, f)
    if hinge is None:
        w = smoothstep(cur / 0.2)
        n = unit(w * unit(plane) + (1.0 - w) * bend_normal(u, pole if bend_pole is None else bend_pole))
        # the lower bone onto the direction at the wanted angle from the upper one, in that plane
        q_mid = shortest_arc(f, np.cos(want) * unit(u) + np.sin(want) * np.cross(n, unit(u)))
    else:
        n = unit(hinge)
        q_mid = qaxis(n, want - (-cur if plane @ n < 0 else cur))
    bent = mid + qrot(q_mid, f)
    aim = shortest_arc(bent - root, to_t)
    m = root + qrot(aim, u)
    axis = unit(to_t)
    e = (m - root) - axis * ((m - root) @ axis)
    p = pole - axis * (pole @ axis)
    psi = np.arctan2(axis @ np.cross(e, p), e @ p) if (e @ e > 1e-12 and p @ p > 1e-12) else 0.0
    if fade_half_turn:
        psi *= 0.5 * (1.0 + np.cos(psi))
    q_root = qmul(qaxis(axis, psi), aim)
    return q_root, q_mid, root + qrot(q_root, bent - root)


def softmin(values, tau):
    v = -np.asarray(values) / tau
    m = v.max()
    return -tau * (m + np.log(np.exp(v - m).sum()))


class NumpyBalance:
    """``residuals(xz)``: projected COM minus its target for the pelvis over ``xz``."""

    def __init__(self, character, problem):
        sk, rig, body = character.skeleton, character.rig, character.body
        self.skeleton = sk
        self.parents = list(sk.parents)
        self.masses = np.asarray(body.masses_kg, float)
        self.com_local = np.asarray(body.com_local_m, float)
        self.rig = rig
        self.hinge_axes = np.asarray(sk.hinge_axes, float)
        # a hinge bends to the side of zero its range lies on
        mid = np.asarray(character.limits.hi) + np.asarray(character.limits.lo)
        self.hinge_sign = [(-1.0 if (mid[j] @ np.abs(self.hinge_axes[j])) < 0 else 1.0)
                           if sk.joint_types[j] == "hinge" else None for j in range(sk.num_joints)]
        self.pr = {k: (None if v is None else np.asarray(v, float)) for k, v in problem.items()}

    def _fk(self, root, rot):
        q, p, _ = self.skeleton.world_np(rot, root, self.pr["translations"])
        return q, p

    def _set(self, offsets, q_world, j, delta):
        par = self.parents[j]
        qp = q_world[par] if par >= 0 else np.array([1.0, 0, 0, 0])
        offsets[j] = qmul(qmul(qmul(qconj(qp), delta), qp), offsets[j])

    def height(self, xz, turn):
        pr, rig = self.pr, self.rig
        p0 = pr["p0"]
        y0, tau, f = p0[rig.pelvis, 1], float(pr["softness"]), float(pr["head_follow"])
        xz0 = p0[rig.pelvis, [0, 2]]
        rel = pr["head_base"][[0, 2]] - xz0 - (1 - f) * (xz - xz0)
        g = (pr["head_base"][1] - y0) - np.sqrt(max(pr["trunk_reach"] ** 2 - rel @ rel, 0.0) + 1e-12)
        # the raise the spine needs, none past a tenth of the stature (falling off linearly from
        # one tenth to two), faded out as the head follows the pelvis wholly (f from 0.9 to 1)
        u = g / max(1 - f, 1e-6)
        lim = 100 * tau
        r = u if u <= lim else max(lim - 2 * (u - lim), -lim)
        x = min(max((1 - f) / FOLLOW_BAND, 0.0), 1.0)
        y = y0 + x * x * (3 - 2 * x) * -softmin([0.0, -r], tau)
        caps = []
        for s in range(2):
            off = qrot(turn, p0[rig.thighs[s]] - p0[rig.pelvis])
            h = xz + off[[0, 2]] - pr["feet_pos"][s, [0, 2]]
            # soft IK: past 99 % of the reach the distance asked for approaches the reach
            # exponentially
            L = pr["leg_reach"][s]
            d = np.sqrt(h @ h + max(y + off[1] - pr["feet_pos"][s, 1], 0.0) ** 2 + 1e-12)
            if d > 0.99 * L:
                d = 0.99 * L + 0.01 * L * (1.0 - np.exp(-(d - 0.99 * L) / (0.01 * L)))
            caps.append(pr["feet_pos"][s, 1] + np.sqrt(max(d * d - h @ h, 0.0) + 1e-12) - off[1])
        y = softmin([y, *caps], tau)
        # never lower than 8 % of the stature (softness is 0.1 % of it) below the input's height
        y = -softmin([-y, -(y0 - 80.0 * tau)], tau)
        x = np.array([xz[0], y, xz[1]])
        return x, pr["head_base"] + f * (x - p0[rig.pelvis])

    def pose(self, xz):
        pr, rig = self.pr, self.rig
        p0, q0 = pr["p0"], pr["q0"]
        chest = rig.spine[-1]
        turn = np.array([1.0, 0, 0, 0])
        for _ in range(2):
            x, target = self.height(xz, turn)
            d = x - p0[rig.pelvis]
            q_root, q_mid, head_end = two_bone(x, p0[chest] + d, p0[rig.head] + d, target, pr["head_pole"])
            turn = q_root
        J = len(self.parents)
        off = np.tile([1.0, 0, 0, 0], (J, 1))
        self._set(off, q0, rig.pelvis, q_root)
        self._set(off, q0, chest, q_mid)
        rot = np.array([unit(qmul(o, r)) for o, r in zip(off, pr["rotations"])])
        root = pr["root_position"] + (x - p0[rig.pelvis])
        q1, p1 = self._fk(root, rot)
        off = np.tile([1.0, 0, 0, 0], (J, 1))
        shins = []
        for s in range(2):
            th, sh, ft = rig.thighs[s], rig.shins[s], rig.feet[s]
            hinge = None if self.hinge_sign[sh] is None else self.hinge_sign[sh] * qrot(q1[sh], self.hinge_axes[sh])
            qr, qm, _ = two_bone(p1[th], p1[sh], p1[ft], pr["feet_pos"][s], qrot(q_root, pr["knee_poles"][s]), hinge,
                                 bend_pole=pr["knee_forward"][s], fade_half_turn=True)
            self._set(off, q1, sh, qm)
            self._set(off, q1, th, qr)
            shins.append(qmul(qr, qmul(qm, q1[self.parents[ft]])))
        rot = np.array([unit(qmul(o, r)) for o, r in zip(off, rot)])
        for s in range(2):
            rot[rig.feet[s]] = unit(qmul(qconj(shins[s]), pr["feet_rot"][s]))
        return root, rot

    def com(self, xz):
        root, rot = self.pose(xz)
        q, p = self._fk(root, rot)
        c = p + np.array([qrot(qq, cl) for qq, cl in zip(q, self.com_local)])
        return (self.masses @ c) / self.masses.sum()

    def residuals(self, xz):
        c = self.com(np.asarray(xz, float))
        return c[[0, 2]] - self.pr["target_com"]

    def cost(self, xz):
        r = self.residuals(xz)
        return 0.5 * float(r @ r)


#: the method's constants (anticipax/_src/balance.py): a planted leg stops this share of its
#: length short of straight; the pelvis height meets the legs' and the spine's reach this softly
#: (share of stature); a knee's bend pole leans toward its toes by this share of stature, and the
#: pose's own knee direction counts for a foot within about this share of stature of its target
LEG_REACH_MARGIN, SOFTNESS, KNEE_TOE_BIAS, KNEE_OWN_REACH, FOLLOW_BAND = 0.003, 0.001, 0.02, 0.05, 0.1


def _perp(x, a, b):
    """Component of ``x - a`` perpendicular to the line ``a -> b``."""
    axis = unit(b - a)
    r = x - a
    return r - axis * (r @ axis)


def numpy_problem(character, rotations, root_position, translations, feet_pos, feet_rot, target_com, head_base,
                  head_follow) -> dict:
    """The pelvis search's problem for one pose (already stood on its support) from scratch: the
    pose's world transforms by numpy FK; the head's bend pole, perpendicular to the pelvis-head
    line through the chest; each knee's pole, perpendicular to its hip-foot line through the knee
    (weighted by how near the pose's foot is to its target) and leaning toward its toes; the legs'
    and the trunk's reach from their segment lengths."""
    rig, body = character.rig, character.body
    q0, p0, _ = character.skeleton.world_np(rotations, root_position, translations)
    chest, H = rig.spine[-1], float(body.stature_m)
    local = np.asarray(body.foot_contacts_local_m, float)  # (2, P, 3): heel points, then toe points
    feet_rot = np.asarray(feet_rot, float)
    toe = [qrot(feet_rot[s], 0.5 * (local[s, 2] + local[s, 3]) - 0.5 * (local[s, 0] + local[s, 1])) for s in range(2)]
    poles, reach = [], []
    for s in range(2):
        th, sh, ft = rig.thighs[s], rig.shins[s], rig.feet[s]
        own = np.exp(-np.sum((p0[ft] - np.asarray(feet_pos, float)[s]) ** 2) / (KNEE_OWN_REACH * H) ** 2)
        poles.append(own * _perp(p0[sh], p0[th], p0[ft]) + KNEE_TOE_BIAS * H * unit(toe[s]))
        length = np.linalg.norm(p0[sh] - p0[th]) + np.linalg.norm(p0[ft] - p0[sh])
        reach.append(length * (1.0 - LEG_REACH_MARGIN))
    trunk = np.linalg.norm(p0[chest] - p0[rig.pelvis]) + np.linalg.norm(p0[rig.head] - p0[chest])
    return {
        "rotations": np.asarray(rotations, float), "root_position": np.asarray(root_position, float),
        "translations": None if translations is None else np.asarray(translations, float),
        "q0": q0, "p0": p0, "feet_pos": np.asarray(feet_pos, float), "feet_rot": feet_rot,
        "target_com": np.asarray(target_com, float), "head_base": np.asarray(head_base, float),
        "head_follow": np.asarray(head_follow, float), "head_pole": _perp(p0[chest], p0[rig.pelvis], p0[rig.head]),
        "knee_poles": np.stack(poles), "knee_forward": np.stack([unit(t) for t in toe]), "leg_reach": np.asarray(reach),
        "trunk_reach": np.asarray(trunk - 2e-4), "softness": np.asarray(SOFTNESS * H),
    }


def problem_dict(prob) -> dict:
    """numpy copies of an ``anticipax.balance._Problem`` (one element)."""
    return {
        "rotations": np.asarray(prob.pose.rotations), "root_position": np.asarray(prob.pose.root_position),
        "translations": None if prob.pose.translations is None else np.asarray(prob.pose.translations),
        "q0": np.asarray(prob.q0), "p0": np.asarray(prob.p0), "feet_pos": np.asarray(prob.feet_pos),
        "feet_rot": np.asarray(prob.feet_rot), "target_com": np.asarray(prob.target_com),
        "head_base": np.asarray(prob.head_base), "head_follow": np.asarray(prob.head_follow),
        "head_pole": np.asarray(prob.head_pole), "knee_poles": np.asarray(prob.knee_poles),
        "knee_forward": np.asarray(prob.knee_forward),
        "leg_reach": np.asarray(prob.leg_reach), "trunk_reach": np.asarray(prob.trunk_reach),
        "softness": np.asarray(prob.softness),
    }
