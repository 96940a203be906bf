"""Character = Skeleton (topology, offsets) + Rig (semantic roles) + Body (mass) + joint limits."""

from __future__ import annotations

import equinox as eqx
import numpy as np

from .body import Body, Reference, body_from_bones, body_from_de_leva
from .limits import JointLimits, anatomical_limits
from .params import RuleParams
from .rig import Rig, RigError, detect_rig
from .skeleton import Skeleton

__all__ = ["Character", "make_character", "strip_metadata", "compiled", "upper_body_mask"]


class Character(eqx.Module):
    """A character: ``skeleton``, ``rig``, ``body``, ``limits`` and a ``name``."""

    skeleton: Skeleton
    rig: Rig
    body: Body
    limits: JointLimits
    name: str = eqx.field(static=True, default="character")
    #: metres per unit of the file it came from, and that file's up axis; ``save_bvh`` writes back
    #: in these by default so a file round-trips channel for channel.
    file_scale_m: float = eqx.field(static=True, default=1.0)
    file_up: str = eqx.field(static=True, default="y")
    #: whether that file's position channels were offsets from the OFFSET (see ``load_bvh``)
    file_positions_add: bool = eqx.field(static=True, default=False)

    @property
    def num_joints(self) -> int:
        return self.skeleton.num_joints

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self.skeleton.names

    def summary(self) -> str:
        s = self.skeleton
        roles = self.rig.as_dict(s.names)
        lines = [
            f"character {self.name!r}: {s.num_joints} joints, rig family {self.rig.family}"
            + ("" if self.rig.resolved else f" ({self.rig.unresolved})"),
            f"  mass {self.body.total_mass_kg:.1f} kg ({self.body.source}), stature {float(self.body.stature_m):.2f} m",
            f"  limits: {self.limits.source}",
            "  roles: " + ", ".join(f"{k}={v}" for k, v in roles.items() if v),
        ]
        return "\n".join(lines)


def upper_body_mask(character) -> np.ndarray:
    """Static mask ``(J,)`` of the joints above the hips (everything but the legs)."""
    m = np.ones(character.num_joints, bool)
    for t in character.rig.thighs:
        m[[t, *character.skeleton.descendants(t)]] = False
    return m


def compiled(fn):
    """``fn(character, ...)`` compiled on its own (``eqx.filter_jit``: arrays are arguments,
    everything else static), with the character's metadata stripped (:func:`strip_metadata`) and
    :class:`~anticipax.RuleParams` made arrays (:meth:`~anticipax.RuleParams.arrays`), so
    one program serves every character of a topology and every call after the first costs a
    dispatch. Nested in another program it is traced inline once per signature."""
    import functools

    jitted = eqx.filter_jit(fn)

    as_args = lambda a: a.arrays() if isinstance(a, RuleParams) else a

    @functools.wraps(fn)
    def call(character, *args, **kwargs):
        args = tuple(map(as_args, args))
        kwargs = {k: as_args(v) for k, v in kwargs.items()}
        return jitted(strip_metadata(character) if isinstance(character, Character) else character, *args, **kwargs)

    call.jitted = jitted
    return call


def strip_metadata(character: Character) -> Character:
    """The character as compiled programs see it: names, sources and file facts replaced by fixed
    values, so every character of the same topology (joint parents, types, channels, roles) shares
    one compiled program; its numbers (offsets, masses, limits) are arguments, not constants."""
    import dataclasses

    skel = character.skeleton
    body = character.body
    shapes = None if body.shapes is None else dataclasses.replace(body.shapes, source="")
    return Character(
        skeleton=dataclasses.replace(skel, names=tuple(f"j{j}" for j in range(skel.num_joints)),
                                     channels=tuple(() for _ in skel.channels)),
        rig=dataclasses.replace(character.rig, family=""),
        body=dataclasses.replace(body, source="", shapes=shapes),
        limits=dataclasses.replace(character.limits, source=""),
    )


def make_character(skeleton: Skeleton, rig: Rig | dict | None = None, body: Body | None = None,
                   limits: JointLimits | None = None, body_mass_kg: float = 70.0, name: str = "character",
                   file_scale_m: float = 1.0, file_up: str = "y", reference=None,
                   file_positions_add: bool = False) -> Character:
    """Assemble a Character, detecting the rig from joint names and filling in de Leva masses
    (measured in ``reference``, a :class:`~anticipax.body.Reference` pose) and anatomical limits
    where the caller gives none. A skeleton whose roles cannot be resolved (and no ``rig``
    mapping) gets a rig without roles (:meth:`~anticipax.Rig.none`) and masses by bone length:
    FK, COM, saving and viewing work; what needs roles raises :class:`~anticipax.RigError`.

    Arguments:
        skeleton: the :class:`~anticipax.Skeleton`.
        rig: a :class:`~anticipax.Rig`, a role mapping, or None to resolve the roles.
        body: the segment masses and shapes, or None for de Leva's.
        limits: the joint limits, or None for the anatomical ones.
        body_mass_kg: the body's mass for de Leva's segments.
        name: the character's name.
        file_scale_m: metres per unit of the file it came from (for writing back).
        file_up: the file's up axis (for writing back).
        reference: the pose the body is measured in (default: the rest pose).
        file_positions_add: the file's root positions add to its OFFSET (for writing back).

    Returns:
        The :class:`Character`.
    """
    if not isinstance(rig, Rig):
        pose = reference if reference is not None else Reference(skeleton)
        try:
            rig = detect_rig(skeleton.names, skeleton.parents, mapping=rig, positions=pose.p,
                             end_site_parents=skeleton.end_site_parents, end_positions=pose.e)
        except RigError as e:
            if rig is not None:  # a mapping that does not fit is the caller's error
                raise
            rig = Rig.none(str(e))
    if body is None:
        body = (body_from_de_leva(skeleton, rig, body_mass_kg, reference) if rig.resolved
                else body_from_bones(skeleton, body_mass_kg, reference))
    if limits is None:  # about the pose the character stands in (a rig's rest rotations can be anything)
        limits = anatomical_limits(skeleton, rig, None if reference is None else reference.rotations)
    return Character(skeleton, rig, body, limits, name, file_scale_m, file_up, file_positions_add)
