"""Balance: move the pelvis so the projected centre of mass reaches its target, the feet planted
where :mod:`~anticipax._src.support` put them.

From the method (../shared/reference/seed-anticipation-sketch.txt): *"A numerical optimization
adjusts the character's pelvis to move the COM toward a desired value, while maintaining the pose
created by the rules"*; our balancing algorithm *"treats the pelvis as the end effector of three IK chains rooted at
the head and each foot and we perform a quasi-Newton based search that adjusts the position of the
pelvis"*.

Here the unknown is the pelvis's ground position ``(x, z)``; its height follows. For each
``(x, z)`` the pose is rebuilt analytically: the height is the input's, raised where the spine
could not reach the head and capped where a leg could not reach its foot (soft min and max); the
chain pelvis -> top spine joint -> head is solved by two-bone IK so the head reaches its target
(the pelvis turns and the top spine joint bends; the spine joints between move as one); then each
leg (hip -> knee -> ankle) by two-bone IK so the ankle reaches its planted position, and the foot
turns to its planted orientation. Every other joint keeps the local rotation the rules gave it.
The residual is the projected COM minus the desired point: two equations in two unknowns, solved
by one of :data:`SOLVERS` (:mod:`~anticipax._src.solver`), differentiated implicitly at the
solution.

The head target moves ``head_follow`` of the pelvis's displacement: 1 (the default in
:class:`~anticipax.rules.RuleParams`) keeps the upper body's posture over the pelvis, 0 holds
the head where the rules put it in the world. The method's wording is the second, but with both
feet and the head fixed and a straight spine and legs the pelvis can hardly move, and mid-stride
poses need COM shifts of 10-15 cm (see the README).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx
from jaxtyping import Array, Bool, Float, Int

from . import quaternion as quat
from .character import upper_body_mask
from .ik import ARM_SOFT_REACH, apply_offsets, bend_axes, compose_world, soft_reach, two_bone_ik
from .limits import max_limit_excess
from .kinematics import com, fk_transforms, foot_contact_points, ground
from .maths import put_rows, safe_normalize, smoothstep, softmin, take_rows
from .motion import Pose
from .solver import DERIVATIVES, solve
from .support import Support, ground_pose
from .rig import needs_roles

__all__ = ["balance", "BalanceResult", "moving_fraction", "SOLVERS", "DEFAULT_SOLVER"]

#: The pelvis searches on offer: ``"gauss-newton"`` (Levenberg-Marquardt-damped Gauss-Newton on
#: the residuals, one linearisation per step, written here), ``"broyden"`` (the same damped
#: steps with the Jacobian estimated by Broyden's secant updates from the moving mass fraction:
#: no derivatives in the loop, so about half the program and half the compile time; what
#: :func:`~anticipax.respond` uses) and ``"bfgs"`` (optimistix's quasi-Newton on half the squared
#: residual norm, as the method describes).
SOLVERS = ("gauss-newton", "broyden", "bfgs")
DEFAULT_SOLVER = "gauss-newton"


_LEG_REACH_MARGIN = 0.003  # of the leg's length: a planted leg never locks perfectly straight
_SOFTNESS = 0.001  # of stature: how softly the pelvis height meets the legs' and spine's reach
_HEIGHT_PASSES = 2  # height -> spine -> pelvis turn -> hips -> height
#: of stature: a knee's swivel pole leans over its foot's toes by this much, so that a leg near
#: straight (whose own bend direction is noise) swivels its knee over its toes
_KNEE_TOE_BIAS = 0.02
#: of stature: how far the pose's foot may be from where the response puts it before the pose's
#: own knee direction stops counting for the knee's pole (a Gaussian falloff)
_KNEE_OWN_REACH = 0.05
_MAX_DROP = 0.08  # of stature: the most the legs' reach lowers the pelvis below the pose's height
_FOLLOW_BAND = 0.1  # of head_follow below 1: where raising the pelvis for the head fades out


class BalanceResult(eqx.Module):
    """The balanced ``pose`` and how the search went (one per element of a batch).

    ``converged``: COM, feet, head and (reachable, fully weighted) hands within the tolerances given to :func:`balance`; ``steps``:
    search iterations used; ``com_error_m``: projected COM to the desired point; ``foot_error_m
    (2,)``: largest distance of a sole contact point from where it is planted; ``head_error_m``:
    head joint to its target; ``hand_error_m (2,)``: each hand to its target (zero without
    targets or at weight 0); ``limit_excess_rad``: largest excursion of a joint past its limits
    (widened to include the input pose, as the rules' limits are); ``pelvis_shift_m (3,)``: how
    far the pelvis moved. An element that did not converge keeps the best pose found.
    """

    pose: Pose
    converged: Bool[Array, "*b"]
    steps: Int[Array, "*b"]
    com_error_m: Float[Array, "*b"]
    foot_error_m: Float[Array, "*b 2"]
    head_error_m: Float[Array, "*b"]
    hand_error_m: Float[Array, "*b 2"]
    limit_excess_rad: Float[Array, "*b"]
    pelvis_shift_m: Float[Array, "*b 3"]


class _Problem(eqx.Module):
    """Everything the pelvis search needs, precomputed from the input pose (all arrays)."""

    pose: Pose
    q0: Float[Array, "J 4"]
    p0: Float[Array, "J 3"]
    feet_pos: Float[Array, "2 3"]
    feet_rot: Float[Array, "2 4"]
    target_com: Float[Array, "2"]
    head_base: Float[Array, "3"]
    head_follow: Float[Array, ""]
    head_pole: Float[Array, "3"]
    knee_poles: Float[Array, "2 3"]
    knee_forward: Float[Array, "2 3"]
    leg_reach: Float[Array, "2"]
    trunk_reach: Float[Array, ""]
    softness: Float[Array, ""]
    hand_targets: Float[Array, "2 3"]
    hand_weights: Float[Array, "2"]
    lower: Float[Array, ""]
    arm_planes: Float[Array, "2 3"]
    arms: bool = eqx.field(static=True, default=False)


def _perp(x, a, b):
    """Component of ``x - a`` perpendicular to the line ``a -> b``."""
    axis = safe_normalize(b - a)
    r = x - a
    return r - axis * jnp.sum(r * axis, -1, keepdims=True)


def _leg_reach(character, p0):
    """Each leg's reach ``(2,)``: hip to knee to ankle at a world pose ``p0``, a little short of
    straight."""
    rig = character.rig
    L = lambda a, b: jnp.linalg.norm(p0[a] - p0[b])
    return jnp.stack([(L(sh, th) + L(ft, sh)) * (1.0 - _LEG_REACH_MARGIN)
                      for th, sh, ft in rig.leg_chains])


def _make_problem(character, pose, support, target_com, head_base, head_follow, hand_targets=None, hand_weights=None,
                  lower=None, arm_planes=None):
    rig = character.rig
    q0, p0 = fk_transforms(character, pose)
    chest = rig.spine[-1]
    H = jnp.asarray(character.body.stature_m, q0.dtype)
    # bend the spine and knees the way they already bend; a knee near straight, or one whose foot
    # the response puts far from the pose's (a planted foot under a run's swinging leg), over the
    # toes of its foot: the pose's own knee direction says nothing about a leg far from it (it
    # twisted planted hips 1.2 to 2.1 rad past their limits on the run), while a leg that follows
    # its clip (the return's steps) keeps its clip's knee direction
    head_pole = _perp(p0[chest], p0[rig.pelvis], p0[rig.head])
    local = jnp.asarray(character.body.foot_contacts_local_m, q0.dtype)
    toe_dir = quat.rotate(support.rotations, 0.5 * (local[:, 2] + local[:, 3]) - 0.5 * (local[:, 0] + local[:, 1]))
    knee_poles = []
    for s in range(2):
        th, sh, ft = rig.thighs[s], rig.shins[s], rig.feet[s]
        own = jnp.exp(-jnp.sum(jnp.square(p0[ft] - support.positions_m[s])) / jnp.square(_KNEE_OWN_REACH * H))
        knee_poles.append(own * _perp(p0[sh], p0[th], p0[ft]) + _KNEE_TOE_BIAS * H * safe_normalize(toe_dir[s]))
    trunk = jnp.linalg.norm(p0[chest] - p0[rig.pelvis]) + jnp.linalg.norm(p0[rig.head] - p0[chest])
    arms = hand_targets is not None
    hand_targets = jnp.zeros((2, 3), q0.dtype) if hand_targets is None else hand_targets
    hand_weights = jnp.zeros((2,), q0.dtype) if hand_weights is None else hand_weights
    lower = jnp.zeros((), q0.dtype) if lower is None else jnp.asarray(lower, q0.dtype)
    arm_planes = jnp.zeros((2, 3), q0.dtype) if arm_planes is None else jnp.asarray(arm_planes, q0.dtype)
    return _Problem(pose, q0, p0, support.positions_m, support.rotations, target_com, head_base, head_follow,
                    head_pole, jnp.stack(knee_poles), safe_normalize(toe_dir), _leg_reach(character, p0), trunk - 2e-4,
                    _SOFTNESS * H, hand_targets, hand_weights, lower, arm_planes, arms)


_SOFT_REACH = 0.01  # of a leg's reach: where soft IK starts to hold the leg back from straight


def _leg_caps(character, p0, feet_pos, leg_reach, xz, y, turn):
    """The highest each leg lets the pelvis stand over ``xz`` (2 heights): ``y`` where its hip
    (``p0``'s, turned by ``turn`` about the pelvis) is within reach of its planted ankle
    ``feet_pos``, lower where soft IK holds the leg back from straight."""
    rig = character.rig
    caps = []
    for s in range(2):
        off = quat.rotate(turn, p0[rig.thighs[s]] - p0[rig.pelvis])
        h2 = jnp.sum(jnp.square(xz + off[jnp.asarray([0, 2])] - feet_pos[s, jnp.asarray([0, 2])]))
        # the hip-to-ankle distance the height asks for, softened as it nears the leg's reach
        # (soft IK: the knee straightens gradually instead of snapping to and from straight)
        rise_in = jax.nn.relu(y + off[1] - feet_pos[s, 1])
        d = soft_reach(jnp.sqrt(h2 + jnp.square(rise_in) + 1e-12), leg_reach[s], _SOFT_REACH * leg_reach[s])
        rise = jnp.sqrt(jax.nn.relu(d * d - h2) + 1e-12)
        caps.append(feet_pos[s, 1] + rise - off[1])
    return caps


def leg_lowering(character, pose: Pose, support: Support, xz):
    """How far the legs' reach lowers the pelvis of ``pose``, stood on ``support``
    (:func:`ground_pose`), with the pelvis over ``xz (2,)`` and its rotation kept: the input
    height less the lower leg's cap (0 where both legs reach their feet). A response plans the
    lowering over its frames with it (:func:`balance`'s ``lower_m``)."""
    pose = ground_pose(character, pose, support)
    p0 = fk_transforms(character, pose)[1]
    y0 = p0[character.rig.pelvis, 1]
    caps = _leg_caps(character, p0, support.positions_m, _leg_reach(character, p0), xz, y0,
                     quat.identity((), p0.dtype))
    return jax.nn.relu(y0 - jnp.minimum(*caps))


def _pelvis_position(character, prob: _Problem, xz, turn):
    """The pelvis position over ``xz`` (its height found here) and the head's target there.

    The head target moves ``head_follow`` of the pelvis's displacement (1: the upper body keeps
    its place over the pelvis; 0: the head stays put in the world). The height is the input's,
    raised where the spine could not reach the head from it, and capped by the legs (each hip
    within reach of its planted foot), which win, down to ``_MAX_DROP`` of the stature below
    the input's (a foot further out of reach is missed); the min and max are soft (within
    ``softness``). ``turn`` is the pelvis's world rotation change (it moves the hips).
    """
    rig = character.rig
    p0 = prob.p0
    y0 = p0[rig.pelvis, 1] - prob.lower
    tau = prob.softness
    f = prob.head_follow
    xz0 = p0[rig.pelvis, jnp.asarray([0, 2])]
    # head over pelvis with the pelvis at y0 + u: horizontal rel, vertical v0 - (1 - f) u
    rel = prob.head_base[jnp.asarray([0, 2])] - xz0 - (1.0 - f) * (xz - xz0)
    g = (prob.head_base[1] - y0) - jnp.sqrt(jax.nn.relu(prob.trunk_reach ** 2 - jnp.sum(rel * rel)) + 1e-12)
    # the spine reaches if (1 - f) u >= g; a raise over a tenth of the stature counts as out of
    # reach (the head will miss; keep the height), the raise falling back to none between one and
    # two tenths (continuous in the pose: no jump where the head's reach runs out). A head that
    # follows the pelvis wholly (f = 1) is not helped by a raise at all, and u = g / (1 - f) is
    # steeper the nearer f is to 1, so the raise fades out as f goes from 1 - _FOLLOW_BAND to 1
    # (the default f = 1 keeps the height; without the fade, a spine just short of its reach,
    # g near zero, made u = g / 1e-6 and its height jump by centimetres between near-equal poses)
    reach_out = 100.0 * tau
    u = g / jnp.maximum(1.0 - f, 1e-6)
    raise_ = jnp.maximum(jnp.minimum(u, 3.0 * reach_out - 2.0 * u), -reach_out)
    y = y0 + smoothstep((1.0 - f) / _FOLLOW_BAND) * -softmin([jnp.zeros_like(u), -raise_], tau)  # soft max
    caps = _leg_caps(character, p0, prob.feet_pos, prob.leg_reach, xz, y, turn)
    y = softmin([y, *caps], tau)
    # the legs lower the pelvis to reach their feet, but never into a crouch: past a drop of
    # _MAX_DROP of the stature a foot out of reach is missed (its leg points at it) instead
    y = -softmin([-y, -(p0[rig.pelvis, 1] - _MAX_DROP * prob.softness / _SOFTNESS)], tau)  # soft max
    x = jnp.stack([xz[0], y, xz[1]])
    return x, prob.head_base + f * (x - p0[rig.pelvis])


def _head_chain(character, prob: _Problem, x, target):
    rig = character.rig
    chest = rig.spine[-1]
    d = x - prob.p0[rig.pelvis]
    return two_bone_ik(x, prob.p0[chest] + d, prob.p0[rig.head] + d, target, prob.head_pole)


def _build(character, prob: _Problem, xz):
    """The pose with the pelvis over ``xz (2,)`` and the three chains re-solved, and the head's
    target there."""
    rig = character.rig
    q0 = prob.q0
    chest = rig.spine[-1]

    def height_pass(_, carry):  # the height moves the spine, which turns the pelvis
        x, head_target = _pelvis_position(character, prob, xz, carry[0])
        head = _head_chain(character, prob, x, head_target)
        return head.delta_root, head.delta_mid, x, head_target

    # a loop, so that the passes are one copy of the program (the residual is differentiated)
    ident = quat.identity((), q0.dtype)
    zero = jnp.zeros(3, q0.dtype)
    turn, mid, x, head_target = jax.lax.fori_loop(0, _HEIGHT_PASSES, height_pass, (ident, ident, zero, zero))
    offsets = quat.identity((character.num_joints,), q0.dtype)
    offsets = compose_world(offsets, character, q0, (rig.pelvis, chest), jnp.stack([turn, mid]))
    rot1 = apply_offsets(prob.pose.rotations, offsets)
    root = prob.pose.root_position + (x - prob.p0[rig.pelvis])  # the root carries the pelvis
    q1, p1 = fk_transforms(character, Pose(root, rot1, prob.pose.translations))
    offsets = quat.identity((character.num_joints,), q0.dtype)
    th, sh, ft = (tuple(c[k] for c in rig.leg_chains) for k in range(3))
    # a knee near straight bends over its toes (its bend pole), and does not swivel half a turn
    # between frames where its pole points away from the knee (fade_half_turn)
    roots, mids, ends, targets = list(th), list(sh), list(ft), prob.feet_pos
    poles = quat.rotate(jnp.broadcast_to(turn, (2, 4)), prob.knee_poles)
    bend_poles, legs = prob.knee_forward, [True, True]  # the legs' reach is softened by the pelvis height
    if prob.arms:  # each hand toward its world target by the smallest change of the arm (no swivel)
        ua, fa, hd = (tuple(c[k] for c in rig.arm_chains) for k in range(3))
        hands = take_rows(p1, hd)
        # the elbow's own direction, and down a little: a straight arm still has a bend plane
        down = jnp.zeros(3, q1.dtype).at[1].set(-0.05 * jnp.asarray(character.body.stature_m, q1.dtype))
        arm_poles = _perp(take_rows(p1, fa), take_rows(p1, ua), hands) + down[None]
        roots, mids, ends = roots + list(ua), mids + list(fa), ends + list(hd)
        targets = jnp.concatenate([targets, hands + prob.hand_weights[:, None] * (prob.hand_targets - hands)])
        poles, bend_poles = jnp.concatenate([poles, arm_poles]), jnp.concatenate([bend_poles, arm_poles])
        legs += [False, False]
    # the legs and the arms in one batched solve (one copy of the program, which is differentiated)
    # (an arm by as much as its hand is sent to its target: one that keeps its pose keeps it)
    soft = jnp.zeros(len(legs), q1.dtype)
    if prob.arms:
        soft = soft.at[2:].set(ARM_SOFT_REACH * prob.hand_weights)
    # the arms' bend planes carried over the frames where given (zero: the limb's own)
    planes = jnp.zeros((len(legs), 3), q1.dtype)
    if prob.arms:
        planes = planes.at[2:].set(quat.rotate(jnp.broadcast_to(turn, (2, 4)), prob.arm_planes))
    legs = jnp.asarray(legs)
    limb = jax.vmap(lambda *a: two_bone_ik(*a[:6], bend_pole=a[6], swivel=a[7], fade_half_turn=a[7], soft=a[8],
                                           plane=a[9]))(
        take_rows(p1, roots), take_rows(p1, mids), take_rows(p1, ends), targets, poles, bend_axes(character, q1, mids),
        bend_poles, legs, soft, planes)
    offsets = compose_world(offsets, character, q1, mids, limb.delta_mid)
    offsets = compose_world(offsets, character, q1, roots, limb.delta_root)
    parent = tuple(character.skeleton.parents[f] for f in ft)  # the shins or joints below them
    new_shin = quat.multiply(limb.delta_root[:2], quat.multiply(limb.delta_mid[:2], take_rows(q1, parent)))
    rot2 = apply_offsets(rot1, offsets)
    # the feet's local rotations that give them their planted world rotations
    rot2 = put_rows(rot2, ft, quat.normalize(quat.multiply(quat.conjugate(new_shin), prob.feet_rot)))
    pose = Pose(root, rot2, prob.pose.translations)
    return pose, head_target


def _residuals(character, prob: _Problem, xz):
    """Projected COM minus its target (two equations in the two unknowns), and the pose there
    with its head target."""
    pose, head_target = _build(character, prob, xz)
    return ground(com(character, pose)) - prob.target_com, (pose, head_target)


def moving_fraction(character):
    """Share of the body's mass that moves with the pelvis when balance shifts it, the legs
    (whose feet stay put) counting half: about how far the projected COM moves per metre of
    pelvis shift."""
    masses = jnp.asarray(character.body.masses_kg)
    legs = jnp.asarray(~upper_body_mask(character))
    return 1.0 - 0.5 * jnp.sum(jnp.where(legs, masses, 0.0)) / jnp.sum(masses)


def _bfgs_solve(character, prob, x0, tol, max_steps):
    sol = optx.minimise(lambda x, p: 0.5 * jnp.sum(_residuals(character, p, x)[0] ** 2),
                        optx.BFGS(rtol=1e-9, atol=0.1 * tol), x0, prob, max_steps=max_steps, throw=False)
    return sol.value, sol.stats["num_steps"]


@needs_roles
def balance(character, pose: Pose, support: Support, desired_com, head_target=None, head_follow=1.0,
            hand_targets=None, hand_weights=None, initial_xz=None, *, solver: str = DEFAULT_SOLVER,
            max_steps: int = 24, com_tol_m: float = 1e-4, foot_tol_m: float = 1e-4, head_tol_m: float = 1e-3,
            hand_tol_m: float = 1e-3, stand: bool = True, derivative: str = "jvp", lower_m=None,
            arm_planes=None) -> BalanceResult:
    """Move the pelvis so the projected COM reaches ``desired_com (2,)`` ``(x, z)`` with both feet
    planted on ``support`` and the head on its target, keeping every other joint's local rotation
    (see the module docstring). The head target is ``head_target (3,)`` if given (held in the
    world), else where ``pose`` has the head, moved ``head_follow`` of the pelvis's displacement.
    With ``hand_targets (2, 3)`` (left, right; world) the arms are a fourth and fifth chain: each
    hand goes ``hand_weights (2,)`` (default 1) of the way from where the pose carries it to its
    target, by two-bone IK that changes the arm least (no swivel), and the COM counts the arms
    there.

    ``pose`` is first stood on the support (:func:`ground_pose`) unless ``stand=False``. The
    search starts from ``initial_xz (2,)`` (a warm start: the pelvis's ground position), by default
    the pelvis of that pose, and is one of :data:`SOLVERS`; ``max_steps`` bounds
    it (under ``vmap`` every element runs until the last one stops). The tolerances decide
    ``converged``. ``lower_m`` lowers the pelvis's input height by that much before the spine's
    raise and the legs' caps (a response plans it over its frames, so the pelvis goes down before
    a leg runs out of reach rather than in that frame). ``arm_planes (2, 3)``, with
    ``hand_targets``, are the arms' bend-plane normals (world, at the input pose) in place of
    the arms' own (:func:`~anticipax._src.ik.continued_bend_planes`: a response carries them over
    its frames). Gradients with respect to every array input (the pose, the support, the targets,
    hence the rule parameters and the threat) come by implicit differentiation at the solution,
    its rule a JVP (``derivative="jvp"``: forward and reverse mode) or a VJP (``"vjp"``: reverse
    mode only, a smaller program; the Gauss-Newton and secant searches). One pose: batch with
    ``jax.vmap``.

    Arguments:
        character: the character.
        pose: one :class:`~anticipax.Pose` to balance.
        support: the planted feet, a :class:`~anticipax.Support`.
        desired_com: the COM's target on the ground ``(x, z)``.
        head_target: the head's world target ``(3,)``, or None to follow the pelvis.
        head_follow: how much of the pelvis's displacement the head follows (1: all, 0: none).
        hand_targets: the hands' world targets ``(2, 3)`` (left, right), or None.
        hand_weights: how far each hand goes toward its target ``(2,)``.
        initial_xz: the search's start, the pelvis's ground position ``(2,)``.
        solver: one of :data:`SOLVERS`.
        max_steps: the most steps of the search.
        com_tol_m: the tolerance on the projected COM, metres.
        foot_tol_m: the tolerance on the feet, metres.
        head_tol_m: the tolerance on the head, metres.
        hand_tol_m: the tolerance on the hands, metres.
        stand: stand the pose on the support first (:func:`ground_pose`).
        derivative: ``"jvp"`` or ``"vjp"``, how the implicit derivative is defined.
        lower_m: metres to lower the pelvis's input height first (default none).
        arm_planes: the arms' bend-plane normals ``(2, 3)``, or None for their own.

    Returns:
        A :class:`BalanceResult`: the balanced pose, whether it converged, the steps, the COM and
        foot errors and the limit excess.
    """
    if solver not in SOLVERS:
        raise ValueError(f"balance: solver must be one of {', '.join(SOLVERS)}; got {solver!r}")
    if int(max_steps) < 1:
        raise ValueError(f"balance: max_steps must be a positive integer; got {max_steps!r}")
    if derivative not in DERIVATIVES:
        raise ValueError(f"balance: derivative must be one of {', '.join(DERIVATIVES)}; got {derivative!r}")
    rig, skel = character.rig, character.skeleton
    for s in range(2):
        th, sh, ft = rig.thighs[s], rig.shins[s], rig.feet[s]
        if sh not in skel.descendants(th) or (ft != sh and ft not in skel.descendants(sh)) or ft == sh:
            raise ValueError(f"balance: leg {s} must be a thigh -> shin -> foot chain; got joints {th}, {sh}, {ft}")
    if rig.spine[-1] not in skel.descendants(rig.pelvis) or rig.head not in skel.descendants(rig.spine[-1]):
        raise ValueError("balance: the spine must run pelvis -> top spine joint -> head")
    if stand:
        pose = ground_pose(character, pose, support)
    dtype = jnp.result_type(pose.rotations)
    desired_com = jnp.asarray(desired_com, dtype)
    if desired_com.shape != (2,):
        raise ValueError(f"balance: desired_com must be (x, z): 2 numbers (use jax.vmap for batches); got shape {desired_com.shape}")
    if pose.rotations.shape != (character.num_joints, 4):
        raise ValueError(f"balance: pose must be one pose of {character.num_joints} joints (use jax.vmap for batches); "
                         f"got rotations of shape {pose.rotations.shape}")
    if head_target is None:
        follow = jnp.asarray(head_follow, dtype)
        head_base = fk_transforms(character, pose)[1][rig.head]
    else:
        follow = jnp.zeros((), dtype)
        head_base = jnp.asarray(head_target, dtype)
    if hand_targets is not None:
        hand_targets = jnp.asarray(hand_targets, dtype)
        hand_weights = jnp.ones((2,), dtype) if hand_weights is None else jnp.asarray(hand_weights, dtype)
        if hand_targets.shape != (2, 3) or hand_weights.shape != (2,):
            raise ValueError(f"balance: hand_targets must be (2, 3) and hand_weights (2,) (left, right); got shapes "
                             f"{hand_targets.shape} and {hand_weights.shape}")
    prob = _make_problem(character, pose, support, desired_com, head_base, follow, hand_targets, hand_weights,
                         lower_m, arm_planes)
    x0 = prob.p0[rig.pelvis, jnp.asarray([0, 2])]
    if initial_xz is not None:
        initial_xz = jnp.asarray(initial_xz, dtype)
        if initial_xz.shape != (2,):
            raise ValueError(f"balance: initial_xz must be (x, z): 2 numbers; got shape {initial_xz.shape}")
        x0 = jnp.where(jnp.all(jnp.isfinite(initial_xz)), initial_xz, x0)
    if solver in ("gauss-newton", "broyden"):
        # Broyden's secant steps start from the moving mass fraction (about d COM / d pelvis)
        J0 = moving_fraction(character).astype(dtype) * jnp.eye(2, dtype=dtype) if solver == "broyden" else None
        x, k, (out, head_target) = solve(prob, x0, fn=_residuals, context=character, aux0=(prob.pose, prob.head_base),
                                         tol=0.5 * com_tol_m, max_steps=int(max_steps), jacobian0=J0,
                                         derivative=derivative)
        k = k.astype(jnp.int32)
        ok = jnp.all(jnp.isfinite(x))
    else:
        x, k = _bfgs_solve(character, prob, x0, 0.5 * com_tol_m, int(max_steps))
        ok = jnp.all(jnp.isfinite(x))
        out, head_target = _build(character, prob, jnp.where(ok, x, x0))
    # the outcome, measured on the final pose
    q, p = fk_transforms(character, out)
    com_err = quat.safe_norm(ground(com(character, out)) - desired_com)
    soles = foot_contact_points(character, out)
    foot_err = jnp.max(quat.safe_norm(soles - support.contact_points(character), axis=-1), axis=-1)
    head_err = quat.safe_norm(p[rig.head] - head_target)
    excess = max_limit_excess(character, out.rotations, pose.rotations)
    if prob.arms:
        hands = jnp.asarray(rig.hands)
        hand_err = jnp.where(prob.hand_weights > 0, quat.safe_norm(p[hands] - prob.hand_targets, axis=-1), 0.0)
        # a target beyond the arm's soft reach is missed by design (the arm points at it, held
        # back from straight)
        ua, fa = jnp.asarray(rig.upper_arms), jnp.asarray(rig.forearms)
        arm = jnp.linalg.norm(p[fa] - p[ua], axis=-1) + jnp.linalg.norm(p[hands] - p[fa], axis=-1)
        reach = jnp.linalg.norm(prob.hand_targets - p[ua], axis=-1) < arm * (1.0 - ARM_SOFT_REACH) - 1e-3
        # a hand only partly sent to its target (weight < 1) is not held to it
        hands_ok = jnp.all((hand_err <= hand_tol_m) | ~reach | (prob.hand_weights < 1.0))
    else:
        hand_err = jnp.zeros((2,), dtype)
        hands_ok = jnp.asarray(True)
    converged = (ok & (com_err <= com_tol_m) & jnp.all(foot_err <= foot_tol_m) & (head_err <= head_tol_m)
                 & hands_ok)
    return BalanceResult(out, converged, k, com_err, foot_err, head_err, hand_err, excess,
                         p[rig.pelvis] - prob.p0[rig.pelvis])


