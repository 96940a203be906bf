"""Problems and second implementations shared by several test modules (and the benchmarks):
threat sweeps, an independent BVH reader's world positions, the mirror image of a pose."""

import functools

import bvhio
import jax
import jax.numpy as jnp
import numpy as np

import anticipax as ax
from anticipax import RuleParams, Threat

N_SWEEP = 1024  # shared with tests/test_balance.py


G = np.array([0.0, -9.81, 0.0])


def make_sweep(character, motion, n, seed=0, t0=0.3, halted=False):
    """Threats from all directions (azimuth all round, elevation -20..50 deg), aimed at head,
    chest, belly or knee height, radius 3-35 cm, speed 3-20 m/s, a quarter of them thrown.
    ``halted``: aimed at a character that stops travelling when the threat appears (as
    :func:`anticipax.respond` has it) rather than one that goes on with the clip."""
    rng = np.random.default_rng(seed)
    H = character.body.stature_m
    az = rng.uniform(-np.pi, np.pi, n)
    el = np.deg2rad(rng.uniform(-20, 50, n))
    height = rng.choice([0.93, 0.72, 0.6, 0.3], n) * H  # head, chest, belly, knee
    radius = rng.uniform(0.03, 0.35, n)
    speed = rng.uniform(3.0, 20.0, n)
    flight = rng.uniform(0.35, 0.8, n)
    thrown = rng.random(n) < 0.25
    # the incoming direction in the character's frame at t0 (forward +X, right +Z for humanoid3d)
    q, p = ax.fk_transforms(character, ax.sample(motion, t0))
    _, axes = ax.body_frame(character, q, p)
    axes = np.asarray(axes)
    src = (np.cos(el) * np.cos(az))[:, None] * axes[0] + np.sin(el)[:, None] * axes[1] + (np.cos(el) * np.sin(az))[:, None] * axes[2]
    # aim where the pelvis will be when the threat arrives (the clip keeps moving)
    if halted:
        motion = ax.halt(character, motion, t0, RuleParams().plant_lookahead_s)
    pel_then = np.asarray(ax.fk(character, ax.sample(motion, jnp.asarray(t0 + flight))))[:, character.rig.pelvis]
    aim = np.stack([pel_then[:, 0], height, pel_then[:, 2]], 1)
    p0 = aim + src * (speed * flight)[:, None]
    v = -src * speed[:, None]
    v = np.where(thrown[:, None], (aim - p0) / flight[:, None] - 0.5 * G * flight[:, None], v)
    return Threat(p0, v, radius, rng.uniform(0.05, 4.0, n), np.full(n, t0), thrown.astype(float))


def batched(fn, character, motion):
    return jax.jit(jax.vmap(lambda th: fn(character, motion, th)))


@functools.lru_cache(maxsize=None)
def sweep_results(which):
    import conftest  # noqa: F401  (the tests' paths)

    if which == "humanoid3d":
        character, motion = ax.load_default()
    else:
        character, motion = ax.load_bvh(conftest.shared_path("cmu-iclone", "002_01.bvh"))
    threats = make_sweep(character, motion, N_SWEEP)
    res = batched(ax.anticipate, character, motion)(threats)
    return character, motion, threats, res


def bvhio_world_positions(path, frames):
    """Joint world positions (file units) per frame from bvhio, in its depth-first joint order."""
    root = bvhio.readAsHierarchy(str(path))
    layout = root.layout()
    out = []
    for f in frames:
        root.loadPose(f)
        out.append([tuple(j.PositionWorld) for j, _, _ in layout])
    return [j.Name for j, _, _ in layout], np.array(out, np.float64)


def mirror_pose(character, pose: ax.Pose, pairs: list[tuple[int, int]], axis: int = 2) -> ax.Pose:
    """Reflect a pose across the world plane normal to ``axis`` (default Z, humanoid3d's left-right),
    swapping the joints in ``pairs``. Exact for characters symmetric about that plane."""
    perm = list(range(character.num_joints))
    for a, b in pairs:
        perm[a], perm[b] = b, a
    # a reflection maps (w, v) to (w, -v) except the component along the mirror normal
    sign = jnp.asarray([1.0] + [1.0 if k == axis else -1.0 for k in range(3)], pose.rotations.dtype)
    r = pose.root_position.at[..., axis].multiply(-1.0)
    return ax.Pose(r, pose.rotations[..., jnp.asarray(perm), :] * jnp.broadcast_to(sign, pose.rotations.shape), None)


def limits_rotvec(character, rotations, near=None):
    """Rotation vectors ``(..., J, 3)`` of local rotations ``(..., J, 4)`` as the limits bound them,
    by scipy: of the rotation from the limits' centre, ``c^-1 q`` (``q`` itself where there is no
    centre), the shortest; or, with ``near (..., J, 3)``, the one of its two (``v`` and
    ``v - 2 pi v/|v|``) nearest ``near``."""
    from scipy.spatial.transform import Rotation

    q = np.asarray(rotations, np.float64)
    r = Rotation.from_quat(q.reshape(-1, 4)[:, [1, 2, 3, 0]])
    if character.limits.centre is not None:
        c = np.broadcast_to(np.asarray(character.limits.centre, np.float64), q.shape[:-1] + (3,))
        r = Rotation.from_rotvec(c.reshape(-1, 3)).inv() * r
    rv = r.as_rotvec().reshape(q.shape[:-1] + (3,))
    if near is None:
        return rv
    other, has = other_rotvec(rv)
    nearer = np.sum((other - near) ** 2, -1, keepdims=True) < np.sum((rv - near) ** 2, -1, keepdims=True)
    return np.where(nearer & has, other, rv)


def other_rotvec(rv):
    """The same rotations one turn back, ``v - 2 pi v/|v|``, and whether there is one (not for no
    rotation at all), in numpy."""
    n = np.linalg.norm(rv, axis=-1, keepdims=True)
    return rv - 2.0 * np.pi * rv / np.maximum(n, 1e-12), n > 1e-6


def joint_limit_excess(character, rv, lo, hi):
    """Each joint's largest excursion ``(..., J)`` of rotation vectors ``rv (..., J, 3)`` past
    ``lo, hi`` (broadcasting against ``rv``), in numpy: on ``rv`` or on the same rotation's other
    vector, one turn back, where that lies less outside (as the limits read it; ``rv`` on a tie);
    zero for joints without limits (free and fixed)."""
    other, has = other_rotvec(rv)
    past = lambda v: np.maximum(lo - v, 0.0) + np.maximum(v - hi, 0.0)
    e = np.where((np.sum(past(other), -1, keepdims=True) < np.sum(past(rv), -1, keepdims=True)) & has,
                 past(other), past(rv))
    limited = np.asarray([t in ("ball", "hinge") for t in character.skeleton.joint_types])[:, None]
    return np.max(np.where(limited, e, 0.0), -1)
