"""Threat features and the anticipation rules over sweeps of threats on humanoid3d and the CMU rig."""


import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import anticipax as ax
from anticipax import quaternion as quat
from anticipax import RuleParams
from anticipax._src.rules import lean, recoil, turn
from anticipax import anticipate
from helpers import limits_rotvec, make_sweep, mirror_pose, other_rotvec, sweep_results as _sweep_results
from anticipax._src.ik import apply_offsets
from anticipax import Threat, threat_features
from anticipax._src.body import REGIONS


@pytest.fixture(params=["humanoid3d", "cmu"])
def sweep(request):
    return _sweep_results(request.param)


def test_threat_validation():
    with pytest.raises(ValueError, match="radius must be a finite number of metres > 0"):
        Threat([0, 1, 2], [1, 0, 0], -0.1, 1.0, 0.0)
    with pytest.raises(ValueError, match="mass must be"):
        Threat([0, 1, 2], [1, 0, 0], 0.1, 0.0, 0.0)
    with pytest.raises(ValueError, match="position must be three finite numbers"):
        Threat([0, np.nan, 2], [1, 0, 0], 0.1, 1.0, 0.0)
    with pytest.raises(ValueError, match="velocity must have 3 numbers in its last axis"):
        Threat([0, 1, 2], [1, 0], 0.1, 1.0, 0.0)
    with pytest.raises(ValueError, match="velocity must not be zero"):
        Threat([0, 1, 2], [0, 0, 0], 0.1, 1.0, 0.0)
    with pytest.raises(ValueError, match="appear_time must be"):
        Threat([0, 1, 2], [1, 0, 0], 0.1, 1.0, np.inf)


def test_features_of_a_ball_at_the_head(default_character):
    character, motion = default_character
    # from 3 m ahead and 1 m to the left at head height, 8 m/s
    th = Threat([3.0, 1.5, -1.0], [-8.0, 0.0, 2.6], 0.11, 0.45, 0.2)
    f = jax.jit(threat_features)(character, motion, th)
    assert bool(f.will_hit) and REGIONS[int(f.region)] == "head"
    assert -0.5 < float(f.azimuth_rad) < -0.1  # front-left
    assert abs(float(f.elevation_rad)) < 0.1
    # 3.16 m at 8.4 m/s relative, stopping a head radius and the ball's short: about 0.32 s
    assert 0.25 < float(f.time_to_contact_s) < 0.38
    assert abs(float(f.size_rel_head) - 0.11 / character.body.head_radius_m) < 1e-12
    # relative to the pelvis, which walks toward it at about 1 m/s: 8.4 + 1
    assert 8.9 < float(f.speed_rel) * character.body.stature_m < 10.0


@pytest.mark.parametrize("which", ["humanoid3d", "cmu", "bandai"])
def test_features_match_a_brute_force_closest_approach(which):
    """Every feature the body's motion decides (the closest gap, whether it hits, when, which
    region, from which direction), for 48 threats of a sweep on three rigs, against a numpy
    brute force over 8001 times of the look-ahead (tests/reference.py: its own sampling, forward
    kinematics and capsule distances), within the tolerances the package's 64 samples allow."""
    import conftest
    from anticipax._src.threat import LOOKAHEAD_SAMPLES
    from reference import assert_features_match

    if which == "humanoid3d":
        character, motion = ax.load_default()
    elif which == "cmu":
        character, motion = ax.load_bvh(conftest.shared_path("cmu-iclone", "002_01.bvh"))
    else:
        character, motion = ax.load_bvh(conftest.shared_path("bandai", "dataset-2_walk-turn-left_feminine_001.bvh"))
    threats = make_sweep(character, motion, 48, seed=2)
    # every third path moved sideways by 0.2-1.2 m: near misses and clear ones
    pos, vel = np.array(threats.position_m), np.asarray(threats.velocity_mps)
    side = np.cross(vel, [0.0, 1.0, 0.0])
    side /= np.linalg.norm(side, axis=-1, keepdims=True)
    pos[::3] += np.linspace(0.2, 1.2, 16)[:, None] * side[::3]
    threats = Threat(pos, vel, threats.radius_m, threats.mass_kg, threats.appear_time_s, threats.gravity)
    params = RuleParams()
    feats = jax.jit(jax.vmap(lambda th: threat_features(character, motion, th, params)))(threats)
    hits = 0
    for i in range(48):
        one = lambda tree: jax.tree_util.tree_map(lambda x: x[i], tree)
        assert_features_match(character, motion, one(threats), one(feats), params, LOOKAHEAD_SAMPLES, n=8001)
        hits += bool(feats.will_hit[i])
    assert 24 <= hits <= 44, hits  # the sweep has hits and misses both


def test_outputs_finite_and_limits_hold(sweep):
    character, motion, threats, res = sweep
    for pose in (res.startle, res.sustained):
        assert np.all(np.isfinite(np.asarray(pose.rotations))) and np.all(np.isfinite(np.asarray(pose.root_position)))
    lim_lo, lim_hi = np.asarray(character.limits.lo), np.asarray(character.limits.hi)
    for pose, clip in ((res.startle, res.clip_startle), (res.sustained, res.clip_sustained)):
        # measured as the limits read them (scipy, here): the clip's of the rotation from the limits'
        # centre (the reference pose's), the pose's on either of its two rotation vectors (the one
        # nearest the clip's, or the same rotation one turn back: an arm overhead through the half turn)
        rv_clip_all = limits_rotvec(character, clip.rotations)
        rv = limits_rotvec(character, pose.rotations, near=rv_clip_all)[:, 1:]
        other, has = other_rotvec(rv)
        rv_clip = rv_clip_all[:, 1:]
        lo = np.minimum(lim_lo[None, 1:], rv_clip) - 1e-9
        hi = np.maximum(lim_hi[None, 1:], rv_clip) + 1e-9
        inside = lambda v: np.all((v >= lo) & (v <= hi), axis=-1)
        assert np.all(inside(rv) | (inside(other) & has[..., 0]))
    assert np.mean(np.asarray(res.features.will_hit)) > 0.8


def _head_point(character, pose):
    from anticipax._src.rules import _head_top

    return jnp.vectorize(lambda q, p: _head_top(character, q, p), signature="(j,4),(j,3)->(3)")(*ax.fk_transforms(character, pose))


def _upper_com(character, pose):
    """COM of the segments above the hips: the upper body (computed here independently)."""
    legs = set()
    for t in character.rig.thighs:
        legs |= {t, *character.skeleton.descendants(t)}
    m = np.asarray(character.body.masses_kg).copy()
    m[list(legs)] = 0.0
    c = ax.segment_coms(character, pose)
    return jnp.einsum("...jk,j->...k", c, jnp.asarray(m)) / m.sum()


def _dist_to_path(x, f):
    rel = x - f.closest_point_m
    perp = rel - f.path_dir_world * jnp.sum(rel * f.path_dir_world, -1, keepdims=True)
    return jnp.linalg.norm(perp, axis=-1)


def _rule_only(rule, character, res, params=RuleParams()):
    def one(clip, feats):
        off = rule(character, clip, feats, params)
        off = off[0] if isinstance(off, tuple) else off
        return ax.Pose(clip.root_position, apply_offsets(clip.rotations, off), clip.translations)

    return jax.jit(jax.vmap(one))(res.clip_sustained, res.features)


def test_lean_moves_head_and_upper_body_away_from_the_path(sweep):
    character, motion, threats, res = sweep
    f = res.features
    leaned = _rule_only(lean, character, res)
    for point, min_gain in ((_head_point, 0.01), (_upper_com, 0.002)):  # the COM is nearer the pivot
        before = np.asarray(_dist_to_path(point(character, res.clip_sustained), f))
        after = np.asarray(_dist_to_path(point(character, leaned), f))
        upper = np.isin(np.asarray(f.region), [0, 1, 2])  # head, torso, arms: what leaning saves
        hit = np.asarray(f.will_hit) & upper & (before < 0.5)
        assert np.all(after[hit] >= before[hit] - 1e-3)
        near = hit & (before < 0.3)  # paths within 30 cm: leaning gains a measurable distance
        assert np.mean(after[near] > before[near] + min_gain) > 0.9, np.mean(after[near] > before[near] + min_gain)


def test_turn_faces_away(sweep):
    character, motion, threats, res = sweep
    f = res.features
    turned = _rule_only(turn, character, res)
    from anticipax._src.threat import body_frame

    def face_angle(pose_turned):
        q0, p0 = ax.fk_transforms(character, res.clip_sustained)
        q1, _ = ax.fk_transforms(character, pose_turned)
        _, axes = jax.vmap(lambda q, p: body_frame(character, q, p))(q0, p0)
        h = character.rig.head
        # forward in the head's frame at the clip pose, carried to the turned pose
        fwd_local = quat.rotate(quat.conjugate(q0[:, h]), axes[:, 0])
        face = quat.rotate(q1[:, h], fwd_local)
        away = f.threat_dir_world
        fh = face.at[:, 1].set(0.0)
        ah = away.at[:, 1].set(0.0)
        cos = jnp.sum(fh * ah, -1) / (jnp.linalg.norm(fh, axis=-1) * jnp.linalg.norm(ah, axis=-1))
        return np.degrees(np.arccos(np.clip(np.asarray(cos), -1, 1)))

    before, after = face_angle(res.clip_sustained), face_angle(turned)
    horiz = np.linalg.norm(np.asarray(f.threat_dir_world)[:, [0, 2]], axis=1) > 0.5
    lateral = horiz & (before < 150) & (before > 10)  # not already facing away, not head-on
    assert np.all(after[horiz] <= before[horiz] + 1e-6)
    assert np.mean(after[lateral] < before[lateral] - 5) > 0.9


def test_recoil_pulls_hands_in_and_lowers_head(sweep):
    character, motion, threats, res = sweep
    recoiled = _rule_only(recoil, character, res)
    rig = character.rig

    def measures(pose):
        q, p = ax.fk_transforms(character, pose)
        chest = p[:, rig.spine[-1]]
        hands = jnp.linalg.norm(p[:, jnp.asarray(rig.hands)] - chest[:, None], axis=-1)
        shoulders = 0.5 * (p[:, rig.upper_arms[0], 1] + p[:, rig.upper_arms[1], 1])
        return np.asarray(hands), np.asarray(_head_point(character, pose)[:, 1] - shoulders)

    h0, head0 = measures(res.clip_sustained)
    h1, head1 = measures(recoiled)
    assert np.all(h1 < h0 - 1e-3)
    assert np.all(head1 < head0 - 1e-3)


def test_block_reaches_its_intercept(sweep):
    character, motion, threats, res = sweep
    info = res.block
    hands = np.asarray(res.hands_m)
    err = np.linalg.norm(hands - np.asarray(info.targets), axis=-1)
    np.testing.assert_allclose(np.asarray(info.error_m), err, atol=1e-12)
    w = np.asarray(info.weights)
    reach = np.asarray(info.reachable)
    hit = np.asarray(res.features.will_hit)[:, None]
    full = (w == 1.0) & hit
    ok = full & reach
    assert ok.sum() >= 40
    # the IK always lands; in the final pose joint limits may hold a hand back, and say so
    assert np.all(np.asarray(info.ik_error_m)[ok] < 0.02)
    assert np.mean(err[ok] < 0.02) > 0.85, np.sort(err[ok])[-10:]  # humanoid3d: 89 %, its shoulder limits hold the rest
    assert np.all(np.asarray(info.limited)[ok] == (err[ok] > 0.02))
    # unreachable: stretched toward it (the hand on the shoulder-target line, the arm straight)
    rig = character.rig
    q, p = jax.vmap(lambda pose: ax.fk_transforms(character, pose))(res.sustained)
    p = np.asarray(p)
    assert (full & ~reach).sum() >= 5, (full & ~reach).sum()  # the sweep has unreachable blocks to check
    for s in range(2):
        bad = full[:, s] & ~reach[:, s]
        if not bad.any():
            continue
        sh, el, wr = (p[bad, j] for j in (rig.upper_arms[s], rig.forearms[s], rig.hands[s]))
        to_t = np.asarray(info.targets)[bad, s] - sh
        to_h = wr - sh
        cos = np.sum(to_t * to_h, -1) / np.linalg.norm(to_t, axis=-1) / np.linalg.norm(to_h, axis=-1)
        arm = np.linalg.norm(el - sh, axis=-1) + np.linalg.norm(wr - el, axis=-1)
        assert np.mean(cos > 0.98) > 0.9 and np.mean(np.linalg.norm(to_h, axis=-1) > 0.97 * arm) > 0.9


def test_effects_grow_with_threat_size(sweep):
    """Lean (trunk tilt), turn (neck rotation) and recoil (hand-to-chest distance) are
    monotone in the threat's relative size, all else equal."""
    character, motion, threats, res = sweep
    rig = character.rig
    sizes = jnp.linspace(0.2, 4.0, 12)

    def effects(feats, clip, size):
        f = eqx.tree_at(lambda f: f.size_rel_head, feats, size)
        P = lambda rule: ax.Pose(clip.root_position, apply_offsets(clip.rotations, rule(character, clip, f, RuleParams())))
        q0, p0 = ax.fk_transforms(character, clip)
        ql, pl = ax.fk_transforms(character, P(lean))
        qt, _ = ax.fk_transforms(character, P(turn))
        _, pr = ax.fk_transforms(character, P(recoil))
        top = rig.spine[-1]
        return (quat.angle_between(q0[top], ql[top]),  # the trunk's total tilt
                quat.angle_between(q0[rig.neck], qt[rig.neck]),
                -jnp.linalg.norm(pr[rig.hands[0]] - pr[rig.spine[-1]]))

    fn = jax.jit(jax.vmap(jax.vmap(effects, in_axes=(None, None, 0)), in_axes=(0, 0, None)))
    idx = np.arange(0, 256, 8)
    take = lambda tree: jax.tree_util.tree_map(lambda x: x[idx], tree)
    out = fn(take(res.features), take(res.clip_sustained), sizes)
    for name, v in zip(("lean", "turn", "recoil"), out):
        d = np.diff(np.asarray(v), axis=1)
        assert np.all(d >= -1e-9), (name, d.min())
        assert np.mean(np.asarray(v)[:, -1] > np.asarray(v)[:, 0] + 1e-3) > 0.6, name


def test_mirrored_threat_gives_mirrored_pose():
    character, _ = ax.load_default()
    J = character.num_joints
    # a symmetric clip: standing in the rest pose
    T = 60
    motion = ax.Motion(np.tile([0.0, 0.88, 0.0], (T, 1)), np.tile([1.0, 0.0, 0.0, 0.0], (T, J, 1)), 1 / 30)
    names = character.joint_names
    pairs = [(names.index(n), names.index(n.replace("right", "left"))) for n in names if n.startswith("right")]
    fn = jax.jit(anticipate)
    for p, v, r in (([2.5, 1.4, 1.0], [-7.0, 0.3, -2.5], 0.12), ([-1.0, 1.2, 2.0], [2.0, 0.0, -6.0], 0.3),
                    ([1.5, 0.6, -0.7], [-5.0, 0.5, 2.5], 0.08)):
        a = fn(character, motion, Threat(p, v, r, 1.0, 0.2))
        b = fn(character, motion, Threat([p[0], p[1], -p[2]], [v[0], v[1], -v[2]], r, 1.0, 0.2))
        assert bool(a.features.will_hit)
        for pa, pb in ((a.startle, b.startle), (a.sustained, b.sustained)):
            m = mirror_pose(character, pa, pairs)
            d = np.abs(np.abs(np.sum(np.asarray(m.rotations) * np.asarray(pb.rotations), -1)) - 1)
            assert d.max() < 1e-9, d
            np.testing.assert_allclose(np.asarray(m.root_position), np.asarray(pb.root_position), atol=1e-12)


def test_gradients_match_finite_differences(default_character):
    character, motion = default_character
    rng = np.random.default_rng(3)
    w = jnp.asarray(rng.normal(size=(character.num_joints, 3)))

    def loss(params, p0, v0, radius):
        a = anticipate(character, motion, Threat(p0, v0, radius, 1.0, 0.2), params)
        return jnp.sum(ax.fk(character, a.sustained) * w) + jnp.sum(ax.fk(character, a.startle) * w)

    # one compiled program gives the gradient and the values the differences are taken of
    value_and_grad = jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2, 3)))
    loss = lambda *a: value_and_grad(*a)[0]
    params = RuleParams()
    for p0, v0, r in (([2.5, 1.4, -0.6], [-7.0, 0.2, 1.5], 0.12), ([0.5, 1.1, 2.5], [-0.5, 0.0, -6.0], 0.25)):
        args = (params, *(jnp.asarray(x, jnp.float64) for x in (p0, v0, r)))  # strong types: one compile
        g = value_and_grad(*args)[1]
        leaves = jax.tree_util.tree_leaves(g)
        assert all(np.all(np.isfinite(np.asarray(x))) for x in leaves)
        # every RuleParams field, one at a time, against central differences
        gp = g[0]
        for name in params.__dataclass_fields__:
            h = 1e-6 * max(1.0, abs(float(getattr(params, name))))
            plus = eqx.tree_at(lambda p: getattr(p, name), params, getattr(params, name) + h)
            minus = eqx.tree_at(lambda p: getattr(p, name), params, getattr(params, name) - h)
            fd = (loss(plus, *args[1:]) - loss(minus, *args[1:])) / (2 * h)
            an = float(getattr(gp, name))
            assert abs(an - float(fd)) <= 1e-4 * (1 + abs(float(fd))), (name, an, float(fd))
        # the threat: directional derivatives along random directions, central differences
        for _ in range(3):
            dirs = [jnp.asarray(rng.normal(size=np.shape(x))) for x in args[1:]]
            h = 1e-6
            plus = [x + h * d for x, d in zip(args[1:], dirs)]
            minus = [x - h * d for x, d in zip(args[1:], dirs)]
            fd = float(loss(params, *plus) - loss(params, *minus)) / (2 * h)
            an = sum(float(jnp.sum(gx * d)) for gx, d in zip(g[1:], dirs))
            assert abs(an - fd) <= 1e-4 * (1 + abs(fd)), (an, fd)


def test_clear_miss_leaves_the_clip(default_character):
    character, motion = default_character
    th = Threat([2.0, 1.4, 3.0], [-8.0, 0.0, 0.0], 0.1, 0.5, 0.2)  # passes 3 m to the side
    # the public pose pair from the same compiled program as the full anticipation (one compile)
    a, (s, u) = jax.jit(lambda *x: (anticipate(*x), ax.anticipation_poses(*x)))(character, motion, th)
    assert not bool(a.features.will_hit)
    assert float(a.features.closest_distance_m) > 2.0
    np.testing.assert_array_equal(np.asarray(a.sustained.rotations), np.asarray(a.clip_sustained.rotations))
    np.testing.assert_array_equal(np.asarray(a.startle.rotations), np.asarray(a.clip_startle.rotations))
    np.testing.assert_allclose(np.asarray(u.rotations), np.asarray(a.clip_sustained.rotations), atol=1e-12)
    np.testing.assert_allclose(np.asarray(s.rotations), np.asarray(a.clip_startle.rotations), atol=1e-12)
