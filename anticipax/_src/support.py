"""Where the feet stand: both planted for a response (a lifted foot put down where the clip next
lands it), the support they give, and the balance target on the ground.

From the method (../shared/reference/seed-anticipation-sketch.txt): *"our algorithm ensures that
both feet are on the ground ... If a foot is not on the ground, it is placed at the nearest ground
position (following a short look-ahead in time) and the center of support is computed ... The
desired COM is based on the center of support but is shifted slightly in the direction of the
threat in order to brace for the impending impact."*
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from . import quaternion as quat
from .character import compiled
from .ik import aim_rotation
from .kinematics import SupportPolygon, fk_transforms, ground, sole_points, support_from_soles
from .maths import lowest, safe_normalize
from .motion import Motion, Pose, sample
from .params import RuleParams
from .threat import ThreatFeatures
from .rig import needs_roles

__all__ = ["Support", "plant_feet", "clip_floor", "desired_com", "ground_pose", "PLANT_SAMPLES", "FLOOR_SAMPLES"]


#: Number of clip samples in the foot-planting look-ahead (static).
PLANT_SAMPLES = 16


class Support(eqx.Module):
    """Where the feet are held: foot joint ``positions_m (..., 2, 3)`` and world ``rotations
    (..., 2, 4)`` (left, right), and ``placed (..., 2)``: True for a foot that was in the air and
    has been put down, False for one held where the clip has it."""

    positions_m: Float[Array, "*b 2 3"]
    rotations: Float[Array, "*b 2 4"]
    placed: Bool[Array, "*b 2"]

    def contact_points(self, character) -> Float[Array, "*b 2 P 3"]:
        """Sole contact points of the planted feet in the world."""
        return sole_points(character, self.rotations, self.positions_m)

    def polygon(self, character) -> SupportPolygon:
        """The support polygon of both planted feet."""
        return support_from_soles(self.contact_points(character))


def _sole_heights(character, q, p):
    """Lowest sole point of each foot, ``(..., 2)``, from world transforms."""
    feet = jnp.asarray(character.rig.feet)
    return lowest(sole_points(character, q[..., feet, :], p[..., feet, :])[..., 1], axis=-1)


#: Number of clip samples from which :func:`clip_floor` finds the clip's floor (static).
FLOOR_SAMPLES = 64


def clip_floor(character, motion: Motion):
    """The clip's own floor: the lowest sole point over :data:`FLOOR_SAMPLES` poses evenly
    spaced through it (some clips stand a few centimetres above or below ``y = 0``)."""
    dtype = jnp.result_type(motion.rotations)
    ts = (motion.num_frames - 1) * motion.frame_time_s * jnp.linspace(0.0, 1.0, FLOOR_SAMPLES, dtype=dtype)
    q, p = fk_transforms(character, sample(motion, ts))
    return lowest(_sole_heights(character, q, p))


def _level(character, rot, pos, on_ground):
    """Feet at world ``rot (2, 4)``, ``pos (2, 3)`` turned until their soles face up (heel and toe
    at one height): a foot ``on_ground (2,)`` about its lowest sole point (it does not slide), one
    in the air about its joint."""
    local = jnp.asarray(character.body.foot_contacts_local_m, rot.dtype)  # (2, P, 3)
    normal_local = jnp.cross(local[:, 2] - local[:, 0], local[:, 1] - local[:, 0])  # toe x width
    normal = safe_normalize(quat.rotate(rot, normal_local))
    normal = normal * jnp.sign(normal[:, 1:2] + 1e-12)
    level = aim_rotation(normal, jnp.broadcast_to(jnp.asarray([0.0, 1.0, 0.0], rot.dtype), normal.shape))
    sole = sole_points(character, rot, pos)  # (2, P, 3)
    w = jax.nn.softmax(-sole[..., 1] / 0.005, axis=-1)  # the lowest point, smoothly
    pivot = jnp.where(on_ground[:, None], jnp.sum(w[..., None] * sole, axis=-2), pos)
    return quat.normalize(quat.multiply(level, rot)), pivot + quat.rotate(level, pos - pivot)


@needs_roles
@compiled
def plant_feet(character, motion: Motion, t_s, params: RuleParams | None = None) -> Support:
    """Plant both feet for a response at clip time ``t_s``, flat on the clip's floor
    (:func:`clip_floor`): a braced stance bears weight on heel and toe.

    A foot whose lowest sole point is within ``params.free_foot_height_m`` of the floor at
    ``t_s`` stays where the clip has it, its heel (or toe) brought down. A lifted foot is put
    where it next lands within ``params.plant_lookahead_s`` (the first of :data:`PLANT_SAMPLES`
    clip samples in which it is that low), turned flat about its lowest sole point, or, if it does
    not land in that window, at its lowest position in the window, turned flat about its joint;
    either way put down on the floor.

    Arguments:
        character: the character.
        motion: the clip it plays.
        t_s: the clip time at which the feet are planted (the threat's appearance), seconds.
        params: :class:`~anticipax.RuleParams` (``plant_lookahead_s``, ``free_foot_height_m``).

    Returns:
        The :class:`Support`: both feet's positions and world rotations, and which were put down.
    """
    params = RuleParams() if params is None else params
    dtype = jnp.result_type(motion.rotations)
    t = jnp.asarray(t_s, dtype)
    floor = clip_floor(character, motion)
    ts = t + params.plant_lookahead_s * jnp.linspace(0.0, 1.0, PLANT_SAMPLES, dtype=dtype)
    q, p = fk_transforms(character, sample(motion, ts))  # (K, J, .)
    height = _sole_heights(character, q, p) - floor  # (K, 2)
    low = height <= params.free_foot_height_m
    first = jnp.argmax(low, axis=0)  # (2,)
    least = jnp.argmin(height, axis=0)
    lands = jnp.any(low, axis=0)
    k = jnp.where(lands, first, least)
    feet = jnp.asarray(character.rig.feet)
    rot, pos = _level(character, q[k, feet], p[k, feet], lands)
    held = lands & (k == 0)
    drop = lowest(sole_points(character, rot, pos)[..., 1], axis=-1) - floor
    return Support(pos.at[:, 1].add(-drop), rot, ~held)


@needs_roles
def desired_com(character, support: Support, features: ThreatFeatures, params: RuleParams | None = None):
    """The balance target on the ground ``(x, z)``: the centre of support (mean of the planted
    soles' contact points), shifted ``params.brace_shift_m`` horizontally toward where the threat
    comes from (bracing; no shift for a threat that misses).

    Arguments:
        character: the character.
        support: the planted feet (:func:`plant_feet`).
        features: the threat's features (:func:`~anticipax.threat_features`).
        params: :class:`~anticipax.RuleParams` (``brace_shift_m``).

    Returns:
        The target ``(x, z)`` on the ground, metres.
    """
    params = RuleParams() if params is None else params
    centre = support.polygon(character).centre
    toward = safe_normalize(-ground(features.threat_dir_world), eps=1e-6)  # zero for a vertical threat
    shift = params.brace_shift_m * jnp.where(features.will_hit, 1.0, 0.0)
    return centre + shift[..., None] * toward


def ground_pose(character, pose: Pose, support: Support) -> Pose:
    """Shift ``pose`` vertically so its lower foot is as high as the lower planted foot (a rule
    that bends the knees with the pelvis fixed lifts the feet; standing on them lowers the body)."""
    q, p = fk_transforms(character, pose)
    have = lowest(_sole_heights(character, q, p), -1)
    want = lowest(support.contact_points(character)[..., 1], axis=(-1, -2))
    return Pose(pose.root_position.at[..., 1].add(-(have - want)), pose.rotations, pose.translations)
