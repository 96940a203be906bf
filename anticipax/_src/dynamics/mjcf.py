"""MuJoCo models (MJCF XML) of a character, and the maps between anticipax's and MuJoCo's state
vectors.

The exported model is the integrator's model: the same joints (welded ones have none), masses,
COMs, full inertias, armature, damping, collision shapes and time step, with Y up (gravity along
-Y, the ground plane's normal +Y), MuJoCo's Euler integrator (semi-implicit, damping implicit, as
:func:`anticipax.dynamics.step`). Body shapes collide with the ground and the ball, not with each
other; a massless moving body gets a nanogram (:data:`TINY_MASS_KG`), which MuJoCo requires. Joint
limits are written when ``limits`` is set (a ball joint's as a cone of its largest
rotation-vector limit, widened by the angle of the limits' centre where they are measured from one:
MuJoCo measures a ball joint's cone from its zero, at most a half turn). There are no actuators: drive it with ``qfrc_applied``.
"""

from __future__ import annotations

import numpy as np
from xml.sax.saxutils import quoteattr

from .model import Model, make_model
from .physics import DEFAULT_DT_S

__all__ = ["to_mjcf", "mujoco_indices", "to_mujoco_state", "from_mujoco_state"]


#: The mass written for a massless moving body (MuJoCo requires one); kg.
TINY_MASS_KG = 1e-9


def _f(x) -> str:
    return " ".join(f"{float(v):.10g}" for v in np.ravel(x))


def to_mjcf(character, *, dt_s: float = DEFAULT_DT_S, gravity_mps2: float = 9.81, ground: bool = True,
            ball: tuple[float, float] | None = None, friction: float = 0.9, limits: bool = True,
            model: Model | None = None) -> str:
    """A MuJoCo MJCF model of ``character`` (or of ``model``, a :class:`~anticipax.dynamics.Model`,
    when given) as an XML string. ``ball=(radius_m, mass_kg)`` adds the threat as a free sphere
    named ``ball``; ``ground`` a plane at Y = 0.

    Arguments:
        character: the character.
        dt_s: the model's time step, seconds.
        gravity_mps2: gravity, m/s^2.
        ground: add a ground plane.
        ball: ``(radius_m, mass_kg)`` of a free ball, or None.
        friction: the contact friction.
        limits: write the joint limits as MuJoCo ranges.
        model: an articulated-body model to write instead of the character's.

    Returns:
        The MJCF XML text.
    """
    m = make_model(character) if model is None else model
    if not (np.isfinite(dt_s) and dt_s > 0):
        raise ValueError(f"to_mjcf: dt_s must be a positive number of seconds; got {dt_s!r}")
    skel = m.skeleton
    names = skel.names
    offsets = np.asarray(skel.offsets_m, float)
    axes = np.asarray(skel.hinge_axes, float)
    mass = np.asarray(m.masses_kg, float)
    com = np.asarray(m.com_local_m, float)
    inertia = np.asarray(m.inertia_local, float)
    arm = np.asarray(m.armature, float)
    damp = np.asarray(m.damping, float)
    lo, hi = np.asarray(m.limit_lo, float), np.asarray(m.limit_hi, float)
    centre = np.zeros_like(lo) if m.limit_centre is None else np.asarray(m.limit_centre, float)
    sh = m.shapes
    sc, sa, ss = (np.asarray(x, float) for x in (sh.center_local_m, sh.axis_local, sh.size_m))
    children: dict[int, list[int]] = {}
    for j, p in enumerate(skel.parents):
        children.setdefault(p, []).append(j)
    out = [f"<mujoco model={quoteattr(m.name)}>",
           '  <compiler angle="radian" inertiafromgeom="false" autolimits="true"/>',
           f'  <option timestep="{dt_s:.10g}" gravity="0 {-gravity_mps2:.10g} 0" integrator="Euler"/>',
           f'  <default><geom contype="1" conaffinity="0" friction="{friction:.6g} 0.005 0.0001"/></default>',
           "  <worldbody>"]
    if ground:
        out.append(f'    <geom name="ground" type="plane" size="0 0 1" zaxis="0 1 0" contype="0" conaffinity="1" '
                   f'friction="{friction:.6g} 0.005 0.0001"/>')

    def body(j, depth):
        pad = "  " * depth
        pos = offsets[j] if j > 0 else (offsets[0] if m.joint_types[0] == "fixed" else np.zeros(3))
        out.append(f"{pad}<body name={quoteattr(names[j])} pos=\"{_f(pos)}\">")
        t = m.joint_types[j]
        v0 = m.v_start[j]
        if t == "free":
            out.append(f"{pad}  <freejoint name={quoteattr(names[j])}/>")
        elif t in ("ball", "hinge"):
            attrs = f'name={quoteattr(names[j])} type="{t}" damping="{damp[v0]:.10g}" armature="{arm[v0]:.10g}"'
            if t == "hinge":
                a = axes[j] / np.linalg.norm(axes[j])
                attrs += f' axis="{_f(a)}"'
                if limits:
                    w = a * a
                    attrs += f' range="{float(lo[j] @ w):.10g} {float(hi[j] @ w):.10g}"'
            elif limits:
                cone = max(np.abs(lo[j]).max(), np.abs(hi[j]).max()) + float(np.linalg.norm(centre[j]))
                attrs += f' range="0 {min(cone, np.pi):.10g}"'
            out.append(f"{pad}  <joint {attrs}/>")
        if mass[j] > 0:
            I = inertia[j]
            full = (I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2])
            out.append(f'{pad}  <inertial pos="{_f(com[j])}" mass="{mass[j]:.10g}" fullinertia="{_f(full)}"/>')
        elif t != "fixed":
            # MuJoCo refuses a massless body that moves (a rig's helper root, a massless clavicle):
            # a nanogram, with negligible inertia, stands in for nothing
            out.append(f'{pad}  <inertial pos="0 0 0" mass="{TINY_MASS_KG:g}" diaginertia="1e-12 1e-12 1e-12"/>')
        for s, (sj, kind) in enumerate(zip(sh.joint, sh.kind)):
            if sj != j:
                continue
            if kind == "sphere":
                out.append(f'{pad}  <geom type="sphere" pos="{_f(sc[s])}" size="{ss[s, 0]:.10g}"/>')
            elif kind == "capsule":
                a, b = sc[s] - sa[s] * ss[s, 1], sc[s] + sa[s] * ss[s, 1]
                out.append(f'{pad}  <geom type="capsule" fromto="{_f(a)} {_f(b)}" size="{ss[s, 0]:.10g}"/>')
            else:
                out.append(f'{pad}  <geom type="box" pos="{_f(sc[s])}" size="{_f(ss[s])}"/>')
        for c in children.get(j, []):
            body(c, depth + 1)
        out.append(f"{pad}</body>")

    body(0, 2)
    if ball is not None:
        r, bm = (float(x) for x in ball)
        if not (r > 0 and bm > 0):
            raise ValueError(f"to_mjcf: ball must be (radius_m > 0, mass_kg > 0); got {ball!r}")
        out += ['    <body name="ball" pos="0 1000 0">', '      <freejoint name="ball"/>',
                f'      <geom type="sphere" size="{r:.10g}" mass="{bm:.10g}" contype="1" conaffinity="1"/>',
                f'      <inertial pos="0 0 0" mass="{bm:.10g}" diaginertia="{_f([0.4 * bm * r * r] * 3)}"/>',
                "    </body>"]
    out += ["  </worldbody>", "</mujoco>", ""]
    return "\n".join(out)


def mujoco_indices(model: Model, mj_model) -> tuple[np.ndarray, np.ndarray]:
    """Index arrays ``(qpos_index (nq,), qvel_index (nv,))`` with ``qpos[qpos_index] = q`` and
    ``qvel[qvel_index] = qd`` for the MuJoCo model ``to_mjcf`` wrote (joints matched by name).

    Arguments:
        model: the articulated-body :class:`Model` (:func:`make_model`).
        mj_model: the MuJoCo model :func:`to_mjcf` wrote, loaded.

    Returns:
        ``(qpos_index (nq,), qvel_index (nv,))``.
    """
    import mujoco

    qi, vi = np.zeros(model.nq, int), np.zeros(model.nv, int)
    sizes = {"free": (7, 6), "ball": (4, 3), "hinge": (1, 1)}
    for j, t in enumerate(model.joint_types):
        if t == "fixed":
            continue
        jid = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_JOINT, model.names[j])
        if jid < 0:
            raise ValueError(f"the MuJoCo model has no joint named {model.names[j]!r}")
        nq, nv = sizes[t]
        qi[model.q_start[j]:model.q_start[j] + nq] = mj_model.jnt_qposadr[jid] + np.arange(nq)
        vi[model.v_start[j]:model.v_start[j] + nv] = mj_model.jnt_dofadr[jid] + np.arange(nv)
    return qi, vi


def to_mujoco_state(model: Model, mj_model, mj_data, q, qd) -> None:
    """Write ``q``, ``qd`` into ``mj_data.qpos``/``qvel`` (the ball's entries are left alone).

    Arguments:
        model: the articulated-body :class:`Model` (:func:`make_model`).
        mj_model: the MuJoCo model.
        mj_data: its data, written in place.
        q: generalized coordinates ``(nq,)``.
        qd: generalized velocities ``(nv,)``.

    Returns:
        None.
    """
    qi, vi = mujoco_indices(model, mj_model)
    mj_data.qpos[qi] = np.asarray(q, float)
    mj_data.qvel[vi] = np.asarray(qd, float)


def from_mujoco_state(model: Model, mj_model, mj_data) -> tuple[np.ndarray, np.ndarray]:
    """``(q, qd)`` of ``mj_data`` in anticipax's order.

    Arguments:
        model: the articulated-body :class:`Model` (:func:`make_model`).
        mj_model: the MuJoCo model.
        mj_data: its data.

    Returns:
        ``(q (nq,), qd (nv,))`` in anticipax's order.
    """
    qi, vi = mujoco_indices(model, mj_model)
    return np.array(mj_data.qpos[qi]), np.array(mj_data.qvel[vi])
