"""Rig: the semantic roles of a character's joints, resolved once from joint names.

Rules, balance and metrics speak roles (``pelvis``, ``spine``, ``left_hand`` ...), never joint names.
Known naming families are detected automatically: DeepMimic ``humanoid3d``; CMU in its BVH naming
(``Hips``, ``LeftUpLeg``, ...), which Mixamo (``mixamorig:``) shares; CMU in its ASF/AMC naming
(``lfemur``, ``ltibia``, ...); Character Creator / iClone (``CC_Base_``). Any other rig passes a
``mapping`` from role to joint name.
"""

from __future__ import annotations

import re

import equinox as eqx

__all__ = ["Rig", "RigError", "ROLES", "REQUIRED_ROLES", "detect_rig"]

SIDES = ("left", "right")
LIMB_ROLES = ("clavicle", "upper_arm", "forearm", "hand", "thigh", "shin", "foot", "toe")
#: Every role; ``spine`` is a chain (pelvis to neck, exclusive), the rest single joints.
ROLES = ("pelvis", "spine", "neck", "head") + tuple(f"{s}_{r}" for s in SIDES for r in LIMB_ROLES)
OPTIONAL_ROLES = tuple(f"{s}_{r}" for s in SIDES for r in ("clavicle", "toe"))
REQUIRED_ROLES = tuple(r for r in ROLES if r not in OPTIONAL_ROLES)


class RigError(ValueError):
    """A rig whose roles cannot be resolved; the message lists the missing roles."""


class Rig(eqx.Module):
    """Joint index of every role (static). Optional roles absent from the rig are ``-1``.

    ``spine`` lists the joints from just above the pelvis up to (not including) the neck.
    ``family`` says which naming convention matched, or ``"custom"``.
    """

    pelvis: int = eqx.field(static=True)
    spine: tuple[int, ...] = eqx.field(static=True)
    neck: int = eqx.field(static=True)
    head: int = eqx.field(static=True)
    clavicles: tuple[int, int] = eqx.field(static=True)
    upper_arms: tuple[int, int] = eqx.field(static=True)
    forearms: tuple[int, int] = eqx.field(static=True)
    hands: tuple[int, int] = eqx.field(static=True)
    thighs: tuple[int, int] = eqx.field(static=True)
    shins: tuple[int, int] = eqx.field(static=True)
    feet: tuple[int, int] = eqx.field(static=True)
    toes: tuple[int, int] = eqx.field(static=True)
    family: str = eqx.field(static=True, default="custom")

    @property
    def arm_chains(self) -> tuple[tuple[int, int, int], tuple[int, int, int]]:
        """``(upper arm, forearm, hand)`` of the left and the right arm."""
        return tuple((self.upper_arms[s], self.forearms[s], self.hands[s]) for s in range(2))

    @property
    def leg_chains(self) -> tuple[tuple[int, int, int], tuple[int, int, int]]:
        """``(thigh, shin, foot)`` of the left and the right leg."""
        return tuple((self.thighs[s], self.shins[s], self.feet[s]) for s in range(2))

    def role(self, name: str):
        """Joint index (or tuple for ``spine``) of a role name such as ``"left_hand"``."""
        if name in ("pelvis", "spine", "neck", "head"):
            return getattr(self, name)
        for i, s in enumerate(SIDES):
            if name.startswith(s + "_"):
                r = name[len(s) + 1 :]
                plural = {"upper_arm": "upper_arms", "forearm": "forearms", "hand": "hands", "thigh": "thighs",
                          "shin": "shins", "foot": "feet", "toe": "toes", "clavicle": "clavicles"}.get(r)
                if plural:
                    return getattr(self, plural)[i]
        raise KeyError(f"unknown role {name!r}; roles are {ROLES}")

    def as_dict(self, names: tuple[str, ...]) -> dict[str, object]:
        """Role to joint name(s), for printing."""
        out: dict[str, object] = {}
        for r in ROLES:
            v = self.role(r)
            out[r] = tuple(names[i] for i in v) if isinstance(v, tuple) else (names[v] if v >= 0 else None)
        return out


# ---------------------------------------------------------------------------------------------
# Naming families. Names are normalised (namespace prefixes such as "mixamorig:" dropped, lower
# case, "_", "-", "." and spaces removed) before matching. {s} is "l"/"r", {side} "left"/"right".
# Each entry lists candidates in order of preference.
# ---------------------------------------------------------------------------------------------

_FAMILIES: dict[str, dict[str, tuple[str, ...]]] = {
    "deepmimic": {
        "pelvis": ("root",),
        "spine": ("chest",),
        "neck": ("neck",),
        "head": ("neck",),  # humanoid3d's "neck" body is the head sphere
        "upper_arm": ("{side}shoulder",),
        "forearm": ("{side}elbow",),
        "hand": ("{side}wrist",),
        "thigh": ("{side}hip",),
        "shin": ("{side}knee",),
        "foot": ("{side}ankle",),
    },
    "cmu-bvh": {  # also Mixamo, Truebones, most MotionBuilder exports
        "pelvis": ("hips", "hip", "pelvis"),
        "spine": ("lowerback", "spine", "spine1", "spine2", "spine3", "chest", "upperchest"),
        "neck": ("neck", "neck1"),
        "head": ("head",),
        "clavicle": ("{side}shoulder", "{side}collar"),
        "upper_arm": ("{side}arm", "{side}upperarm"),
        "forearm": ("{side}forearm", "{side}lowerarm"),
        "hand": ("{side}hand",),
        "thigh": ("{side}upleg", "{side}upperleg", "{side}thigh"),
        "shin": ("{side}leg", "{side}lowerleg", "{side}shin"),
        "foot": ("{side}foot",),
        "toe": ("{side}toebase", "{side}toe"),
    },
    "cmu-amc": {
        "pelvis": ("root", "hips"),
        "spine": ("lowerback", "upperback", "thorax"),
        "neck": ("lowerneck", "neck"),
        "head": ("head",),
        "clavicle": ("{s}clavicle",),
        "upper_arm": ("{s}humerus",),
        "forearm": ("{s}radius",),
        "hand": ("{s}wrist",),
        "thigh": ("{s}femur",),
        "shin": ("{s}tibia",),
        "foot": ("{s}foot",),
        "toe": ("{s}toes",),
    },
    "character-creator": {
        "pelvis": ("ccbasehip",),
        "spine": ("ccbasewaist", "ccbasespine01", "ccbasespine02"),
        "neck": ("ccbasenecktwist01", "ccbaseneck"),
        "head": ("ccbasehead",),
        "clavicle": ("ccbase{s}clavicle",),
        "upper_arm": ("ccbase{s}upperarm",),
        "forearm": ("ccbase{s}forearm",),
        "hand": ("ccbase{s}hand",),
        "thigh": ("ccbase{s}thigh",),
        "shin": ("ccbase{s}calf",),
        "foot": ("ccbase{s}foot",),
        "toe": ("ccbase{s}toebase",),
    },
}


def normalise_name(name: str) -> str:
    """Joint name without namespace prefixes and punctuation, lower case."""
    name = name.rsplit(":", 1)[-1].rsplit("|", 1)[-1]
    return re.sub(r"[\s_\-.]", "", name).lower()


def _resolve(family: dict[str, tuple[str, ...]], norm: dict[str, int], parents) -> tuple[dict, list[str]]:
    found: dict[str, object] = {}
    missing: list[str] = []

    def first(cands, **fmt):
        for c in cands:
            j = norm.get(c.format(**fmt))
            if j is not None:
                return j
        return -1

    for role in ("pelvis", "neck", "head"):
        found[role] = first(family.get(role, ()))
        if found[role] < 0:
            missing.append(role)
    found["spine"] = tuple(j for j in (norm.get(c) for c in family.get("spine", ())) if j is not None)
    if not found["spine"]:
        missing.append("spine")
    for limb in LIMB_ROLES:
        pair = []
        for side in SIDES:
            j = first(family.get(limb, ()), side=side, s=side[0])
            pair.append(j)
            if j < 0 and f"{side}_{limb}" in REQUIRED_ROLES:
                missing.append(f"{side}_{limb}")
        found[limb] = tuple(pair)
    return found, missing


def _is_ancestor(parents, a: int, b: int) -> bool:
    while b >= 0:
        if b == a:
            return True
        b = parents[b]
    return False


def _check_chains(found: dict, parents, names) -> list[str]:
    """Roles must form chains: pelvis above spine above neck above head, shoulder above elbow..."""
    problems = []

    def need(a, b, what):
        if a >= 0 and b >= 0 and not _is_ancestor(parents, a, b):
            problems.append(f"{what}: {names[a]!r} is not an ancestor of {names[b]!r}")

    chain = [found["pelvis"], *found["spine"], found["neck"], found["head"]]
    for a, b in zip(chain, chain[1:]):
        need(a, b, "spine chain")
    for i in range(2):
        limb = [found[r][i] for r in ("clavicle", "upper_arm", "forearm", "hand") if found[r][i] >= 0]
        for a, b in zip(limb, limb[1:]):
            need(a, b, f"{SIDES[i]} arm")
        leg = [found["pelvis"]] + [found[r][i] for r in ("thigh", "shin", "foot", "toe") if found[r][i] >= 0]
        for a, b in zip(leg, leg[1:]):
            need(a, b, f"{SIDES[i]} leg")
    return problems


def _make(found: dict, family: str) -> Rig:
    return Rig(
        pelvis=found["pelvis"], spine=tuple(found["spine"]), neck=found["neck"], head=found["head"],
        clavicles=found["clavicle"], upper_arms=found["upper_arm"], forearms=found["forearm"],
        hands=found["hand"], thighs=found["thigh"], shins=found["shin"], feet=found["foot"],
        toes=found["toe"], family=family,
    )


def detect_rig(names: tuple[str, ...], parents: tuple[int, ...], mapping: dict | None = None) -> Rig:
    """Resolve roles from joint names, or from ``mapping`` (role -> joint name; ``spine`` a list).

    Raises :class:`RigError` listing the roles that could not be found (for the closest family).
    """
    if mapping is not None:
        index = {n: i for i, n in enumerate(names)}
        unknown_roles = sorted(set(mapping) - set(ROLES))
        if unknown_roles:
            raise RigError(f"rig mapping has unknown roles {unknown_roles}; roles are {list(ROLES)}")
        found: dict[str, object] = {}
        missing = []

        def look(role, n):
            if n is None:
                return -1
            if n not in index:
                raise RigError(f"rig mapping: role {role!r} names joint {n!r}, which the skeleton does not have")
            return index[n]

        for role in ("pelvis", "neck", "head"):
            found[role] = look(role, mapping.get(role))
        spine = mapping.get("spine", ())
        found["spine"] = tuple(look("spine", n) for n in ([spine] if isinstance(spine, str) else spine))
        for limb in LIMB_ROLES:
            found[limb] = tuple(look(f"{s}_{limb}", mapping.get(f"{s}_{limb}")) for s in SIDES)
        for r in REQUIRED_ROLES:
            v = found.get(r) if r in found else found[r.split("_", 1)[1]][SIDES.index(r.split("_", 1)[0])]
            if v == -1 or v == ():
                missing.append(r)
        if missing:
            raise RigError(f"rig mapping is missing required roles: {', '.join(missing)}")
        problems = _check_chains(found, parents, names)
        if problems:
            raise RigError("rig mapping does not form chains: " + "; ".join(problems))
        return _make(found, "custom")

    norm: dict[str, int] = {}
    for i, n in enumerate(names):
        norm.setdefault(normalise_name(n), i)
    best = None
    for fam, table in _FAMILIES.items():
        found, missing = _resolve(table, norm, parents)
        if not missing and not _check_chains(found, parents, names):
            return _make(found, fam)
        if best is None or len(missing) < len(best[1]):
            best = (fam, missing)
    fam, missing = best
    raise RigError(
        "cannot map the skeleton's joints to roles: missing "
        + ", ".join(missing or ["(roles found but not in chains)"])
        + f" (closest naming family: {fam}). Pass rig={{role: joint name}} for the roles "
        + f"{', '.join(REQUIRED_ROLES)}; joints are: {', '.join(names[:40])}{' ...' if len(names) > 40 else ''}"
    )
