"""The anticipation's key poses: the startle pose and the sustained pose the rules build for a
threat (:func:`anticipate`), and the two balanced (:func:`balance_anticipation`).

From the method: the rules *"are combined to create unique target poses for the startle and
sustained responses"*; *"these rules may lead the character to a posture that is out of static
balance"*, which balance then corrects.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from . import quaternion as quat
from .balance import BalanceResult, balance
from .character import compiled
from .ik import offset_pose
from .kinematics import fk_transforms
from .limits import enforce_limits
from .motion import Motion, Pose, sample
from .params import RuleParams
from .rules import BlockInfo, block, lean, recoil, startle, turn
from .support import Support, desired_com, plant_feet
from .threat import Threat, ThreatFeatures, threat_features
from .rig import needs_roles

__all__ = ["Anticipation", "anticipate", "anticipation_poses", "BalancedAnticipation", "balance_anticipation",
           "balanced_poses"]


class Anticipation(eqx.Module):
    """Key poses and what went into them: ``startle`` and ``sustained`` poses, the clip poses they
    were built on, their times, the threat features and the block diagnostics."""

    startle: Pose
    sustained: Pose
    clip_startle: Pose
    clip_sustained: Pose
    startle_time_s: Float[Array, ""]
    sustained_time_s: Float[Array, ""]
    features: ThreatFeatures
    block: BlockInfo
    hands_m: Float[Array, "2 3"]  # where the hands are in the sustained pose


@needs_roles
@compiled
def anticipate(character, motion: Motion, threat: Threat, params: RuleParams | None = None) -> Anticipation:
    """Startle pose (clip at ``appear_time + startle_latency`` plus the startle rule) and sustained
    pose (clip at contact plus lean, turn, recoil and block, in that order), limits enforced.
    A threat that misses (``features.will_hit`` False) gets the clip's own poses.

    Arguments:
        character: the character.
        motion: the clip it plays (halted, as the response halts it).
        threat: one :class:`~anticipax.Threat`.
        params: :class:`~anticipax.RuleParams` (default ``RuleParams()``).

    Returns:
        An :class:`Anticipation`: the startle and sustained key poses with the clip's poses at their
        times, the threat's features and the block's diagnostics.
    """
    params = RuleParams() if params is None else params
    feats = threat_features(character, motion, threat, params)
    t_s = threat.appear_time_s + params.startle_latency_s
    t_c = feats.contact_time_s
    clip_s = sample(motion, t_s)
    clip_c = sample(motion, t_c)
    st = offset_pose(clip_s, startle(character, clip_s, feats, params))
    st = Pose(st.root_position, enforce_limits(character, clip_s.rotations, st.rotations), st.translations)
    pose = clip_c
    for rule in (lean, turn, recoil):
        pose = offset_pose(pose, rule(character, pose, feats, params))
    off, info = block(character, pose, feats, params)
    pose = offset_pose(pose, off)
    sus = Pose(pose.root_position, enforce_limits(character, clip_c.rotations, pose.rotations), pose.translations)
    hit = feats.will_hit
    pick = lambda a, b: jax.tree_util.tree_map(lambda x, y: jnp.where(hit, x, y), a, b)
    st, sus = pick(st, clip_s), pick(sus, clip_c)
    _, p_sus = fk_transforms(character, sus)
    hands = p_sus[jnp.asarray(character.rig.hands)]
    err = quat.safe_norm(hands - info.targets, axis=-1)
    info = eqx.tree_at(lambda i: (i.error_m, i.limited), info, (err, info.reachable & (err > 0.02) & hit))
    return Anticipation(st, sus, clip_s, clip_c, t_s, t_c, feats, info, hands)


@needs_roles
def anticipation_poses(character, motion: Motion, threat: Threat, params: RuleParams | None = None) -> tuple[Pose, Pose]:
    """``(startle, sustained)`` target poses (unbalanced); see :func:`anticipate`.

    Arguments:
        character: the character.
        motion: the clip it plays.
        threat: one :class:`~anticipax.Threat`.
        params: :class:`~anticipax.RuleParams` (default ``RuleParams()``).

    Returns:
        ``(startle, sustained)``, two :class:`~anticipax.Pose`.
    """
    a = anticipate(character, motion, threat, params)
    return a.startle, a.sustained


class BalancedAnticipation(eqx.Module):
    """The balanced key poses of an :class:`~anticipax.rules.Anticipation`: ``startle`` and
    ``sustained`` :class:`BalanceResult` s, the supports they stand on and the COM targets."""

    startle: BalanceResult
    sustained: BalanceResult
    support_startle: Support
    support_sustained: Support
    desired_com_startle: Float[Array, "2"]
    desired_com_sustained: Float[Array, "2"]


@needs_roles
@compiled
def balance_anticipation(character, motion: Motion, anticipation: Anticipation, params: RuleParams | None = None,
                         **options) -> BalancedAnticipation:
    """Balance the startle and sustained poses: each stands on the feet planted at its own time
    (:func:`plant_feet`), its COM aimed at :func:`desired_com`, its head following
    ``params.head_follow`` of the pelvis. ``options`` go to :func:`balance` (solver, tolerances).
    The two solves run as one batch of two.

    Arguments:
        character: the character.
        motion: the clip it plays.
        anticipation: the key poses (:func:`anticipate`).
        params: :class:`~anticipax.RuleParams`.
        **options: keyword arguments of :func:`~anticipax.balance`.

    Returns:
        A :class:`BalancedAnticipation`: the balanced startle and sustained poses with their
        supports, COM targets and solver outcomes.
    """
    params = RuleParams() if params is None else params
    a = anticipation
    poses = jax.tree_util.tree_map(lambda x, y: jnp.stack([x, y]), a.startle, a.sustained)
    times = jnp.stack([a.startle_time_s, a.sustained_time_s])
    supports = jax.vmap(lambda t: plant_feet(character, motion, t, params))(times)
    targets = jax.vmap(lambda s: desired_com(character, s, a.features, params))(supports)
    res = jax.vmap(lambda p, s, d: balance(character, p, s, d, head_follow=params.head_follow, **options))(
        poses, supports, targets)
    first = lambda i: jax.tree_util.tree_map(lambda x: x[i], res)
    sup = lambda i: jax.tree_util.tree_map(lambda x: x[i], supports)
    return BalancedAnticipation(first(0), first(1), sup(0), sup(1), targets[0], targets[1])


@needs_roles
@compiled
def balanced_poses(character, motion: Motion, threat: Threat, params: RuleParams | None = None,
                   **options) -> tuple[Pose, Pose]:
    """``(startle, sustained)`` poses, balanced: :func:`anticipate` then
    :func:`balance_anticipation`.

    Arguments:
        character: the character.
        motion: the clip it plays.
        threat: one :class:`~anticipax.Threat`.
        params: :class:`~anticipax.RuleParams` (default ``RuleParams()``).
        **options: keyword arguments of :func:`~anticipax.balance`.

    Returns:
        ``(startle, sustained)``, two balanced :class:`~anticipax.Pose`.
    """
    b = balance_anticipation(character, motion, anticipate(character, motion, threat, params), params, **options)
    return b.startle.pose, b.sustained.pose
