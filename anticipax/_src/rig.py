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
import numpy as np

__all__ = ["Rig", "RigError", "RigWarning", "ROLES", "REQUIRED_ROLES", "detect_rig", "rig_from_structure"]

SIDES = ("left", "right")
LIMB_ROLES = ("clavicle", "upper_arm", "forearm", "hand", "thigh", "shin", "foot", "toe")
#: Every role; ``spine`` is a chain (pelvis to neck, exclusive), the rest single joints.
ROLES = ("pelvis", "spine", "neck", "head") + tuple(f"{s}_{r}" for s in SIDES for r in LIMB_ROLES)
OPTIONAL_ROLES = tuple(f"{s}_{r}" for s in SIDES for r in ("clavicle", "toe"))
REQUIRED_ROLES = tuple(r for r in ROLES if r not in OPTIONAL_ROLES)


class RigError(ValueError):
    """A rig whose roles cannot be resolved; the message lists the missing roles."""


class RigWarning(UserWarning):
    """A skeleton loaded without roles: what needs them will raise :class:`RigError`."""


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
    #: why no roles could be resolved, for a rig without them (:meth:`none`); empty otherwise
    unresolved: str = eqx.field(static=True, default="")

    @classmethod
    def none(cls, reason: str) -> "Rig":
        """A rig without roles (a skeleton that is not a recognisable humanoid): FK, COM, saving
        and viewing work on it; what needs roles raises :class:`RigError` with ``reason``."""
        no = (-1, -1)
        return cls(pelvis=-1, spine=(), neck=-1, head=-1, clavicles=no, upper_arms=no, forearms=no, hands=no,
                   thighs=no, shins=no, feet=no, toes=no, family="none", unresolved=reason or "no roles given")

    @property
    def resolved(self) -> bool:
        """Whether the rig has its roles (every rig but :meth:`none`'s)."""
        return not self.unresolved

    def require(self, what: str) -> None:
        """Raise :class:`RigError` if the rig has no roles, naming ``what`` needs them."""
        if self.unresolved:
            raise RigError(f"{what} needs the character's roles ({', '.join(REQUIRED_ROLES)}), and this character "
                           f"has none: {self.unresolved}. Load it with rig= a role mapping or rig file "
                           "(`anticipax rig FILE.bvh --write rig.json` writes one to edit)")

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

    def as_index_dict(self) -> dict[str, object]:
        """Role to joint index (a tuple for ``spine``; ``-1`` for an absent optional role)."""
        return {r: self.role(r) for r in ROLES}

    def as_mapping(self, names: tuple[str, ...]) -> dict[str, object]:
        """Role to joint name (a list for ``spine``), the roles present only: what ``rig=`` takes
        and ``anticipax rig --write`` writes."""
        out: dict[str, object] = {}
        for r, v in self.as_index_dict().items():
            if isinstance(v, tuple):
                out[r] = [names[i] for i in v]
            elif v >= 0:
                out[r] = names[v]
        return out

    def as_dict(self, names: tuple[str, ...]) -> dict[str, object]:
        """Role to joint name(s), for printing."""
        out: dict[str, object] = {}
        for r in ROLES:
            v = self.role(r)
            out[r] = tuple(names[i] for i in v) if isinstance(v, tuple) else (names[v] if v >= 0 else None)
        return out


def needs_roles(fn):
    """``fn(character, ...)`` raising :class:`RigError` (naming ``fn``) for a character whose rig
    has no roles, before any work: the edge of everything that speaks roles."""
    import functools

    @functools.wraps(fn)
    def call(character, *args, **kwargs):
        rig = getattr(character, "rig", None)
        if rig is not None:
            rig.require(fn.__name__)
        return fn(character, *args, **kwargs)

    return call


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


def helper_joints(parents, pelvis: int) -> frozenset[int]:
    """The joints above the pelvis in the tree (a root at the floor, a "reference" or "Hips
    helper" joint): they carry the body but are no part of it, so they are not drawn as bones."""
    if pelvis < 0:  # a rig without roles: every joint is drawn
        return frozenset()
    above, j = set(), parents[pelvis]
    while j >= 0:
        above.add(int(j))
        j = parents[j]
    return frozenset(above)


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


def detect_rig(names: tuple[str, ...], parents: tuple[int, ...], mapping: dict | None = None, *,
               positions=None, end_site_parents=(), end_positions=None) -> Rig:
    """Resolve the roles of a skeleton's joints.

    Arguments:
        names: the joint names.
        parents: every joint's parent (``-1`` for the root), parents before children.
        mapping: role to joint name (``spine`` a list), over everything else; or None.
        positions: the joints' positions ``(J, 3)`` in a pose of the skeleton (a reference frame
            where the character stands, or the rest pose), in any right-handed frame; with them, a
            skeleton no naming family matches is resolved from its structure
            (:func:`rig_from_structure`).
        end_site_parents: the joint of every End Site.
        end_positions: the End Sites' positions in the same pose.

    Returns:
        The :class:`Rig`: from ``mapping``, else the first naming family that resolves every
        required role in chains, else the structure.

    Raises :class:`RigError` naming the roles that could not be found (for the closest family)
    and why the structure did not resolve them.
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
    if positions is not None:
        try:
            return rig_from_structure(names, parents, positions, end_site_parents, end_positions)
        except RigError as e:
            why = f"; from the structure: {e}"
    else:
        why = ""
    raise RigError(
        "cannot map the skeleton's joints to roles: missing "
        + ", ".join(missing or ["(roles found but not in chains)"])
        + f" (closest naming family: {fam}). Pass rig={{role: joint name}} for the roles "
        + f"{', '.join(REQUIRED_ROLES)}; joints are: {', '.join(names[:40])}{' ...' if len(names) > 40 else ''}"
        + why
    )


# ---------------------------------------------------------------------------------------------
# Roles from structure: the tree and the rest (or reference) pose; names only as hints
# ---------------------------------------------------------------------------------------------

_SIDE_HINTS = {
    0: re.compile(r"(^|[^a-z])(l|left)([^a-z]|$)|^left|left$|^l(?=[A-Z])|_l$|\.l$", re.I),
    1: re.compile(r"(^|[^a-z])(r|right)([^a-z]|$)|^right|right$|^r(?=[A-Z])|_r$|\.r$", re.I),
}


def _side_hint(name: str) -> int:
    """0 for a name that says left, 1 for right, -1 for neither or both."""
    raw = name.rsplit(":", 1)[-1].rsplit("|", 1)[-1]
    left, right = bool(_SIDE_HINTS[0].search(raw)), bool(_SIDE_HINTS[1].search(raw))
    if left == right:
        n = normalise_name(raw)
        left, right = n.startswith("left") or n.endswith("left"), n.startswith("right") or n.endswith("right")
    return 0 if left and not right else 1 if right and not left else -1


def _lca(parents, a: int, b: int) -> int:
    up = set()
    while a >= 0:
        up.add(a)
        a = parents[a]
    while b not in up:
        b = parents[b]
    return b


def _path(parents, top: int, leaf: int) -> list[int]:
    """Joints from just below ``top`` down to ``leaf`` (``top`` excluded)."""
    out = []
    while leaf != top:
        out.append(leaf)
        leaf = parents[leaf]
    return out[::-1]


class _Tree:
    """The skeleton's tree with its rest (or reference) pose: joint positions ``p (J, 3)``, every
    joint's reach (the longest path along bones to a leaf below it, End Sites included) and the
    decomposition of the tree into longest paths (each leaf's branch: from where it leaves a
    longer path down to it)."""

    def __init__(self, parents, p, end_parents, e):
        J = len(parents)
        self.parents, self.p = parents, p
        self.children = [[] for _ in range(J)]
        for j in range(1, J):
            self.children[parents[j]].append(j)
        tip = np.zeros(J)  # the longest End Site of a joint
        self.end = [None] * J  # and where it is
        for par, pos in zip(end_parents, e):
            if float(np.linalg.norm(pos - p[par])) > tip[par]:
                tip[par], self.end[par] = float(np.linalg.norm(pos - p[par])), pos
        self.bone = np.array([0.0] + [float(np.linalg.norm(p[j] - p[parents[j]])) for j in range(1, J)])
        reach, heavy = tip.copy(), [-1] * J
        for j in range(J - 1, -1, -1):  # children after parents: every child done before its parent
            for c in self.children[j]:
                if self.bone[c] + reach[c] > reach[j] or (heavy[j] < 0 and self.bone[c] + reach[c] >= reach[j]):
                    reach[j], heavy[j] = self.bone[c] + reach[c], c
        self.reach, self.heavy, self.tip = reach, heavy, tip
        self.leaves = [j for j in range(J) if not self.children[j]]

    def branch_length(self, leaf: int) -> float:
        """Length of ``leaf``'s branch: from where it leaves a longer path (End Site included)."""
        j = leaf
        while j > 0 and self.heavy[self.parents[j]] == j:
            j = self.parents[j]
        return float(self.bone[j] + self.reach[j]) if j > 0 else float(self.reach[0])

    def length(self, top: int, leaf: int) -> float:
        return float(sum(self.bone[j] for j in _path(self.parents, top, leaf)) + self.tip[leaf])


def _two_longest(tree: _Tree, chain: list[int]) -> int:
    """Index ``i`` in ``chain`` of the two consecutive bones that are longest together: the bone
    of ``chain[i]`` (to ``chain[i + 1]``) and of ``chain[i + 1]`` (to ``chain[i + 2]``)."""
    seg = [tree.bone[chain[k + 1]] for k in range(len(chain) - 1)]
    best = max(range(len(seg) - 1), key=lambda k: (seg[k] + seg[k + 1], -k))
    return best


def _limb(tree: _Tree, top: int, leaf: int, leg: bool) -> dict | None:
    """``{"clavicle"|"thigh"...: joint}`` along the chain from ``top`` (excluded) to ``leaf``:
    the two longest consecutive bones are the upper arm and forearm (thigh and shin); the joint
    before them the clavicle (arms), the one after the hand (foot), and after the foot the toe."""
    chain = _path(tree.parents, top, leaf)
    if len(chain) < 3:
        return None
    i = _two_longest(tree, chain)
    if i + 2 >= len(chain):
        return None
    if leg:
        return {"thigh": chain[i], "shin": chain[i + 1], "foot": chain[i + 2],
                "toe": chain[i + 3] if i + 3 < len(chain) else -1}
    return {"clavicle": chain[i - 1] if i >= 1 else -1, "upper_arm": chain[i], "forearm": chain[i + 1],
            "hand": chain[i + 2]}


def _pairing(tree: _Tree, leaves: list[int]):
    """Two pairs and a single among the five most prominent leaves: the pairs most alike
    (length and joint count from their common ancestor), legs the pair that meets nearer the
    root, the head the single (preferably below the arms' meeting joint). None when nothing fits."""
    parents = tree.parents
    depth = lambda j: len(_path(parents, -1, j))
    best = None
    for s in leaves:
        rest = [x for x in leaves if x != s]
        a = rest[0]
        for b in rest[1:]:
            c, d = [x for x in rest[1:] if x != b]
            pairs = []
            for u, v in ((a, b), (c, d)):
                m = _lca(parents, u, v)
                lu, lv = tree.length(m, u), tree.length(m, v)
                nu, nv = len(_path(parents, m, u)), len(_path(parents, m, v))
                pairs.append((m, (u, v), abs(lu - lv) / max(lu, lv, 1e-9) + abs(nu - nv) / max(nu, nv)))
            legs, arms = sorted(pairs, key=lambda q: depth(q[0]))
            if depth(legs[0]) == depth(arms[0]):
                continue
            # the head's branch leaves the spine at (or above) the arms' meeting joint
            score = legs[2] + arms[2] + (0.0 if _lca(parents, arms[0], s) == arms[0] else 1.0)
            if best is None or score < best[0]:
                best = (score, legs, arms, s)
    return None if best is None else best[1:]


def _left(tree: _Tree, found: dict):
    """The pose's left: up from the feet to the head, forward from the ankles to the toes (or
    the foot's first child), left = up x forward; None where the pose does not say."""
    p = tree.p
    up = p[found["head"]] - 0.5 * (p[found["foot"][0]] + p[found["foot"][1]])
    if np.linalg.norm(up) < 1e-6:
        return None
    up = up / np.linalg.norm(up)
    fwd = np.zeros(3)
    for s in range(2):
        f, toe = found["foot"][s], found["toe"][s]
        ahead = p[toe] if toe >= 0 else p[tree.heavy[f]] if tree.heavy[f] >= 0 else tree.end[f]
        if ahead is not None:
            fwd += ahead - p[f]
    fwd -= up * (fwd @ up)
    if np.linalg.norm(fwd) < 1e-6:  # no toes: knees bend forward
        for s in range(2):
            hip, knee, ankle = (p[found[k][s]] for k in ("thigh", "shin", "foot"))
            fwd += knee - 0.5 * (hip + ankle)
        fwd -= up * (fwd @ up)
    if np.linalg.norm(fwd) < 1e-6:
        return None
    return np.cross(up, fwd / np.linalg.norm(fwd))


def _swap(tree: _Tree, names, found: dict, left, limbs: tuple[str, ...]) -> bool:
    """Whether a pair of limbs as found is (right, left): by the pose where it separates them
    by more than a millimetre, else by the names' side hints."""
    if left is not None:
        a, b = (float((tree.p[found[limbs[0]][s]] - tree.p[found["pelvis"]]) @ left) for s in range(2))
        if abs(a - b) > 1e-3:
            return a < b
    hints = []
    for limb in limbs:
        if min(found[limb]) < 0:
            continue
        h = [_side_hint(names[found[limb][s]]) for s in range(2)]
        if sorted(h) == [0, 1]:
            hints.append(h[0] == 1)
    return bool(hints) and all(hints)


#: How much longer one leg (or arm) of a humanoid may be than the other, and how far from
#: opposite (cosine) the head and the feet may lie as seen from the pelvis, for a tree to pass as one.
LIMB_LENGTH_RATIO = 1.25
HEAD_FEET_COS = -0.5
#: and how far below the lowest point of the legs, as a fraction of head-to-feet height, any other
#: joint of the body may reach
LOWEST_SLACK = 0.1


def _check_humanoid(tree: _Tree, found: dict) -> None:
    """Raise :class:`RigError` unless the roles found look like a body: the legs (and the arms)
    equally long within :data:`LIMB_LENGTH_RATIO`, and the head and the feet on opposite sides of
    the pelvis in the pose (any frame, any up axis). A tree of random branches fails here."""
    for limb, (mid, end) in (("legs", ("shin", "foot")), ("arms", ("forearm", "hand"))):
        lengths = [tree.bone[found[mid][s]] + tree.bone[found[end][s]] for s in range(2)]
        if min(lengths) <= 0 or max(lengths) > LIMB_LENGTH_RATIO * min(lengths):
            raise RigError(f"cannot find a humanoid in the skeleton's tree: the two branches taken for the {limb} "
                           f"measure {lengths[0]:.3g} and {lengths[1]:.3g} m (a body's differ by under "
                           f"{(LIMB_LENGTH_RATIO - 1) * 100:.0f} %)")
    p = tree.p
    up = p[found["head"]] - p[found["pelvis"]]
    feet = 0.5 * (p[found["foot"][0]] + p[found["foot"][1]])
    down = feet - p[found["pelvis"]]
    cos = float(up @ down) / max(float(np.linalg.norm(up) * np.linalg.norm(down)), 1e-12)
    if cos > HEAD_FEET_COS:
        raise RigError("cannot find a humanoid in the skeleton's tree: the branches taken for the head and the feet "
                       f"are not on opposite sides of the pelvis in the pose read (cosine {cos:.2f}; a standing or "
                       f"walking body's is near -1)")
    # the feet end lowest: nothing of the body (the pelvis and below it) hangs far below them
    height = float(np.linalg.norm(p[found["head"]] - feet))
    axis = (p[found["head"]] - feet) / max(height, 1e-12)
    under = lambda top: [j for j in range(len(tree.parents)) if _is_ancestor(tree.parents, top, j)]  # top included
    below = under(found["pelvis"])
    legs = {j for s in range(2) for j in under(found["thigh"][s])}
    lowest_leg = min(float(p[j] @ axis) for j in legs)
    lowest = min(float(p[j] @ axis) for j in below)
    if lowest < lowest_leg - LOWEST_SLACK * height:
        raise RigError("cannot find a humanoid in the skeleton's tree: a branch reaches "
                       f"{(lowest_leg - lowest) / height * 100:.0f} % of the body's height below the feet in the pose "
                       "read (a body's feet are its lowest point)")


def rig_from_structure(names, parents, positions, end_site_parents=(), end_positions=None) -> Rig:
    """Roles from the tree and a pose of it (``positions (J, 3)`` of the joints, ``end_positions``
    of the End Sites, in any right-handed frame): the five most prominent branches are the legs,
    the arms and the head; the legs are the pair that meets nearer the root, the pelvis is where
    they meet the head's branch, the spine runs from it to where the arms meet, the neck and head
    are the head branch's first and (first branching, else last) joints; along each limb the two
    longest consecutive bones are the upper arm and forearm (thigh and shin). Left and right come
    from the pose (names break a tie). Helper joints (a root below the pelvis, twist bones, fingers,
    facial joints) are left without a role. Raises :class:`RigError` for a tree with no humanoid
    shape.

    Arguments:
        names: the joint names (hints for left and right only).
        parents: every joint's parent (``-1`` for the root), parents first.
        positions: the joints' positions ``(J, 3)`` in a pose where the character stands.
        end_site_parents: the joint of every End Site.
        end_positions: the End Sites' positions ``(E, 3)`` in the same pose.

    Returns:
        The :class:`Rig` (``family="structure"``).
    """
    parents = tuple(int(x) for x in parents)
    p = np.asarray(positions, np.float64).reshape(len(parents), 3)
    e = np.zeros((0, 3)) if end_positions is None else np.asarray(end_positions, np.float64).reshape(-1, 3)
    tree = _Tree(parents, p, tuple(end_site_parents), e)
    ranked = sorted(tree.leaves, key=lambda j: -tree.branch_length(j))
    if len(ranked) < 5:
        raise RigError(f"cannot find a humanoid in the skeleton's tree: it has {len(ranked)} branch ends, a "
                       f"humanoid has at least 5 (two legs, two arms, the head)")
    pairing = _pairing(tree, ranked[:5])
    if pairing is None:
        raise RigError("cannot find a humanoid in the skeleton's tree: its five longest branches do not pair "
                       "into legs and arms with a head")
    (leg_top, legs, _), (arm_top, arms, _), head_leaf = pairing
    pelvis = _lca(parents, leg_top, head_leaf)
    chest = _lca(parents, arm_top, head_leaf)
    spine = _path(parents, pelvis, chest)
    head_chain = _path(parents, chest, head_leaf)
    if not spine or not head_chain:
        raise RigError("cannot find a humanoid in the skeleton's tree: no spine between the legs and the arms")
    neck = head_chain[0]
    head = head_chain[-1]
    for k, j in enumerate(head_chain[1:], 1):  # the head: where the head's branch first forks (the face)
        if len(tree.children[j]) > 1:
            while k > 1 and tree.bone[head_chain[k]] < 1e-3:  # a helper at the head's own place
                k -= 1
            head = head_chain[k]
            break
    found: dict = {"pelvis": pelvis, "spine": tuple(spine), "neck": neck, "head": head}
    limbs = [_limb(tree, leg_top, x, True) for x in legs] + [_limb(tree, arm_top, x, False) for x in arms]
    if any(m is None for m in limbs):
        raise RigError("cannot find a humanoid in the skeleton's tree: a limb has fewer than three joints")
    for k in ("thigh", "shin", "foot", "toe"):
        found[k] = (limbs[0][k], limbs[1][k])
    for k in ("clavicle", "upper_arm", "forearm", "hand"):
        found[k] = (limbs[2][k], limbs[3][k])
    _check_humanoid(tree, found)
    left = _left(tree, found)
    for group in (("thigh", "shin", "foot", "toe"), ("upper_arm", "forearm", "hand", "clavicle")):
        if _swap(tree, names, found, left, group):
            for k in group:
                found[k] = found[k][::-1]
    return _make(found, "structure")
