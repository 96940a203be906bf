"""Balance over 1024-threat sweeps on humanoid3d and the CMU rig, measured independently of the
solver (kinematics module, numpy), foot planting, the bracing target, gradients against finite
differences, the two solvers against each other, a numpy second implementation, and float32."""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import anticipax as ax
from anticipax._src.motion import sample
from anticipax import RuleParams
import reference
from helpers import joint_limit_excess, limits_rotvec, sweep_results as _sweep_results

from anticipax._src import balance as B, support as S


@functools.lru_cache(maxsize=None)
def _balanced(which):
    """The rules' 1024-threat sweep (shared with tests/test_rules.py), balanced."""
    character, motion, threats, ant = _sweep_results(which)
    bal = jax.jit(jax.vmap(lambda a: ax.balance_anticipation(character, motion, a)))(ant)
    return character, motion, threats, ant, bal


@pytest.fixture(scope="module", params=["humanoid3d", "cmu"])
def balanced(request):
    return _balanced(request.param)


def _kinds(ant, bal):
    yield "startle", ant.startle, bal.startle, bal.support_startle, bal.desired_com_startle
    yield "sustained", ant.sustained, bal.sustained, bal.support_sustained, bal.desired_com_sustained


def test_sweep_meets_the_targets(balanced):
    """Every element converges in at most 3 steps with the projected COM within 0.1 mm of the
    target, every sole contact point within 1e-14 m of where it is planted and the head within
    0.1 mm of its target (docs/guide/balance.md); all finite; the ``converged`` flag says exactly
    which met the solver's tolerances. Measured by the numpy reference (tests/reference.py), not
    the solver's own numbers, which must agree with it."""
    character, motion, threats, ant, bal = balanced
    rig = character.rig
    for kind, rule_pose, res, support, target in _kinds(ant, bal):
        assert np.all(np.isfinite(np.asarray(res.pose.rotations))) and np.all(np.isfinite(np.asarray(res.pose.root_position)))
        qw, pw = reference.fk(character.skeleton, np.asarray(res.pose.root_position), np.asarray(res.pose.rotations))
        com_err = np.linalg.norm(reference.com(character, qw, pw)[:, [0, 2]] - np.asarray(target), axis=-1)
        soles = reference.soles(character, qw, pw)
        want = reference.sole_points(character, support.rotations, support.positions_m)  # where they are planted
        foot_err = np.max(np.linalg.norm(soles - want, axis=-1), axis=(-1, -2))
        # the head's target: where the rules put it (stood on the support), moved with the pelvis
        stood = jax.vmap(lambda p, s: S.ground_pose(character, p, s))(rule_pose, support)
        p_in = reference.fk(character.skeleton, np.asarray(stood.root_position), np.asarray(stood.rotations))[1]
        head_target = p_in[:, rig.head] + (pw[:, rig.pelvis] - p_in[:, rig.pelvis])
        head_err = np.linalg.norm(pw[:, rig.head] - head_target, axis=-1)
        for name, err, tol in (("COM", com_err, 1e-4), ("feet", foot_err, 1e-14), ("head", head_err, 1e-4)):
            assert err.max() <= tol, f"{kind}: {name} off by up to {err.max():.3g} m (tolerance {tol:g})"
        np.testing.assert_allclose(np.asarray(res.com_error_m), com_err, atol=1e-9)
        np.testing.assert_allclose(np.asarray(res.foot_error_m).max(-1), foot_err, atol=1e-9)
        np.testing.assert_allclose(np.asarray(res.head_error_m), head_err, atol=1e-9)
        conv = np.asarray(res.converged)
        assert np.array_equal(conv, (com_err <= 1e-4) & (foot_err <= 1e-4) & (np.asarray(res.head_error_m) <= 1e-3))
        assert conv.all(), f"{kind}: {conv.mean():.1%} converged"
        steps = np.asarray(res.steps)
        assert steps.max() <= 3, f"{kind}: steps mean {steps.mean()}, max {steps.max()}"


def test_sweep_keeps_joint_limits(balanced):
    """Joint limits (widened to include the rule pose, as the rules' are) hold for >= 99 % of
    balanced poses at every joint whose rule pose is inside them, read as the limits read them
    (scipy, here: of the rotation from their centre, the reference pose's for the anatomical
    defaults of a BVH rig). How far the others go on (a placed foot turns its ankle to the
    landing orientation) is reported in ``limit_excess_rad``, checked here against an
    independent computation."""
    character, motion, threats, ant, bal = balanced
    lo, hi = np.asarray(character.limits.lo), np.asarray(character.limits.hi)
    for kind, rule_pose, res, _, _ in _kinds(ant, bal):
        excess = _per_joint_excess(character, res.pose.rotations, rule_pose.rotations)
        ref = limits_rotvec(character, rule_pose.rotations)
        inside = np.all((ref >= lo - 1e-9) & (ref <= hi + 1e-9), -1)  # (N, J)
        worst = np.where(inside, excess, 0.0).max(-1)
        assert np.mean(worst <= 1e-6) >= 0.99, f"{kind}: limits broken in {np.mean(worst > 1e-6):.1%}"
        if "humanoid3d" in character.limits.source:
            assert np.mean(excess.max(-1) <= 1e-6) >= 0.99
        np.testing.assert_allclose(np.asarray(res.limit_excess_rad), excess.max(-1), atol=1e-9)


def _per_joint_excess(character, rotations, reference):
    """Each joint's largest excursion ``(..., J)`` past the limits widened to include
    ``reference``, in numpy and scipy."""
    ref = limits_rotvec(character, reference)
    rv = limits_rotvec(character, rotations, near=ref)  # the nearest branch first, as on a tie
    lo = np.minimum(np.asarray(character.limits.lo), ref)
    hi = np.maximum(np.asarray(character.limits.hi), ref)
    return joint_limit_excess(character, rv, lo, hi)


def _sole_heights(character, pose):
    return np.asarray(ax.foot_contact_points(character, pose))[..., 1].min(-1)


def test_plant_feet_holds_lands_and_levels(default_character):
    """Both feet go down flat (heel and toe at one height) on the clip's own floor (its lowest sole
    point, measured here over every frame): a grounded foot where the clip has it, turned about
    its lowest sole point so that point does not slide; a lifted one where the clip lands it in the
    look-ahead; with no look-ahead a lifted one is levelled where it is and dropped."""
    character, motion = default_character
    params = RuleParams()
    ts = np.arange(motion.num_frames - 8) * motion.frame_time_s
    h = _sole_heights(character, sample(motion, jnp.asarray(ts)))  # (T, 2)
    all_soles = np.asarray(ax.foot_contact_points(character, motion))
    floor = all_soles[..., 1].min()
    free = params.free_foot_height_m
    # a time when one foot is well up and lands within the look-ahead
    cand = [i for i in range(len(ts)) if h[i, 0] > floor + free + 0.03 and (h[i:i + 6, 0] <= floor + free).any()
            and h[i, 1] <= floor + free]
    assert cand, "the walk clip should have a swing phase of the left foot"
    t = float(ts[cand[0]])
    sup = S.plant_feet(character, motion, t, params)
    feet = list(character.rig.feet)
    assert np.asarray(sup.placed).tolist() == [True, False]
    pts = np.asarray(sup.contact_points(character))  # (2, P, 3)
    # flat, on the floor (the program samples the clip for it: within 5 mm of the true lowest)
    assert np.ptp(pts[..., 1], axis=-1).max() < 1e-9
    assert np.abs(pts[..., 1] - floor).max() < 0.005, pts[..., 1] - floor
    # the held foot: its lowest sole point in the clip stays put on the ground plane (1 mm)
    clip_pts = np.asarray(ax.foot_contact_points(character, sample(motion, t)))
    low = clip_pts[1, np.argmin(clip_pts[1, :, 1])]
    assert np.linalg.norm(pts[1, :, [0, 2]].T - low[[0, 2]], axis=-1).min() < 1e-3
    # the landing foot: where the clip puts it in one of the look-ahead samples (levelling turns
    # it about its lowest point, which moves its joint by under 3 cm)
    k_ts = t + np.asarray(params.plant_lookahead_s) * np.linspace(0, 1, S.PLANT_SAMPLES)
    pos = np.asarray(ax.fk(character, sample(motion, jnp.asarray(k_ts))))[:, feet[0]]
    d = np.linalg.norm(pos[:, [0, 2]] - np.asarray(sup.positions_m[0])[[0, 2]], axis=-1)
    assert d.min() < 0.03 and d.argmin() > 0, d
    # no look-ahead: levelled where it is and dropped
    sup0 = S.plant_feet(character, motion, t, eqx.tree_at(lambda r: r.plant_lookahead_s, params, jnp.asarray(0.0)))
    pts0 = np.asarray(sup0.contact_points(character))
    assert np.abs(pts0[0, :, 1] - floor).max() < 0.005
    p = np.asarray(ax.fk(character, sample(motion, t)))
    assert np.linalg.norm(np.asarray(sup0.positions_m[0])[[0, 2]] - p[feet[0]][[0, 2]]) < 0.03


def test_desired_com_braces_toward_the_threat(balanced):
    """The target is the mean of the planted soles' contact points plus brace_shift_m toward where
    the threat comes from (horizontal), computed here in numpy."""
    character, motion, threats, ant, bal = balanced
    pts = np.asarray(bal.support_sustained.contact_points(character))  # (N, 2, P, 3)
    centre = pts[..., [0, 2]].reshape(len(pts), -1, 2).mean(1)
    toward = -np.asarray(ant.features.threat_dir_world)[:, [0, 2]]
    toward /= np.linalg.norm(toward, axis=-1, keepdims=True)
    hit = np.asarray(ant.features.will_hit)[:, None]
    want = centre + np.where(hit, float(RuleParams().brace_shift_m), 0.0) * toward
    np.testing.assert_allclose(np.asarray(bal.desired_com_sustained), want, atol=1e-12)


def test_gradient_matches_finite_differences():
    """d(balanced pelvis position, knee rotation) / d(brace shift, a rule's chest turn, a planted
    foot's x) by reverse mode (what tuning uses) against central differences, float64, solved to
    1e-11 m. (The brace shift reaches the solve through the desired COM, the chest turn through
    the rule pose, the foot through the support.) Forward mode shares the implicit JVP rule."""
    solver = "gauss-newton"
    character, motion, _, ant = _sweep_results("humanoid3d")  # the rules' sweep, already computed
    a = jax.tree_util.tree_map(lambda x: x[3], ant)
    support = S.plant_feet(character, motion, a.sustained_time_s)
    knee, chest = character.rig.shins[0], character.rig.spine[-1]
    from anticipax import quaternion as quat

    def out(theta):
        params = eqx.tree_at(lambda r: r.brace_shift_m, RuleParams(), theta[0])
        turn = quat.from_axis_angle(jnp.asarray([0.0, 1.0, 0.0]), theta[1])
        pose = eqx.tree_at(lambda p: p.rotations, a.sustained, a.sustained.rotations.at[chest].set(
            quat.multiply(turn, a.sustained.rotations[chest])))
        sup = eqx.tree_at(lambda s: s.positions_m, support, support.positions_m.at[0, 0].add(theta[2]))
        d = S.desired_com(character, sup, a.features, params)
        res = B.balance(character, pose, sup, d, solver=solver, com_tol_m=1e-11, max_steps=60)
        return jnp.concatenate([res.pose.root_position, res.pose.rotations[knee]])

    theta = jnp.asarray([0.03, 0.0, 0.0])
    both = jax.jit(lambda th: (out(th), jax.jacrev(out)(th)))  # one program: values and reverse mode
    f = lambda th: both(th)[0]
    J_rev = np.asarray(both(theta)[1])
    h = 1e-5
    J_fd = np.stack([(np.asarray(f(theta.at[i].add(h))) - np.asarray(f(theta.at[i].add(-h)))) / (2 * h) for i in range(3)], -1)
    assert np.abs(J_fd).max() > 1e-1  # the outputs do move
    np.testing.assert_allclose(J_rev, J_fd, rtol=1e-5, atol=1e-7)


def _sub_batch(which, n):
    character, motion, threats, ant, bal = _balanced(which)
    take = lambda tree: jax.tree_util.tree_map(lambda x: x[:n], tree)
    return character, take(ant.sustained), take(bal.support_sustained), take(bal.desired_com_sustained), take(bal.sustained)


def test_solvers_agree():
    """optimistix BFGS and the secant (Broyden) search reach the same pelvis as the Gauss-Newton
    default (to 0.2 mm, which bounds both tolerances) on 16 sweep problems, from the rules' pose
    (no warm start)."""
    character, poses, supports, targets, ref = _sub_batch("humanoid3d", 16)
    for solver in ("bfgs", "broyden"):
        res = jax.jit(jax.vmap(lambda p, s, d: B.balance(character, p, s, d, solver=solver)))(poses, supports, targets)
        assert np.all(np.asarray(res.converged))
        np.testing.assert_allclose(np.asarray(res.pose.root_position), np.asarray(ref.pose.root_position), atol=2e-4)


def test_float32_meets_the_same_targets():
    """In float32 (inputs cast, strict promotion still on) 64 sweep problems meet 0.5 mm COM and
    feet and 1 cm head (docs/guide/balance.md), converged, against the float64 solution within
    0.5 mm."""
    character, poses, supports, targets, ref = _sub_batch("humanoid3d", 64)
    f32 = lambda tree: jax.tree_util.tree_map(lambda x: x.astype(jnp.float32) if jnp.issubdtype(x.dtype, jnp.floating) else x, tree)
    res = jax.jit(jax.vmap(lambda p, s, d: B.balance(character, p, s, d, com_tol_m=5e-4, foot_tol_m=5e-4)))(
        f32(poses), f32(supports), f32(targets))
    assert res.pose.rotations.dtype == jnp.float32
    assert np.all(np.asarray(res.converged))
    assert np.all(np.asarray(res.com_error_m) <= 5e-4) and np.all(np.asarray(res.foot_error_m) <= 5e-4)
    assert np.all(np.asarray(res.head_error_m) <= 1e-2)
    np.testing.assert_allclose(np.asarray(res.pose.root_position, np.float64), np.asarray(ref.pose.root_position), atol=5e-4)


def test_bad_arguments_are_named(default_character):
    character, motion = default_character
    pose = sample(motion, 0.5)
    sup = S.plant_feet(character, motion, 0.5)
    with pytest.raises(ValueError, match="solver must be one of gauss-newton, broyden, bfgs; got 'newton'"):
        B.balance(character, pose, sup, jnp.zeros(2), solver="newton")
    with pytest.raises(ValueError, match="max_steps must be a positive integer; got 0"):
        B.balance(character, pose, sup, jnp.zeros(2), max_steps=0)
    with pytest.raises(ValueError, match="derivative must be one of jvp, vjp; got 'reverse'"):
        B.balance(character, pose, sup, jnp.zeros(2), derivative="reverse")
    with pytest.raises(ValueError, match="derivative must be one of jvp, vjp; got 'reverse'"):
        ax.respond(character, motion, ax.aimed_threat(character, motion, "front", "head"), derivative="reverse")
    with pytest.raises(ValueError, match=r"desired_com must be \(x, z\): 2 numbers"):
        B.balance(character, pose, sup, jnp.zeros(3))


def test_numpy_objective_and_search_agree():
    """Against an independent numpy implementation (benchmarks/numpy_balance.py), built from the
    pose, the support and the targets with numpy FK: the search's problem (poles, reaches, the
    input's world transforms) equals the package's to 1e-12; the JAX residuals equal the numpy
    ones at the start and at pelvis positions around it, to 1e-9 m; and scipy's least squares on
    the numpy residuals finds the pelvis the package's search finds, within 0.3 mm (both stop at
    0.1 mm of COM), wherever the package's search (the sweep's, balance_anticipation's) met its
    COM tolerance, and the numpy COM there is within that tolerance."""
    import pathlib
    import sys

    from scipy.optimize import least_squares

    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "benchmarks"))
    from numpy_balance import NumpyBalance, numpy_problem, problem_dict

    follow = 1.0  # as the sweep's balance_anticipation has it (RuleParams.head_follow)
    for which in ("humanoid3d", "cmu"):
        character, poses, supports, targets, solved = _sub_batch(which, 6)
        rig = character.rig

        def problem(p, s, d):
            stood = S.ground_pose(character, p, s)
            return stood, B._make_problem(character, stood, s, d, ax.fk(character, stood)[rig.head], jnp.asarray(follow))

        stood, probs = jax.jit(jax.vmap(problem))(poses, supports, targets)
        rng = np.random.default_rng(0)
        resid = jax.jit(lambda pr, x: B._residuals(character, pr, x)[0])
        converged = 0
        for i in range(6):
            one = lambda tree: jax.tree_util.tree_map(lambda x: np.asarray(x[i]), tree)
            pose, sup, pr = one(stood), one(supports), jax.tree_util.tree_map(lambda x: x[i], probs)
            tr = None if pose.translations is None else pose.translations
            head = reference.fk(character.skeleton, pose.root_position, pose.rotations, tr)[1][rig.head]
            mine = numpy_problem(character, pose.rotations, pose.root_position, tr, sup.positions_m, sup.rotations,
                                 np.asarray(targets[i]), head, follow)
            theirs = problem_dict(pr)
            for key, value in mine.items():
                if value is not None:
                    np.testing.assert_allclose(value, theirs[key], rtol=0, atol=1e-12, err_msg=f"{which} {i} {key}")
            nb = NumpyBalance(character, mine)
            x0 = mine["p0"][rig.pelvis][[0, 2]]
            for dx in [np.zeros(2), *rng.normal(0, 0.05, (3, 2))]:
                np.testing.assert_allclose(np.asarray(resid(pr, jnp.asarray(x0 + dx))), nb.residuals(x0 + dx), atol=1e-9)
            if float(solved.com_error_m[i]) <= 1e-4:
                converged += 1
                fit = least_squares(nb.residuals, x0, xtol=1e-12, ftol=1e-12, gtol=1e-12)
                out = one(solved.pose)
                xz = reference.fk(character.skeleton, out.root_position, out.rotations, tr)[1][rig.pelvis][[0, 2]]
                assert np.linalg.norm(xz - fit.x) <= 3e-4, (which, i, xz, fit.x)
                assert np.linalg.norm(nb.residuals(xz)) <= 1e-4 + 1e-9, (which, i)
        assert converged >= 4, (which, converged)


def test_head_follow_zero_holds_the_head_in_the_world():
    """``head_follow=0`` holds the head where the rules put it in the world (stood on the
    support), not moved with the pelvis: on 64 sweep problems every converged element has its
    head within 1 mm of that point (the numpy reference's FK) while its pelvis moved centimetres;
    the others report their miss in ``head_error_m`` exactly; and some cannot hold it (the rules'
    mid-stride poses: docs/guide/balance.md)."""
    character, poses, supports, targets, _ = _sub_batch("humanoid3d", 64)
    rig = character.rig
    res = jax.jit(jax.vmap(lambda p, s, d: B.balance(character, p, s, d, head_follow=0.0)))(poses, supports, targets)
    stood = jax.vmap(lambda p, s: S.ground_pose(character, p, s))(poses, supports)
    p_in = reference.fk(character.skeleton, np.asarray(stood.root_position), np.asarray(stood.rotations))[1]
    p_out = reference.fk(character.skeleton, np.asarray(res.pose.root_position), np.asarray(res.pose.rotations))[1]
    head_err = np.linalg.norm(p_out[:, rig.head] - p_in[:, rig.head], axis=-1)
    shift = np.linalg.norm((p_out[:, rig.pelvis] - p_in[:, rig.pelvis])[:, [0, 2]], axis=-1)
    conv = np.asarray(res.converged)
    np.testing.assert_allclose(np.asarray(res.head_error_m), head_err, atol=1e-9)
    assert 0 < conv.sum() < 64, conv.sum()
    assert head_err[conv].max() <= 1e-3, head_err[conv].max()
    assert shift[conv].max() > 0.01, shift[conv].max()  # the pelvis moved; the head did not
    assert np.all(np.isfinite(np.asarray(res.pose.rotations)))


def test_the_pelvis_height_is_continuous_where_the_spine_runs_out_of_reach():
    """The pelvis height the balance builds (``balance._pelvis_position``) is a continuous function
    of the head's target, where the spine's reach runs out. The head target is put ``e`` beyond
    the spine's reach along the pelvis-to-head line (float64, humanoid3d's sweep pose). With the
    head following the pelvis wholly (``head_follow`` 1, the default, and 0.999), a raise cannot
    help the head, and for ``e`` within a micrometre the height stays what it is with the head well
    within reach, to 1e-9 m (1e-6 m at 0.999, where the raise has almost faded); before, ``e`` of
    1e-7 m raised the pelvis by 3.5 mm (as far as the legs let it). With ``head_follow`` 0.5 and ``e`` from 0 to 15 cm,
    the pelvis rises for the head (more than 1 mm: the legs' reach caps it), and where the raise
    the head asks for runs past the tenth of the stature that counts as out of reach it falls back
    to none: it moves by less than 0.5 mm per 0.1 mm of ``e`` (it jumped by the whole raise, 3.5 mm)."""
    from anticipax import quaternion as quat

    character, motion, _, ant = _sweep_results("humanoid3d")
    a = jax.tree_util.tree_map(lambda x: x[3], ant)
    support = S.plant_feet(character, motion, a.sustained_time_s)
    pose = S.ground_pose(character, a.sustained, support)
    rig = character.rig
    _, p0 = ax.fk_transforms(character, pose)
    probe = B._make_problem(character, pose, support, jnp.zeros(2), p0[rig.head], jnp.asarray(1.0))
    pelvis = np.asarray(p0[rig.pelvis])
    n = np.asarray(p0[rig.head]) - pelvis
    n /= np.linalg.norm(n)
    R = float(probe.trunk_reach)

    @jax.jit
    def height(e, follow):
        prob = B._make_problem(character, pose, support, jnp.zeros(2), jnp.asarray(pelvis) + (R + e) * jnp.asarray(n),
                               follow)
        x, _ = B._pelvis_position(character, prob, prob.p0[rig.pelvis, jnp.asarray([0, 2])], quat.identity((), e.dtype))
        return x[1]

    tiny = jnp.linspace(-1e-6, 1e-6, 81)
    for follow, tol in ((1.0, 1e-9), (0.999, 1e-6)):
        # the height with the head well within reach (the legs' caps, not the head, set it)
        y0 = float(height(jnp.asarray(-0.05), jnp.asarray(follow)))
        ys = np.asarray(jax.vmap(lambda e: height(e, jnp.asarray(follow)))(tiny))
        assert np.abs(ys - y0).max() < tol, (follow, np.abs(ys - y0).max())
    y0 = float(height(jnp.asarray(-0.05), jnp.asarray(0.5)))
    wide = jnp.linspace(0.0, 0.15, 1501)  # 0.1 mm apart
    ys = np.asarray(jax.vmap(lambda e: height(e, jnp.asarray(0.5)))(wide))
    assert np.abs(np.diff(ys)).max() < 5e-4, np.abs(np.diff(ys)).max()  # the raise's slope is 1 / (1 - 0.5)
    assert ys.max() - y0 > 1e-3, ys.max() - y0  # it does raise the pelvis for the head, as far as the legs reach
    assert abs(ys[-1] - y0) < 1e-4, ys[-1] - y0  # and keeps the height once out of reach


def test_a_knee_the_clip_overextends_still_bends_forward_over_the_toes(default_character):
    """A clip that overextends a knee a little (the cycled humanoid3d run: 0.21 rad past
    straight) widens the knee's limits past zero (``with_clip_range``); the knee's bend direction
    is the side of zero its range lies on, so the planted legs bend their knees forward as the
    character's own limits have them. Each response's knees bend (signed about the hinge, humanoid3d's
    knees bend negatively) at most as far past straight as the clip's own, to 1e-6 rad. Before,
    the direction was the sign of the widened upper limit: every leg planted from the run bent its
    knee backward, up to 2.3 rad, and swivelled its hip half a turn to point it forward. And a
    knee whose foot the response puts far from the pose's (a planted foot under a run's swinging
    leg) swivels over the toes of its foot, not toward the pose's own knee, and never half a turn
    between frames: hips and knees stay within the limits widened by the clip, to 1e-6 rad (the
    pose's pole twisted the hips 1.2 to 2.1 rad past them in four of these five responses)."""
    from anticipax._src.ik import bend_axes
    from anticipax._src.limits import limit_excess, read_rotvec, with_clip_range

    character, _ = default_character
    _, run = ax.load_default("run")
    run = ax.cycle(run, 3.0)
    knees = tuple(character.rig.shins)
    axes = np.abs(np.asarray(character.skeleton.hinge_axes))[list(knees)]
    angle = lambda rot: np.sum(np.asarray(read_rotvec(character, jnp.asarray(rot)))[..., knees, :] * axes, -1)
    over = float(np.max(angle(run.rotations)))
    widened = with_clip_range(character, jnp.asarray(run.rotations))
    assert over > 0.1 and float(np.max(np.sum(np.asarray(widened.limits.hi)[list(knees)] * axes, -1))) > 0.1
    q, _ = ax.fk_transforms(character, run.pose(0))
    np.testing.assert_array_equal(np.asarray(bend_axes(widened, q, knees)), np.asarray(bend_axes(character, q, knees)))
    engaged = 0
    for k, (where, target, t_a) in enumerate([("front", "chest", 0.6), ("left", "head", 1.1), ("back-right", "belly", 1.5),
                                              ("right", "chest", 0.9), ("front-left", "head", 1.3)]):
        threat = ax.aimed_threat(character, run, where, target, appear_time_s=t_a)
        r = ax.respond(character, run, threat)
        engaged += bool(r.timeline.active)
        assert float(np.max(angle(r.motion.rotations))) <= over + 1e-6, k
        excess = np.asarray(jax.vmap(limit_excess, in_axes=(None, 0, 0))(widened, run.rotations, r.motion.rotations))
        assert float(np.max(excess[:, list(character.rig.thighs) + list(knees)])) <= 1e-6, k
    assert engaged >= 4


def test_lower_m_lowers_the_pelvis_by_that_much_with_the_feet_planted():
    """``balance(..., lower_m=)`` (what a response plans ahead of the legs' reach) lowers the
    pelvis's input height. On eight of the sweep's sustained poses (humanoid3d, float64), whose
    legs mostly cannot reach their planted feet from the rules' height: ``leg_lowering`` says how
    far the legs lower it, and balance without ``lower_m`` stands the pelvis that far below the
    input (within 5 mm: the soft min, and the search moves the pelvis a little); lowered 2 and 4
    cm beyond that, where both legs reach, the two pelvises stand 2 cm apart (1e-9 m), the COM
    on its target (0.1 mm) and every sole point where it is planted (1e-12 m), by the numpy
    reference's FK."""
    character, motion, _, ant = _sweep_results("humanoid3d")
    rig = character.rig
    owns = []
    solve = jax.jit(lambda p, s, d, lo: B.balance(character, p, s, d, lower_m=lo))  # lower_m 0: the default
    for i in range(8):
        a = jax.tree_util.tree_map(lambda x: x[i], ant)
        support = S.plant_feet(character, motion, a.sustained_time_s)
        pose = S.ground_pose(character, a.sustained, support)
        target = np.asarray(ax.com(character, pose))[[0, 2]]
        p_in = reference.fk(character.skeleton, np.asarray(pose.root_position)[None], np.asarray(pose.rotations)[None])[1]
        y_in = p_in[0, rig.pelvis, 1]
        own = float(B.leg_lowering(character, pose, support, jnp.asarray(p_in[0, rig.pelvis, [0, 2]])))
        owns.append(own)
        out = {}
        for extra in (0.0, 0.02, 0.04):
            res = solve(pose, support, jnp.asarray(target), jnp.asarray(own + extra if extra else 0.0))
            qw, pw = reference.fk(character.skeleton, np.asarray(res.pose.root_position)[None],
                                  np.asarray(res.pose.rotations)[None])
            com_err = np.linalg.norm(reference.com(character, qw, pw)[0, [0, 2]] - target)
            soles = reference.soles(character, qw, pw)[0]
            want = reference.sole_points(character, np.asarray(support.rotations)[None],
                                         np.asarray(support.positions_m)[None])[0]
            assert com_err < 1e-4 and np.abs(soles - want).max() < 1e-12, (i, extra, com_err)
            out[extra] = pw[0, rig.pelvis, 1]
        assert abs((y_in - out[0.0]) - own) < 5e-3, (i, y_in - out[0.0], own)
        np.testing.assert_allclose(out[0.02] - out[0.04], 0.02, atol=1e-9)
    assert max(owns) > 0.01, owns  # the sweep's poses do need lowering
