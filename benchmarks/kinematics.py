"""FK + COM throughput: anticipax (jitted JAX, level by level) against a vectorised numpy FK.

    python benchmarks/kinematics.py [--cmu PATH] [--x64]

Prints poses per second at batch 1, 1024 and 16384 with compile time apart, for humanoid3d and the
101-joint CMU/iClone rig, and the ratio to numpy measured in the same process.
Targets (2-core CPU, float32): >= 2M poses/s for humanoid3d at 16384, >= 5x numpy at 1024,
compile < 5 s for the 101-joint rig.
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(__file__))


def numpy_fk_com(parents, offsets, masses, com_local, root, rot):
    """Baseline: joint-by-joint FK vectorised over the batch (the usual numpy implementation)."""
    import numpy as np

    def qmul(a, b):
        aw, ax_, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
        bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
        return np.stack([aw * bw - ax_ * bx - ay * by - az * bz, aw * bx + ax_ * bw + ay * bz - az * by,
                         aw * by - ax_ * bz + ay * bw + az * bx, aw * bz + ax_ * by - ay * bx + az * bw], -1)

    def qrot(q, v):
        u, w = q[..., 1:], q[..., :1]
        t = 2.0 * np.cross(u, v)
        return v + w * t + np.cross(u, t)

    B, J = rot.shape[:2]
    qw = np.empty_like(rot)
    pw = np.empty((B, J, 3), rot.dtype)
    for j, p in enumerate(parents):
        if p < 0:
            qw[:, j], pw[:, j] = rot[:, j], root
        else:
            qw[:, j] = qmul(qw[:, p], rot[:, j])
            pw[:, j] = pw[:, p] + qrot(qw[:, p], np.broadcast_to(offsets[j], (B, 3)))
    c = pw + qrot(qw, np.broadcast_to(com_local, (B, J, 3)))
    return pw, (c * masses[None, :, None]).sum(1) / masses.sum()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--cmu", default=os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data", "cmu-iclone", "002_01.bvh"))
    ap.add_argument("--x64", action="store_true", help="run in float64 (default float32)")
    ap.add_argument("--batches", default="1,1024,16384")
    args = ap.parse_args()
    import jax

    if args.x64:
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    import anticipax as ax
    from common import header, table, time_compiled, time_python

    dtype = np.float64 if args.x64 else np.float32
    print(header("anticipax kinematics: FK + COM poses per second"))
    rigs = [("humanoid3d", *ax.load_default())]
    if os.path.exists(args.cmu):
        rigs.append(("CMU 002_01 (iClone)", *ax.load_bvh(args.cmu)))
    else:
        print(f"(no CMU file at {args.cmu}; pass --cmu)")
    rows = []
    for name, character, motion in rigs:

        @jax.jit
        def fk_com(root, rot):
            pose = ax.Pose(root, rot)
            return ax.fk(character, pose), ax.com(character, pose)

        skel = character.skeleton
        par = skel.parents
        off = np.asarray(skel.offsets_m, dtype)
        mass = np.asarray(character.body.masses_kg, dtype)
        cl = np.asarray(character.body.com_local_m, dtype)
        for B in [int(b) for b in args.batches.split(",")]:
            idx = np.arange(B) % motion.num_frames
            root = np.asarray(motion.root_positions, dtype)[idx]
            rot = np.asarray(motion.rotations, dtype)[idx]
            t_c, t_run = time_compiled(fk_com, jnp.asarray(root), jnp.asarray(rot))
            t_np = time_python(numpy_fk_com, par, off, mass, cl, root, rot)
            # same answer as the baseline
            p_jax, c_jax = fk_com(jnp.asarray(root), jnp.asarray(rot))
            p_np, c_np = numpy_fk_com(par, off, mass, cl, root, rot)
            err = float(np.abs(np.asarray(p_jax) - p_np).max())
            rows.append({
                "rig": f"{name} ({skel.num_joints} j)", "batch": B, "compile s": f"{t_c:.2f}",
                "run ms": f"{t_run * 1e3:.3f}", "poses/s": f"{B / t_run:,.0f}",
                "numpy poses/s": f"{B / t_np:,.0f}", "x numpy": f"{t_np / t_run:.1f}", "max |dp| m": f"{err:.1e}",
            })
    print(table(rows, ["rig", "batch", "compile s", "run ms", "poses/s", "numpy poses/s", "x numpy", "max |dp| m"]))


if __name__ == "__main__":
    main()
