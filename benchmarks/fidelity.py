"""Fidelity over a clip library: a seeded threat sweep (the whole sphere, head and torso targets,
radius 4-35 cm, 4-18 m/s, 0.3-0.7 s of flight) on every clip, each response judged from its motion
by :mod:`anticipax._src.fidelity` (spikes, limits, skate, feet flat in the hold, the head off the
threat's line, the hand on the intercept, convergence).

    python benchmarks/fidelity.py [--n 64] [--clips walk,run,...] [--x64]

Clips: the embedded humanoid3d clips that keep the feet on the ground (walk, run, punch, kick,
dance_a, dance_b, spin), the CMU trials (101-joint iClone rig) and the Bandai Namco takes (22-joint
rig, roles from the structure) in ``../shared/data``. Per clip it prints: responses that engage;
spikes (% of responses with one; % with one in the legs during the return; the joints); the
response's peak joint speed over the clip's (median, max); the largest limit excess; skate (max,
cm, beyond the clip's own); both feet flat through the hold (% of responses); the pelvis's
largest drop below the clip's (cm); the smallest COM margin; the head off the threat's line by
more than 1 cm (% of hits aimed at the head); the block error (median, cm); continuity: each
threat moved 1 mm in a random direction, the largest move of a joint in any frame (% of the pairs
over 2 cm, the any-rig issue's bound, and the worst, cm); convergence; compile seconds and
milliseconds per response (a batch under ``vmap``).
"""

from __future__ import annotations

import argparse
import glob
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(__file__))

from common import header  # noqa: E402

DEFAULT_CLIPS = ("walk", "run", "punch", "kick", "dance_a", "spin")
SHARED = os.environ.get("ANTICIPAX_SHARED_DATA", os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data"))


def library(names):
    import anticipax as ax

    out = []
    for n in names:
        character, clip = ax.load_default(n)
        out.append((f"humanoid3d {n}", character, ax.cycle(clip, 3.5)))
    for path in sorted(glob.glob(os.path.join(SHARED, "cmu-iclone", "*.bvh"))) + \
            sorted(glob.glob(os.path.join(SHARED, "bandai", "*.bvh"))):
        character, clip = ax.load_bvh(path)
        out.append((os.path.basename(path)[:28], character, clip))
    return out


def sweep(character, clip, n, seed):
    """``n`` threats: azimuth uniform, elevation -20 to 50 degrees, head or torso targets,
    radius 4-35 cm, 4-18 m/s, 0.3-0.7 s of flight, appearing where the window fits in the clip."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    import anticipax as ax

    rng = np.random.default_rng(seed)
    latest = max(0.35, clip.duration_s - 1.9)
    threats, aimed_head = [], []
    for _ in range(n):
        target = str(rng.choice(["head", "chest", "belly"]))
        threats.append(ax.aimed_threat(character, clip, direction=float(rng.uniform(-180, 180)), target=target,
                                       speed_mps=float(rng.uniform(4, 18)), radius_m=float(rng.uniform(0.04, 0.35)),
                                       mass_kg=float(rng.uniform(0.1, 3.0)),
                                       appear_time_s=float(rng.uniform(0.3, latest)),
                                       flight_s=float(rng.uniform(0.3, 0.7)),
                                       elevation_deg=float(rng.uniform(-20, 50))))
        aimed_head.append(target == "head")
    return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *threats), np.asarray(aimed_head)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=64, help="threats per clip (default 64)")
    ap.add_argument("--clips", default=",".join(DEFAULT_CLIPS), help="embedded humanoid3d clips")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--x64", action="store_true")
    args = ap.parse_args()
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    if args.x64:
        jax.config.update("jax_enable_x64", True)
    import numpy as np

    import anticipax as ax
    from anticipax._src.fidelity import fidelity
    from anticipax._src.respond import pad_clip

    print(header(f"fidelity: {args.n} threats per clip, seed {args.seed}"))
    cols = ("clip", "joints", "engaged", "spikes %", "return leg spikes %", "spike joints", "peak x clip (med/max)",
            "limit excess rad", "skate cm", "flat in hold %", "pelvis drop cm", "min margin cm", "head off line %",
            "block err cm", "1 mm: over 2 cm % / worst cm", "converged", "compile s", "ms/resp")
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    # the character and the clip are arguments: another clip of a rig runs the same program
    run = eqx.filter_jit(jax.vmap(ax.respond, in_axes=(None, None, 0)))
    fk = jax.jit(ax.fk)
    for name, character, clip in library([c for c in args.clips.split(",") if c]):
        threats, aimed_head = sweep(character, clip, args.n, args.seed)
        # padded to its length bucket (its last frame held, after the latest response): the clips
        # of a rig share one program
        clip = pad_clip(clip)
        t0 = time.perf_counter()
        compiled = run.lower(character, clip, threats).compile()
        c_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(character, clip, threats))
        ms = 1e3 * (time.perf_counter() - t0) / args.n
        # continuity: the same threats moved 1 mm (the same program)
        d = np.random.default_rng(args.seed + 1).normal(size=np.shape(threats.position_m))
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        moved = eqx.tree_at(lambda t: t.position_m, threats, threats.position_m + 1e-3 * jnp.asarray(d))
        again = compiled(character, clip, moved)
        moves = np.linalg.norm(np.asarray(fk(character, out.motion)) - np.asarray(fk(character, again.motion)),
                               axis=-1).max(axis=(1, 2))
        rows = []
        for i in range(args.n):
            r = jax.tree_util.tree_map(lambda x: x[i], out)
            if not bool(r.timeline.active):
                continue
            rows.append((fidelity(character, clip, r), aimed_head[i], float(r.metrics.min_margin_m)))
        if not rows:
            print(f"| {name} | {character.num_joints} | 0 | " + " | ".join(["-"] * (len(cols) - 3)) + " |")
            continue
        f = [x[0] for x in rows]
        ratio = [x["peak_speed_ratio"] for x in f]
        joints = sorted({j for x in f for j in x["spike_joints"]})
        head = [x["head_off_line_m"] > 0.01 for x, h, _ in rows if h]
        blocks = [x["block_error_m"] for x in f if x["block_error_m"] > 0]
        cells = [name, str(character.num_joints), f"{len(f)}/{args.n}",
                 f"{100 * np.mean([x['spikes'] > 0 for x in f]):.0f}",
                 f"{100 * np.mean([x['spikes_by_phase']['return_legs'] > 0 for x in f]):.0f}",
                 ", ".join(joints[:3]) + (" ..." if len(joints) > 3 else "") or "-",
                 f"{statistics.median(ratio):.2f} / {max(ratio):.2f}",
                 f"{max(x['limit_excess_rad'] for x in f):.3f}", f"{max(x['skate_cm'] for x in f):.2f}",
                 f"{100 * np.mean([x['flat'] for x in f]):.0f}", f"{100 * max(x['pelvis_drop_m'] for x in f):.1f}",
                 f"{100 * min(m for _, _, m in rows):.1f}",
                 f"{100 * np.mean(head):.0f}" if head else "-",
                 f"{100 * statistics.median(blocks):.1f}" if blocks else "-",
                 f"{100 * np.mean(moves > 0.02):.0f} / {100 * moves.max():.1f}",
                 f"{min(x['converged'] for x in f):.2f}", f"{c_s:.1f}", f"{ms:.1f}"]
        print("| " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
