"""The threat (an incoming object) and its features in the character's body frame.

Features are measured at the moment the threat appears and predicted against the character's own
upcoming motion: the clip is sampled over a look-ahead window and the threat's path is tested
against a capsule body (head, torso pieces, arm and leg bones) at every sample.

Body frame (at a pose): origin at the pelvis joint; ``forward`` horizontal, perpendicular to the
left-to-right thigh axis; ``up`` the world's +Y; ``right`` = forward x up. Components of body-frame
vectors are ``(forward, up, right)``. Azimuth is measured from forward toward right (a threat from
the character's right has azimuth +90 deg), elevation from the horizontal toward up.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from . import quaternion as quat
from .character import compiled
from .body import REGIONS, body_capsules, capsule_segments
from .kinematics import fk_transforms
from .maths import lowest, point_segment, safe_normalize, segment_segment
from .motion import Motion, halt, sample
from .params import RuleParams
from .rig import needs_roles

__all__ = ["Threat", "ThreatFeatures", "threat_features", "body_frame", "threat_position",
           "threat_velocity", "aimed_threat", "aim", "DIRECTIONS", "TARGETS", "GRAVITY_MPS2", "threat_from_spec"]

GRAVITY_MPS2 = 9.81
#: Number of samples of the look-ahead window (static: the features compile once per clip).
LOOKAHEAD_SAMPLES = 64


class Threat(eqx.Module):
    """An incoming object: a sphere of ``radius_m`` and ``mass_kg`` at ``position_m (3,)`` moving at
    ``velocity_mps (3,)`` when it appears at ``appear_time_s`` on the clip's clock; with
    ``gravity`` (1.0) it flies ballistically under 9.81 m/s^2, with 0.0 straight.

    Fields are arrays, so threats stack into batches (``jax.vmap`` over a Threat whose fields have
    a leading axis). Construction from concrete numbers validates them.
    """

    position_m: Float[Array, "*b 3"]
    velocity_mps: Float[Array, "*b 3"]
    radius_m: Float[Array, "*b"]
    mass_kg: Float[Array, "*b"]
    appear_time_s: Float[Array, "*b"]
    gravity: Float[Array, "*b"]

    def __init__(self, position, velocity, radius, mass, appear_time, gravity=False):
        values = _broadcast((position, velocity, radius, mass, appear_time, gravity))
        concrete = all(_concrete(v) for v in values)
        if concrete:
            for name, v in zip(("position", "velocity", "radius", "mass", "appear_time", "gravity"), values):
                try:
                    np.asarray(v, np.float64)
                except (TypeError, ValueError):
                    raise ValueError(f"Threat {name} must be numeric; got {v!r}") from None
        f = jnp.result_type(float)
        conv = (lambda v: jnp.asarray(np.asarray(v, np.float64), f)) if concrete else (lambda v: jnp.asarray(v, f))
        self.position_m, self.velocity_mps, self.radius_m, self.mass_kg, self.appear_time_s, self.gravity = map(conv, values)
        if concrete:
            _validate(self)


    @classmethod
    def stack(cls, threats) -> "Threat":
        """One batch ``(B,)`` of ``threats`` (a list of single threats, or of batches of the same
        shape, which gain a leading axis), for ``jax.vmap``."""
        threats = list(threats)
        if not threats or not all(isinstance(t, Threat) for t in threats):
            raise ValueError("Threat.stack: expected a non-empty list of Threats")
        shapes = {np.shape(t.radius_m) for t in threats}
        if len(shapes) != 1:
            raise ValueError(f"Threat.stack: the threats have different batch shapes {sorted(shapes)}")
        return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *threats)

    @classmethod
    def batch(cls, *, position, velocity, radius=0.1, mass=0.5, appear_time=0.3, gravity=False) -> "Threat":
        """A batch from arrays: each field an array over the batch, or one value shared by all
        (a scalar for radius, mass, appear_time, gravity; three numbers for position or velocity).
        A field whose shape does not fit the others is named in a ``ValueError``."""
        return cls(position, velocity, radius, mass, appear_time, gravity)


_FIELDS = ("position", "velocity", "radius", "mass", "appear_time", "gravity")
_VECTOR = (True, True, False, False, False, False)


def _broadcast(values):
    """The six fields broadcast to their common batch shape (vectors keep their last axis of 3),
    so scalars are shared across a batch; a field that does not fit is named."""
    shapes = []
    for name, v, vec in zip(_FIELDS, values, _VECTOR):
        shape = tuple(np.shape(v))
        if vec:
            if shape[-1:] != (3,):
                raise ValueError(f"Threat {name} must have 3 numbers in its last axis (x, y, z); got shape {shape}")
            shape = shape[:-1]
        shapes.append(shape)
    try:
        batch = np.broadcast_shapes(*shapes)
    except ValueError:
        widest = max(shapes, key=len)
        bad = next(n for n, sh in zip(_FIELDS, shapes) if _misfits(sh, widest))
        raise ValueError(f"Threat {bad}: batch shape {shapes[_FIELDS.index(bad)]} does not fit the others' "
                         f"{widest} (give one value per threat, or one shared value)") from None
    out = []
    for v, vec in zip(values, _VECTOR):
        if np.shape(v) == batch + ((3,) if vec else ()):
            out.append(v)
        else:
            xp = np if _concrete(v) and not isinstance(v, jax.Array) else jnp
            out.append(xp.broadcast_to(xp.asarray(v), batch + ((3,) if vec else ())))
    return tuple(out)


def _misfits(shape, widest) -> bool:
    try:
        np.broadcast_shapes(shape, widest)
        return False
    except ValueError:
        return True


#: The fastest threat anticipax responds to, m/s (a rifle bullet flies at about 1 km/s).
MAX_SPEED_MPS = 1e4


def usable(threat: Threat, duration_s=None):
    """Whether one threat (traced: inside jit, where :class:`Threat` cannot check its fields)
    is one anticipax can respond to: every field finite, radius and mass positive, gravity in
    ``[0, 1]``, moving (or falling) no faster than :data:`MAX_SPEED_MPS`, and, given the clip's
    ``duration_s``, appearing within it."""
    leaves = (threat.position_m, threat.velocity_mps, threat.radius_m, threat.mass_kg, threat.appear_time_s,
              threat.gravity)
    speed = jnp.linalg.norm(threat.velocity_mps, axis=-1)
    ok = jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))
    ok &= (threat.radius_m > 0) & (threat.mass_kg > 0) & (threat.gravity >= 0) & (threat.gravity <= 1)
    ok &= (speed <= MAX_SPEED_MPS) & ((speed > 0) | (threat.gravity > 0))
    if duration_s is not None:
        ok &= (threat.appear_time_s >= 0) & (threat.appear_time_s <= duration_s)
    return ok


def inert_unless_usable(threat: Threat, ok) -> Threat:
    """``threat`` where ``ok``, else a harmless stand-in (a small ball 1 km away, flying away from
    the origin, appearing at the clip's start), so that nothing computed from an unusable threat
    is NaN or infinite; the stand-in never hits (a response to it is the clip)."""
    dtype = threat.position_m.dtype
    inert = (jnp.asarray([1e3, 1e3, 1e3], dtype), jnp.asarray([1.0, 0.0, 0.0], dtype), jnp.asarray(0.1, dtype),
             jnp.asarray(0.5, dtype), jnp.asarray(0.0, dtype), jnp.asarray(0.0, dtype))
    given = (threat.position_m, threat.velocity_mps, threat.radius_m, threat.mass_kg, threat.appear_time_s,
             threat.gravity)
    safe = [jnp.where(ok, g, jnp.broadcast_to(i, jnp.shape(g)).astype(jnp.result_type(g))) for g, i in zip(given, inert)]
    return eqx.tree_at(lambda t: (t.position_m, t.velocity_mps, t.radius_m, t.mass_kg, t.appear_time_s, t.gravity),
                       threat, tuple(safe))


def _concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def _validate(t: Threat) -> None:
    checks = [
        ("position", t.position_m, "three finite numbers (metres)", lambda v: v.shape[-1:] == (3,)),
        ("velocity", t.velocity_mps, "three finite numbers (m/s)", lambda v: v.shape[-1:] == (3,)),
        ("radius", t.radius_m, "a finite number of metres > 0", lambda v: np.all(v > 0)),
        ("mass", t.mass_kg, "a finite number of kilograms > 0", lambda v: np.all(v > 0)),
        ("appear_time", t.appear_time_s, "a finite number of seconds", lambda v: True),
        ("gravity", t.gravity, "True/False (or 1.0/0.0)", lambda v: np.all((v == 0) | (v == 1))),
    ]
    for name, val, expected, ok in checks:
        v = np.asarray(val, np.float64)
        if not np.all(np.isfinite(v)) or not ok(v):
            raise ValueError(f"Threat {name} must be {expected}; got {np.asarray(val).tolist()!r}")
    if np.all(np.asarray(t.velocity_mps) == 0) and np.all(np.asarray(t.gravity) == 0):
        raise ValueError("Threat velocity must not be zero: a still object never arrives")
    fastest = float(np.max(np.linalg.norm(np.asarray(t.velocity_mps, np.float64), axis=-1)))
    if fastest > MAX_SPEED_MPS:
        raise ValueError(f"Threat velocity: {fastest:.3g} m/s is faster than anticipax responds to "
                         f"({MAX_SPEED_MPS:.0f} m/s)")


def _kinematics(threat: Threat, t_s):
    dt = jnp.asarray(t_s, threat.position_m.dtype) - threat.appear_time_s
    shape = jnp.broadcast_shapes(dt.shape + (1,), threat.position_m.shape)
    b = lambda x: jnp.broadcast_to(x, shape)
    g = b(jnp.asarray([0.0, -GRAVITY_MPS2, 0.0], threat.position_m.dtype) * threat.gravity[..., None])
    return b(dt[..., None]), b(threat.position_m), b(threat.velocity_mps), g


def threat_position(threat: Threat, t_s) -> Float[Array, "... 3"]:
    """Centre of the threat at clip time ``t_s`` (its path extends before it appears too).

    Arguments:
        threat: a :class:`Threat` (or a batch).
        t_s: clip time(s), seconds; broadcasts against the threat's batch.

    Returns:
        The centre ``(..., 3)``, metres.
    """
    dt, p, v, g = _kinematics(threat, t_s)
    return p + v * dt + 0.5 * g * dt * dt


def threat_velocity(threat: Threat, t_s) -> Float[Array, "... 3"]:
    """Velocity of the threat at clip time ``t_s``.

    Arguments:
        threat: a :class:`Threat` (or a batch).
        t_s: clip time(s), seconds.

    Returns:
        The velocity ``(..., 3)``, m/s.
    """
    dt, _, v, g = _kinematics(threat, t_s)
    return v + g * dt


@needs_roles
def body_frame(character, q_world, p_world) -> tuple[Float[Array, "3"], Float[Array, "3 3"]]:
    """Origin (pelvis) and axes of the body frame: rows ``forward, up, right`` in world coordinates.

    Arguments:
        character: the character.
        q_world: the joints' world rotations ``(J, 4)``.
        p_world: the joints' world positions ``(J, 3)``.

    Returns:
        ``(origin (3,), axes (3, 3))``.
    """
    rig = character.rig
    up = jnp.asarray([0.0, 1.0, 0.0], p_world.dtype)
    right = p_world[..., rig.thighs[1], :] - p_world[..., rig.thighs[0], :]
    right = right - up * right[..., 1:2]
    right = right / jnp.linalg.norm(right, axis=-1, keepdims=True)
    fwd = jnp.cross(up, right)
    return p_world[..., rig.pelvis, :], jnp.stack([fwd, jnp.broadcast_to(up, fwd.shape), right], axis=-2)


class ThreatFeatures(eqx.Module):
    """What the rules need to know about a threat, measured when it appears.

    Directions are unit vectors in the body frame at appearance, components ``(forward, up, right)``.
    ``incoming_dir_body`` points from the body toward where the threat comes from.
    """

    incoming_dir_body: Float[Array, "*b 3"]
    azimuth_rad: Float[Array, "*b"]
    elevation_rad: Float[Array, "*b"]
    size_rel_head: Float[Array, "*b"]  # threat radius / head radius
    size_rel_stature: Float[Array, "*b"]  # threat radius / stature
    mass_rel: Float[Array, "*b"]  # threat mass / body mass
    speed_rel: Float[Array, "*b"]  # speed relative to the pelvis, statures per second
    time_to_contact_s: Float[Array, "*b"]  # from appearance to contact (or to closest approach)
    contact_time_s: Float[Array, "*b"]  # on the clip's clock
    urgency: Float[Array, "*b"]  # speed_rel / time_to_contact, 1/s^2
    closest_distance_m: Float[Array, "*b"]  # surface to surface at closest approach; < 0 overlaps
    closest_point_m: Float[Array, "*b 3"]  # world threat centre at contact / closest approach
    target_point_m: Float[Array, "*b 3"]  # world point on the body nearest to it
    target_point_body: Float[Array, "*b 3"]  # the same, body frame at appearance
    region: Int[Array, "*b"]  # index into REGIONS
    threat_dir_world: Float[Array, "*b 3"]  # unit velocity of the threat relative to the pelvis at contact
    path_dir_world: Float[Array, "*b 3"]  # unit world velocity of the threat at contact
    will_hit: Bool[Array, "*b"]


@needs_roles
@compiled
def threat_features(character, motion: Motion, threat: Threat, params=None) -> ThreatFeatures:
    """Features of ``threat`` for ``character`` playing ``motion`` (see the module docstring).

    Jittable and vmappable over threats. ``params`` (``RuleParams``) sets the look-ahead window
    and the miss margin.

    Arguments:
        character: the character.
        motion: the clip it plays.
        threat: one :class:`Threat` (``jax.vmap`` for a batch).
        params: :class:`~anticipax.RuleParams` (default ``RuleParams()``).

    Returns:
        The :class:`ThreatFeatures`: direction in the body frame, sizes, speed, time to contact,
        the region it reaches, whether it will hit.
    """
    params = RuleParams() if params is None else params
    ok = usable(threat)
    threat = inert_unless_usable(threat, ok)  # so that an unusable threat gives finite features, and a miss
    dtype = jnp.result_type(motion.rotations)
    t0 = jnp.asarray(threat.appear_time_s, dtype)
    horizon = jnp.asarray(params.lookahead_s, dtype)
    ts = t0 + horizon * jnp.linspace(0.0, 1.0, LOOKAHEAD_SAMPLES, dtype=dtype)
    poses = sample(motion, ts)
    qw, pw = fk_transforms(character, poses)  # (N, J, 4), (N, J, 3)
    seg = capsule_segments(character, qw, pw)  # (N, C, 2, 3)
    _, radii, region_of = body_capsules(character)
    c = threat_position(threat, ts)  # (N, 3)
    C = seg.shape[1]
    _, dist = point_segment(jnp.broadcast_to(c[:, None, :], (LOOKAHEAD_SAMPLES, C, 3)), seg[..., 0, :], seg[..., 1, :])
    surf = dist - jnp.asarray(radii, dtype)[None, :] - threat.radius_m  # (N, C) surface gaps
    d_k = lowest(surf, axis=-1)  # (N,)
    k_min = jnp.argmin(d_k)
    hit_k = d_k <= 0
    k_hit = jnp.argmax(hit_k)  # first sample at or inside contact
    # contact time: linear interpolation of the surface distance between samples k-1 and k
    k_prev = jnp.maximum(k_hit - 1, 0)
    d0, d1 = d_k[k_prev], d_k[k_hit]
    denom = jnp.where(jnp.abs(d0 - d1) > 1e-12, d0 - d1, 1.0)
    frac = jnp.where(k_hit > 0, jnp.clip(d0 / denom, 0.0, 1.0), 0.0)
    t_hit = ts[k_prev] + frac * (ts[k_hit] - ts[k_prev])
    # between samples: the threat's path from each sample to the next (a straight segment) against
    # the capsules as they are at the earlier sample, exactly, so that a threat fast enough to
    # cross the body between two samples is not judged a miss
    u, _, between = segment_segment(c[:-1, None, :], c[1:, None, :], seg[:-1, :, 0, :], seg[:-1, :, 1, :])
    gap_i = between - jnp.asarray(radii, dtype)[None, :] - threat.radius_m  # (N-1, C)
    d_i = lowest(gap_i, axis=-1)
    i_hit = jnp.argmax(d_i <= 0)  # first interval that reaches contact
    nearest = jnp.minimum(lowest(d_k), lowest(d_i))  # surface to surface at closest approach
    sampled_hit = jnp.any(hit_k)
    # through the body unseen by the samples: contact in an interval before the one the samples see
    crossed = jnp.any(d_i <= 0) & (~sampled_hit | (i_hit < k_hit - 1))
    closer_between = ~sampled_hit & ~crossed & (jnp.min(d_i) < jnp.min(d_k))  # a miss closest between samples
    use_i = crossed | closer_between
    i_use = jnp.where(crossed, i_hit, jnp.argmin(d_i))
    cap_i = jnp.argmin(gap_i[i_use])
    t_between = ts[i_use] + u[i_use, cap_i] * (ts[i_use + 1] - ts[i_use])
    any_hit = sampled_hit | crossed
    k_use = jnp.where(use_i, i_use, jnp.where(any_hit, k_hit, k_min))
    t_c = jnp.where(use_i, t_between, jnp.where(any_hit, t_hit, ts[k_min]))
    c_use = threat_position(threat, t_c)
    # the capsule reached: at a sampled contact, the body between the samples either side of it
    # (interpolated to the contact time; the later sample alone can be a threat's travel past the
    # first touch, inside another capsule); between samples, the body at the interval's start
    w_seg = jnp.where(use_i | ~any_hit, 0.0, frac)
    k_a = jnp.where(use_i, i_use, jnp.where(any_hit, k_prev, k_min))
    k_b = jnp.where(use_i | ~any_hit, k_a, k_hit)
    seg_c = seg[k_a] + w_seg * (seg[k_b] - seg[k_a])  # (C, 2, 3)
    near, dist_c = point_segment(jnp.broadcast_to(c_use, (C, 3)), seg_c[:, 0], seg_c[:, 1])
    cap = jnp.argmin(dist_c - jnp.asarray(radii, dtype))
    target = near[cap]
    # relative velocity of the threat against the pelvis at contact
    dt_fd = jnp.asarray(motion.frame_time_s, dtype)
    pel = lambda t: fk_transforms(character, sample(motion, t))[1][character.rig.pelvis]
    v_body = (pel(t_c + 0.5 * dt_fd) - pel(t_c - 0.5 * dt_fd)) / dt_fd
    v_rel = threat_velocity(threat, t_c) - v_body
    speed = jnp.linalg.norm(v_rel)
    v_dir = safe_normalize(v_rel)
    origin, axes = body_frame(character, qw[0], pw[0])
    incoming = -(axes @ v_dir)
    ttc = jnp.maximum(t_c - t0, 1e-3)
    H = character.body.stature_m
    speed_rel = speed / H
    return ThreatFeatures(
        incoming_dir_body=incoming,
        azimuth_rad=jnp.arctan2(incoming[2], incoming[0]),
        elevation_rad=jnp.arcsin(jnp.clip(incoming[1], -1.0, 1.0)),
        size_rel_head=threat.radius_m / character.body.head_radius_m,
        size_rel_stature=threat.radius_m / H,
        mass_rel=threat.mass_kg / jnp.sum(jnp.asarray(character.body.masses_kg, dtype)),
        speed_rel=speed_rel,
        time_to_contact_s=ttc,
        contact_time_s=t_c,
        urgency=speed_rel / ttc,
        closest_distance_m=nearest,
        closest_point_m=c_use,
        target_point_m=target,
        target_point_body=axes @ (target - origin),
        region=jnp.asarray(region_of, jnp.int32)[cap],
        threat_dir_world=v_dir,
        path_dir_world=safe_normalize(threat_velocity(threat, t_c)),
        # a threat with a non-finite or absurd field (possible under jit, where Threat cannot check) is a miss
        will_hit=(nearest <= params.miss_margin_m) & ok,
    )


#: Named directions a threat can come from, as azimuth degrees in the body frame (forward 0,
#: right +90).
DIRECTIONS = {"front": 0.0, "front-right": 45.0, "right": 90.0, "back-right": 135.0, "back": 180.0,
              "back-left": -135.0, "left": -90.0, "front-left": -45.0}
#: Named target heights, as fractions of the stature.
TARGETS = {"head": 0.93, "chest": 0.72, "belly": 0.6, "knees": 0.3}


@needs_roles
def aimed_threat(character, motion: Motion, direction="front", target="chest", speed_mps=8.0, radius_m=0.1,
                 mass_kg=0.5, appear_time_s=0.3, flight_s=0.5, elevation_deg=0.0, thrown=False,
                 halted=True) -> Threat:
    """A threat described the way people describe one: coming from ``direction`` (a name in
    :data:`DIRECTIONS` or an azimuth in degrees, in the body frame when it appears) at
    ``elevation_deg`` above the horizontal, aimed at ``target`` (a name in :data:`TARGETS` or a
    height in metres) over the character's pelvis, arriving ``flight_s`` after it appears at
    ``speed_mps`` (``thrown``: on a ballistic arc through the same two points). ``halted`` aims at
    a character that stops travelling when the threat appears (as :func:`anticipax.respond`
    has it); otherwise at one that goes on with the clip. Concrete numbers, validated here;
    :func:`aim` is the same threat from traced numbers.

    Arguments:
        character: the character the threat is aimed at.
        motion: the clip it plays (the aim follows where its pelvis will be).
        direction: a name in :data:`DIRECTIONS` or an azimuth in degrees (body frame, forward 0,
            right +90).
        target: a name in :data:`TARGETS` or a height in metres.
        speed_mps: the speed at arrival along a straight path, m/s.
        radius_m: the object's radius, metres.
        mass_kg: its mass, kilograms.
        appear_time_s: when it appears, seconds on the clip's clock.
        flight_s: seconds from the appearance to the arrival.
        elevation_deg: degrees above the horizontal it comes from.
        thrown: a ballistic arc through the same two points instead of a straight line.
        halted: aim at the character that stops travelling when it appears (as the response does).

    Returns:
        A :class:`Threat`.
    """
    if isinstance(direction, str):
        if direction not in DIRECTIONS:
            raise ValueError(f"threat direction must be one of {', '.join(DIRECTIONS)} or an azimuth in degrees; "
                             f"got {direction!r}")
        az = DIRECTIONS[direction]
    else:
        az = float(direction)
    if isinstance(target, str):
        if target not in TARGETS:
            raise ValueError(f"threat target must be one of {', '.join(TARGETS)} or a height in metres; got {target!r}")
        height = TARGETS[target] * character.body.stature_m
    else:
        height = float(target)
    for name, v, ok in (("speed", speed_mps, lambda x: x > 0), ("flight", flight_s, lambda x: x > 0),
                        ("azimuth", az, lambda x: True), ("elevation", elevation_deg, lambda x: -90 <= x <= 90),
                        ("target height", height, lambda x: x >= 0), ("appear time", appear_time_s, lambda x: True)):
        if not (np.isfinite(float(v)) and ok(float(v))):
            raise ValueError(f"threat {name} out of range: {v!r}")
    over = float(RuleParams().plant_lookahead_s) if halted else None
    num = lambda x: np.asarray(float(x))  # arrays, not constants: one compiled program for every threat
    return aim(character, motion, num(az), num(elevation_deg), num(height), num(speed_mps), num(flight_s),
               num(appear_time_s), num(bool(thrown)), num(radius_m), num(mass_kg),
               halt_over_s=None if over is None else num(over))


@needs_roles
@compiled
def aim(character, motion: Motion, azimuth_deg, elevation_deg, height_m, speed_mps, flight_s, appear_time_s, thrown,
        radius_m, mass_kg, halt_over_s=None) -> Threat:
    """The threat of :func:`aimed_threat` from numbers, in JAX (traced, vmappable: the dataset
    sampler draws threats with it inside the generation program). It comes from ``azimuth_deg`` and
    ``elevation_deg`` in the body frame when it appears, aimed at height ``height_m`` over where the
    pelvis will be ``flight_s`` after ``appear_time_s``, at ``speed_mps``; ``thrown`` (bool or 0/1):
    on a ballistic arc through the same two points. With ``halt_over_s`` the character stops
    travelling when the threat appears, over that many seconds (:func:`anticipax.halt`).

    Arguments:
        character: the character.
        motion: the clip it plays.
        azimuth_deg: where it comes from, degrees in the body frame (forward 0, right +90).
        elevation_deg: degrees above the horizontal.
        height_m: the height it is aimed at, metres.
        speed_mps: its speed, m/s.
        flight_s: seconds from the appearance to the arrival.
        appear_time_s: when it appears, seconds.
        thrown: a ballistic arc (1) or a straight line (0).
        radius_m: its radius, metres.
        mass_kg: its mass, kilograms.
        halt_over_s: aim at the character that stops travelling over this many seconds, or None.

    Returns:
        A :class:`Threat` (traced values welcome).
    """
    dtype = jnp.result_type(motion.rotations)
    f = lambda x: jnp.asarray(x, dtype)
    t_a, flight, speed = f(appear_time_s), f(flight_s), f(speed_mps)
    if halt_over_s is not None:
        motion = halt(character, motion, t_a, halt_over_s)
    q, p = fk_transforms(character, sample(motion, t_a))
    _, axes = body_frame(character, q, p)
    a, e = jnp.deg2rad(f(azimuth_deg)), jnp.deg2rad(f(elevation_deg))
    src = jnp.cos(e) * jnp.cos(a) * axes[0] + jnp.sin(e) * axes[1] + jnp.cos(e) * jnp.sin(a) * axes[2]
    pelvis = fk_transforms(character, sample(motion, t_a + flight))[1][character.rig.pelvis]
    target = jnp.stack([pelvis[0], f(height_m), pelvis[2]])
    start = target + src * speed * flight
    g = jnp.asarray([0.0, -GRAVITY_MPS2, 0.0], dtype)
    thrown = f(thrown)
    v = jnp.where(thrown > 0, (target - start) / flight - 0.5 * g * flight, -src * speed)
    return Threat(start, v, f(radius_m), f(mass_kg), t_a, thrown)


#: Threat spec keys (JSON, TOML): either a full physical description or the shorthand of
#: :func:`anticipax.aimed_threat`.
_PHYSICAL = ("position", "velocity", "radius", "mass", "appear_time", "gravity")
_SHORTHAND = ("direction", "target", "speed", "size", "mass", "appear_time", "flight", "elevation", "thrown")


def _flag(v) -> bool:
    """A JSON/TOML boolean (or 0/1); anything else (the string "no") is refused."""
    if isinstance(v, bool):
        return v
    if isinstance(v, (int, float)) and v in (0, 1):
        return bool(v)
    raise ValueError(v)


def threat_from_spec(spec: dict, where: str, character, motion) -> Threat:
    """A threat from a JSON or TOML object: the physical description (``position``, ``velocity``,
    ``radius``, ``mass``, ``appear_time``, ``gravity``) or the shorthand of :func:`aimed_threat`
    (``direction``, ``target``, ``speed``, ``size``, ``mass``, ``appear_time``, ``flight``,
    ``elevation``, ``thrown``). Errors name ``where`` and the key."""
    if not isinstance(spec, dict):
        raise ValueError(f"{where}: a threat must be a JSON object; got {type(spec).__name__}")
    keys = set(spec)
    if keys & {"position", "velocity"}:
        unknown = keys - set(_PHYSICAL)
        if unknown:
            raise ValueError(f"{where}: unknown key {sorted(unknown)[0]!r} (a physical threat has "
                             f"{', '.join(_PHYSICAL)})")
        missing = [k for k in ("position", "velocity", "radius", "mass", "appear_time") if k not in spec]
        if missing:
            raise ValueError(f"{where}: missing key {missing[0]!r}")
        try:
            return Threat(spec["position"], spec["velocity"], spec["radius"], spec["mass"], spec["appear_time"],
                             spec.get("gravity", False))
        except ValueError as e:
            raise ValueError(f"{where}: {e}") from None
    unknown = keys - set(_SHORTHAND)
    if unknown:
        raise ValueError(f"{where}: unknown key {sorted(unknown)[0]!r} (expected {', '.join(_PHYSICAL)}, "
                         f"or the shorthand {', '.join(_SHORTHAND)})")
    kw = {}
    for key, arg, conv in (("direction", "direction", None), ("target", "target", None), ("speed", "speed_mps", float),
                           ("size", "radius_m", float), ("mass", "mass_kg", float),
                           ("appear_time", "appear_time_s", float), ("flight", "flight_s", float),
                           ("elevation", "elevation_deg", float), ("thrown", "thrown", _flag)):
        if key in spec:
            v = spec[key]
            if key in ("direction", "target") and not isinstance(v, str):
                conv = float
            try:
                kw[arg] = conv(v) if conv else v
            except (TypeError, ValueError):
                what = "true or false" if conv is _flag else "a number"
                raise ValueError(f"{where}: {key} must be {what}; got {v!r}") from None
    try:
        return aimed_threat(character, motion, **kw)
    except ValueError as e:
        raise ValueError(f"{where}: {e}") from None
