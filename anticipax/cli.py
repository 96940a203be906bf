"""Command line: ``anticipax demo`` and ``anticipax info``.

Every failure a user can cause (unreadable file, bad option) prints one line to stderr and exits
with status 2; nothing prints a traceback unless ``ANTICIPAX_DEBUG=1``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time


def _enable_compilation_cache() -> None:
    """Persist compiled programs across runs (``$ANTICIPAX_CACHE`` or ``~/.cache/anticipax/jax``)."""
    import jax

    path = os.environ.get("ANTICIPAX_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "anticipax", "jax")
    try:
        os.makedirs(path, exist_ok=True)
        jax.config.update("jax_compilation_cache_dir", path)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
    except OSError:
        pass  # a read-only home: run without the cache


def _load(motion: str | None, clip: str, rig_json: str | None, mass: float):
    import json

    import anticipax as ax

    if motion is None:
        return ax.load_default(clip)
    if not os.path.exists(motion):
        raise FileNotFoundError(f"{motion}: no such file")
    rig = None
    if rig_json:
        try:
            with open(rig_json) as f:
                rig = json.load(f)
        except (OSError, json.JSONDecodeError) as e:
            raise ValueError(f"{rig_json}: cannot read the rig mapping: {e}") from None
    return ax.load_bvh(motion, rig=rig, body_mass_kg=mass)


def _summary(character, motion) -> str:
    import numpy as np

    import anticipax as ax

    c = np.asarray(ax.com(character, motion))
    sp = ax.support_polygon(character, motion)
    margin = -np.asarray(ax.signed_distance_to_support(ax.com_ground(character, motion), sp))
    lines = [
        character.summary(),
        f"clip: {motion.num_frames} frames at {motion.fps:.2f} fps ({motion.duration_s:.2f} s)",
        f"  COM height {c[:, 1].min():.3f} to {c[:, 1].max():.3f} m; static balance margin (COM inside the "
        f"support polygon of both feet) {margin.min() * 100:.1f} to {margin.max() * 100:.1f} cm",
    ]
    return "\n".join(lines)


def cmd_demo(args) -> int:
    import anticipax as ax

    t0 = time.perf_counter()
    character, motion = _load(args.motion, args.clip, None, 70.0)
    t_load = time.perf_counter() - t0
    print(_summary(character, motion))
    os.makedirs(args.out, exist_ok=True)
    out = os.path.join(args.out, f"{character.name}_{args.clip if args.motion is None else 'clip'}.bvh")
    ax.save_bvh(out, character, motion)
    print(f"wrote {out}  (load {t_load:.2f} s, total {time.perf_counter() - t0:.2f} s)")
    return 0


def cmd_info(args) -> int:
    character, motion = _load(args.motion, "walk", args.rig, args.mass)
    print(_summary(character, motion))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="anticipax", description="Motion-captured characters that anticipate impacts.")
    sub = p.add_subparsers(dest="command", required=True)
    d = sub.add_parser("demo", help="run the main job on the embedded default character and clip")
    d.add_argument("--motion", help="a BVH file instead of the embedded humanoid3d clip")
    d.add_argument("--clip", default="walk", help="which humanoid3d clip (default: walk)")
    d.add_argument("--out", default="anticipax-demo", help="output folder (default: anticipax-demo)")
    d.set_defaults(func=cmd_demo)
    i = sub.add_parser("info", help="summarise a BVH file: rig roles, masses, COM and balance")
    i.add_argument("motion", help="a BVH file")
    i.add_argument("--rig", help="JSON file mapping roles to joint names, for rigs not recognised")
    i.add_argument("--mass", type=float, default=70.0, help="body mass in kg for de Leva segments (default 70)")
    i.set_defaults(func=cmd_info)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    _enable_compilation_cache()
    try:
        return args.func(args)
    except (OSError, ValueError, KeyError) as e:
        if os.environ.get("ANTICIPAX_DEBUG") == "1":
            raise
        msg = str(e) if not isinstance(e, KeyError) else str(e.args[0])
        print(f"anticipax {args.command}: error: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
