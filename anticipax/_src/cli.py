"""Command line: ``anticipax demo``, ``respond``, ``generate``, ``tune``, ``view``, ``plot`` and ``info``.

Every failure a user can cause (unreadable file, bad option) prints one line to stderr and exits
with status 2; nothing prints a traceback unless ``ANTICIPAX_DEBUG=1``.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
import time

import numpy as np

from .data import load_default
from .dataset import generate, load_dataset
from .dataset.layout import read_header
from .io.generate_config import DEFAULT_CONFIG_DOC, read_generate_config
from .dynamics.physics import SimParams
from .dynamics.library import MotionLibrary
from .dynamics.transition import simulate
from .io.archive import write_bytes, write_text
from .io.bvh import load_bvh, save_bvh
from .io.clips import load_library
from .io.params import load_params
from .kinematics import com, com_ground, fk, signed_distance_to_support, support_polygon
from .metrics import summary
from .motion import cycle
from .respond import load_response, respond
from .rig import REQUIRED_ROLES
from .threat import threat_from_spec
from .timeline import response_window_s
from .io.tune_config import read_tune_config
from .tune import tune as tune_params
from .viz.files import dataset_scenes, is_dataset, response_files, scenes_from_files
from .viz.html import write_viewer
from .viz.plots import metrics_plot, plot_response, response_picture_paths, rig_plot, tuning_plot
from .viz.still import find_chromium, render_still, still_size
from . import programs, xla


def _enable_compilation_cache() -> None:
    """Persist compiled programs across runs (``$ANTICIPAX_CACHE`` or ``~/.cache/anticipax/jax``;
    ``ANTICIPAX_CACHE=off`` runs without), and the traced ones beside them (:mod:`.programs`)."""
    import jax

    path = os.environ.get("ANTICIPAX_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "anticipax", "jax")
    if path == "off":
        return
    try:
        os.makedirs(path, exist_ok=True)
        jax.config.update("jax_compilation_cache_dir", path)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
        programs.keep_traced_programs(os.path.join(path, "anticipax-programs"))  # no tracing on a warm start
    except OSError:
        pass  # a read-only home: run without the cache


def _load(motion: str | None, clip: str, rig_json: str | None, mass: float):
    if motion is None:
        return load_default(clip)
    if not os.path.exists(motion):
        raise FileNotFoundError(f"{motion}: no such file")
    return load_bvh(motion, rig=rig_json, body_mass_kg=mass)


def _summary(character, motion) -> str:
    import numpy as np


    c = np.asarray(com(character, motion))
    lines = [
        character.summary(),
        f"clip: {motion.num_frames} frames at {motion.fps:.2f} fps ({motion.duration_s:.2f} s)",
        f"  COM height {c[:, 1].min():.3f} to {c[:, 1].max():.3f} m",
    ]
    if character.rig.resolved:  # the support polygon needs the feet
        sp = support_polygon(character, motion)
        margin = -np.asarray(signed_distance_to_support(com_ground(character, motion), sp))
        lines[-1] += (f"; static balance margin (COM inside the support polygon of both feet) "
                      f"{margin.min() * 100:.1f} to {margin.max() * 100:.1f} cm")
    return "\n".join(lines)


#: The demo's threats: a ball at the head from the front-left, a large slow object at the chest, a
#: small fast one from the side.
DEMO_THREATS = (
    ("ball at the head, front-left", dict(direction="front-left", target="head", speed=8.0, size=0.11, mass=0.45,
                                          flight=0.5)),
    ("large slow object at the chest", dict(direction="front", target="chest", speed=3.0, size=0.35, mass=4.0,
                                            flight=0.7)),
    ("fast one from the right", dict(direction="right", target="chest", speed=20.0, size=0.04, mass=0.15,
                                     flight=0.4)),
)


def _shorthand_from_args(args) -> dict:
    spec = {}
    for key in ("direction", "target", "speed", "size", "mass", "appear_time", "flight", "elevation"):
        v = getattr(args, key, None)
        if v is not None:
            spec[key] = v
    if args.thrown:
        spec["thrown"] = True
    for key in ("direction", "target"):  # a name, or a number (azimuth in degrees, height in metres)
        if key in spec:
            try:
                spec[key] = float(spec[key])
            except ValueError:
                pass
    return spec


def _clip_for(args, character, motion, appear_s, params=None):
    """The embedded walk is one 1.3 s cycle: repeat it to cover the response."""

    if args.motion is not None:
        return motion
    need = appear_s + response_window_s(params) + 0.5
    return cycle(motion, need) if motion.duration_s < need else motion


def _responder(character, motion, startle: bool, params=None):
    return lambda th: respond(character, motion, th, params, startle=startle)


class _CacheWatch:
    """Counts the persistent compilation cache's hits and misses (``jax.monitoring`` events), so
    the command line can say whether a first call compiled or read its program from the cache,
    and whether it ran a kept program (no tracing; :mod:`.programs`)."""

    def __init__(self):
        import jax

        self.hits = self.misses = 0
        jax.monitoring.register_event_listener(self._event)

    def _event(self, event, **kw):
        if event == "/jax/compilation_cache/cache_hits":
            self.hits += 1
        elif event == "/jax/compilation_cache/cache_misses":
            self.misses += 1

    def since(self, mark) -> str:
        hits, misses = self.hits - mark[0], self.misses - mark[1]
        kept = "kept program, " if programs.counts["loaded"] > mark[2] else ""
        if hits and not misses:
            return kept + "from the compilation cache"
        compiled = "quick compile" if xla.is_quick() else "compile"
        return kept + (compiled if misses or not hits else compiled + ", partly cached")

    def mark(self):
        return (self.hits, self.misses, programs.counts["loaded"])


_WATCH = None


def _cache_watch() -> _CacheWatch:
    global _WATCH
    if _WATCH is None:
        _WATCH = _CacheWatch()
    return _WATCH


def _write(out_dir, stem, character, clip, response) -> list[str]:
    os.makedirs(out_dir, exist_ok=True)
    bvh = os.path.join(out_dir, f"{stem}.bvh")
    npz = os.path.join(out_dir, f"{stem}.npz")
    js = os.path.join(out_dir, f"{stem}_metrics.json")
    save_bvh(bvh, character, response.motion)
    response.save(npz, character, clip)
    tl = response.timeline
    doc = {"metrics": summary(response.metrics),
           "timeline_s": {k: float(getattr(tl, k)) for k in ("appear_s", "settle_s", "startle_s", "sustain_s",
                                                              "contact_s", "release_s", "end_s")},
           "startle": bool(tl.startle_on), "hit": bool(tl.active), "late": bool(tl.late),
           "compressed": bool(tl.compressed), "root_shift_m": [float(x) for x in response.root_shift_m],
           "resume_delay_s": float(response.resume_delay_s)}
    write_text(js, json.dumps(doc, indent=2))
    return [bvh, npz, js]


def _row(name, r, seconds) -> dict:
    import numpy as np

    m = r.metrics
    hit = bool(r.timeline.active)
    block = np.asarray(m.block_error_m)[np.asarray(m.block_weight) >= 0.5]
    return {"threat": name, "hits": "yes" if hit else "no",
            "startle": "yes" if bool(r.timeline.startle_on) and hit else "no",
            "contact s": f"{float(r.timeline.contact_s):.2f}" if hit else "-",
            "min margin cm": f"{float(m.min_margin_m) * 100:.1f}", "skate cm": f"{float(m.foot_skate_cm):.2f}",
            "block err cm": f"{block.min() * 100:.1f}" if block.size and hit else "-",
            "face away deg": f"{float(m.face_away_deg):.0f}" if hit else "-",
            "peak w rad/s": f"{float(m.peak_angular_velocity_rps):.1f}",
            "converged": f"{float(m.converged_fraction):.0%}", "time": seconds}


def _table(rows) -> str:
    cols = list(rows[0])
    width = {c: max(len(c), *(len(str(r[c])) for r in rows)) for c in cols}
    line = lambda r: "  ".join(str(r[c]).ljust(width[c]) for c in cols)
    return "\n".join([line({c: c for c in cols}), line({c: "-" * width[c] for c in cols}), *map(line, rows)])


def _run_responses(character, motion, threats, startle, out_dir, stems, simulate: bool = False,
                   params=None, library=None) -> list[dict]:
    import jax

    fn = _responder(character, motion, startle, params)
    sim = (lambda r: _simulate(character, motion, r, library)) if simulate else None
    watch = _cache_watch()
    rows = []
    for (name, th), stem in zip(threats, stems):
        mark = watch.mark()
        t0 = time.perf_counter()
        r = jax.block_until_ready(fn(th))
        dt = time.perf_counter() - t0
        how = watch.since(mark)
        files = _write(out_dir, stem, character, motion, r)
        if sim is not None:
            t1 = time.perf_counter()
            s = jax.block_until_ready(sim(r))
            print(f"simulated the impact of {name} in {time.perf_counter() - t1:.1f} s", flush=True)
            files += _write_simulated(out_dir, stem, character, s, library.names if library else ("clip",))
        rows.append((_row(name, r, f"{dt * 1e3:.0f} ms" if rows else f"{dt:.1f} s ({how})"), files))
    return rows


def _simulate(character, motion, response, library=None):
    # one response at a time: the dense solve compiles faster and runs faster unbatched
    return simulate(character, motion, response, SimParams(solver="cholesky"), library=library)


def _library(items: str, character, clip, motion_file, rig_json, mass) -> MotionLibrary:
    """``--library``: the clip played first ("clip"), then each comma-separated item, an embedded
    humanoid3d clip's name (with the embedded character) or a BVH file of the clip's skeleton."""
    return load_library([s.strip() for s in items.split(",")], character, clip, "--library",
                        embedded=motion_file is None, rig=rig_json, body_mass_kg=mass,
                        own="with --motion")


def _write_simulated(out_dir, stem, character, s, names=("clip",)) -> list[str]:
    """``STEM_simulated.bvh`` (the whole motion with the impact simulated) and ``STEM_impact.json``."""
    import numpy as np

    bvh = os.path.join(out_dir, f"{stem}_simulated.bvh")
    js = os.path.join(out_dir, f"{stem}_impact.json")
    save_bvh(bvh, character, s.motion)
    hit = bool(np.isfinite(float(s.hit_time_s)))
    ft = s.motion.frame_time_s
    doc = {"hit": hit, "hit_time_s": float(s.hit_time_s) if hit else None,
           "impulse_ns": [float(x) for x in s.impulse_ns], "ball_end_mps": [float(x) for x in s.ball_end_mps],
           "start_s": int(s.start_frame) * ft, "search_s": int(s.search_frame) * ft,
           "reentry_s": int(s.reentry_frame) * ft, "tracked_clip": names[int(s.tracked_clip)],
           "tracked_frame": int(s.tracked_frame), "library_clip": names[int(s.library_clip)],
           "clip_frame": int(s.clip_frame), "match_error": float(s.match_error),
           "penetration_m": float(s.penetration_m), "foot_skate_cm": float(s.foot_skate_cm), "steps": int(s.steps),
           "fell": bool(s.fell)}
    write_text(js, json.dumps(doc, indent=2))
    return [bvh, js]


def _output_dir(path: str, flag: str) -> str:
    """An output folder checked before any work (nothing is created yet): a folder that is
    writable, or a path whose nearest existing folder is writable and no file stands in its way."""
    if os.path.exists(path):
        if not os.path.isdir(path):
            raise ValueError(f"{flag} {path}: exists and is not a folder; give a folder for the outputs")
        if not os.access(path, os.W_OK | os.X_OK):
            raise ValueError(f"{flag} {path}: the folder is not writable")
        return path
    parent = os.path.dirname(os.path.abspath(path))
    while not os.path.exists(parent):
        parent = os.path.dirname(parent)
    if not os.path.isdir(parent):
        raise ValueError(f"{flag} {path}: cannot create the folder ({parent} is a file)")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ValueError(f"{flag} {path}: cannot create the folder ({parent} is not writable)")
    return path


def _not_replacing(paths, force: bool) -> None:
    """Before any work: refuse to replace an output that exists already (a file, or a link, which
    is never written through) unless ``--force``."""
    there = [p for p in paths if os.path.lexists(p)]
    if there and not force:
        more = f" (and {len(there) - 1} more of this command's outputs)" if len(there) > 1 else ""
        raise ValueError(f"{there[0]}: exists already{more}; give --force to replace it, or another output")


def _response_outputs(out_dir, stems, simulate=False, pictures=False) -> list[str]:
    """The files :func:`_run_responses` (and with ``pictures`` :func:`_pictures`) write for ``stems``."""
    ends = [".bvh", ".npz", "_metrics.json"] + (["_simulated.bvh", "_impact.json"] if simulate else [])
    files = [os.path.join(out_dir, stem + e) for stem in stems for e in ends]
    if pictures:
        files += [f for stem in stems for f in response_picture_paths(out_dir, stem).values()]
        files.append(os.path.join(out_dir, "view.html"))
    return files


def _output_file(path: str, flag: str) -> str:
    """An output file checked before any work: not a folder, in a folder that exists and is
    writable (the file itself is written atomically, replacing any old one)."""
    if os.path.isdir(path):
        raise ValueError(f"{flag} {path}: is a folder; give a file name")
    parent = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(parent):
        raise ValueError(f"{flag} {path}: no folder {parent}")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ValueError(f"{flag} {path}: the folder {parent} is not writable")
    return path


def cmd_demo(args) -> int:
    _output_dir(args.out, "--out")
    stems = [f"response_{k}" for k in range(len(DEMO_THREATS))]
    _not_replacing(_response_outputs(args.out, stems, pictures=True), args.force)
    t0 = time.perf_counter()
    character, motion = _load(args.motion, args.clip, None, 70.0)
    print(_summary(character, motion))
    clip = _clip_for(args, character, motion, 0.3)
    threats = [(name, threat_from_spec(spec, f"demo threat {name!r}", character, clip))
               for name, spec in DEMO_THREATS]
    print(f"responding to {len(threats)} threats on {clip.num_frames} frames ({clip.duration_s:.2f} s) ...", flush=True)
    done = _run_responses(character, clip, threats, True, args.out, stems)
    print(_table([r for r, _ in done]))
    for (row, files) in done:
        print(f"  {row['threat']}: " + ", ".join(files))
    print(_pictures([files[1] for _, files in done], args.out, [row["threat"] for row, _ in done]))
    print(f"total {time.perf_counter() - t0:.1f} s")
    return 0


def _pictures(archives, out_dir, labels=None) -> str:
    """The plots of each response and one page showing them side by side."""
    import dataclasses


    scenes = scenes_from_files(archives)
    stems = [os.path.splitext(os.path.basename(p))[0] for p in archives]
    if labels:
        scenes = [dataclasses.replace(s, label=f"{stem}: {label}") for s, stem, label in zip(scenes, stems, labels)]
    files = [f for scene, stem in zip(scenes, stems) for f in plot_response(scene, out_dir, stem)]
    page = write_viewer(os.path.join(out_dir, "view.html"), scenes, title="anticipax demo")
    return "  pictures: " + ", ".join(files) + f"\n  viewer (open in a browser): {page}"


def _sample_spec(spec: str, n: int) -> list[int]:
    """``--sample``: indices, ranges ``a:b`` (``b`` excluded, either end open) and lists of them
    (``3,8,20:24``), of a dataset of ``n`` samples."""
    out = []
    for part in spec.split(","):
        part = part.strip()
        try:
            if ":" in part:
                lo, hi = part.split(":", 1)
                lo, hi = int(lo) if lo.strip() else 0, int(hi) if hi.strip() else n
                if not 0 <= lo < hi <= n:
                    raise ValueError
                out += range(lo, hi)
            else:
                i = int(part)
                if not 0 <= i < n:
                    raise ValueError
                out.append(i)
        except ValueError:
            raise ValueError(f"--sample {spec!r}: {part!r} is not a sample index or range a:b of this dataset's "
                             f"0..{n - 1}") from None
    return list(dict.fromkeys(out))


def _where_spec(items) -> dict | None:
    """``--where COLUMN=VALUE`` or ``COLUMN=LO:HI`` (either end open), as :func:`load_dataset`
    takes them; values are numbers, ``true`` or ``false``."""
    def value(text, item):
        t = text.strip().lower()
        if t in ("true", "false"):
            return t == "true"
        for number in (int, float):
            try:
                return number(t)
            except ValueError:
                pass
        raise ValueError(f"--where {item!r}: {text!r} is not a number, true or false")

    if not items:
        return None
    where = {}
    for item in items:
        name, eq, cond = item.partition("=")
        if not eq or not name.strip():
            raise ValueError(f"--where {item!r}: expected COLUMN=VALUE or COLUMN=LO:HI (metrics/min_margin_m=0:)")
        if ":" in cond:
            lo, hi = cond.split(":", 1)
            where[name.strip()] = (value(lo, item) if lo.strip() else None, value(hi, item) if hi.strip() else None)
        else:
            where[name.strip()] = value(cond, item)
    return where


def _view_scenes(args) -> list:
    """The scenes ``anticipax view`` shows: of response archives, or of samples of one dataset
    folder."""
    datasets = [p for p in args.responses if is_dataset(p)]
    if not datasets:
        if args.sample is not None or args.where:
            raise ValueError("--sample and --where choose samples of a dataset folder; "
                             f"{', '.join(args.responses)} holds response archives")
        files = response_files(args.responses)
        what = "responses"
    elif len(args.responses) > 1:
        raise ValueError(f"{datasets[0]}: a dataset is shown on its own (one folder, then --sample and --where)")
    else:
        ds = load_dataset(datasets[0], _where_spec(args.where))
        files = ds.indices.tolist()
        if args.sample is not None:
            wanted = set(_sample_spec(args.sample, ds.header["n"]))
            files = [i for i in files if i in wanted]
        what = "samples"
        if not files:
            raise ValueError(f"{datasets[0]}: no sample is chosen by --sample and --where")
    chosen = files[args.first:args.first + args.limit]
    if not chosen:
        raise ValueError(f"--first {args.first}: there are only {len(files)} {what}")
    if len(chosen) < len(files):
        print(f"showing {what} {args.first + 1} to {args.first + len(chosen)} of {len(files)} "
              f"(--first and --limit choose others)")
    return dataset_scenes(ds, chosen) if datasets else scenes_from_files(chosen)


def cmd_view(args) -> int:
    import math
    import tempfile
    import webbrowser

    if args.per_page < 1:
        raise ValueError(f"--per-page must be at least 1 (got {args.per_page})")
    if args.first < 0 or args.limit < 1:
        raise ValueError(f"--first must be >= 0 and --limit >= 1 (got {args.first} and {args.limit})")
    if not (math.isfinite(args.time) and args.time >= 0):
        raise ValueError(f"--time must be a finite number of seconds >= 0 (got {args.time})")
    outputs = [(f, flag) for f, flag in ((args.html, "--html"), (args.png, "--png")) if f]
    for f, flag in outputs:
        _output_file(f, flag)
    _not_replacing([f for f, _ in outputs], args.force)
    if args.png:
        find_chromium()  # before any work
    scenes = _view_scenes(args)
    names = [os.path.basename(os.path.normpath(p)) for p in args.responses]
    title = args.title or "anticipax: " + ", ".join(names if len(names) < 4 else names[:3] + ["..."])
    page = dict(title=title, per_page=args.per_page, start_s=args.time)
    if args.html:
        print(f"wrote {write_viewer(args.html, scenes, **page)}")
    if args.png:
        with tempfile.TemporaryDirectory(prefix="anticipax-view-") as tmp:
            html_path = write_viewer(os.path.join(tmp, "still.html"), scenes, **page)
            size = still_size(min(len(scenes), args.per_page))
            print(f"wrote {render_still(html_path, args.png, size)} ({size[0]} x {size[1]}, t = {args.time:g} s"
                  f"{'; the first page' if len(scenes) > args.per_page else ''})")
    if outputs:
        return 0
    fd, path = tempfile.mkstemp(prefix="anticipax-view-", suffix=".html")
    os.close(fd)
    write_viewer(path, scenes, **page)
    opened = webbrowser.open("file://" + os.path.abspath(path))
    print(f"{'opened' if opened else 'no browser here: open'} {path}")
    return 0


def cmd_plot(args) -> int:
    if args.out:
        _output_dir(args.out, "--out")
    target = args.responses
    if os.path.isdir(target):
        if os.path.exists(os.path.join(target, "dataset.json")):  # a dataset: its manifest has the metrics

            docs = [dict(row["metrics"], hit=row["timeline"]["active"]) for row in load_dataset(target).rows]
        else:
            docs = [dict(summary(r.metrics), hit=bool(r.timeline.active))
                    for r in map(load_response, response_files([target]))]
        out = args.out or target
        _not_replacing([os.path.join(out, "metrics.png")], args.force)
        os.makedirs(out, exist_ok=True)
        print(f"wrote {metrics_plot(docs, os.path.join(out, 'metrics.png'), title=f'{target}: {len(docs)} responses')}")
        return 0
    stem = os.path.splitext(os.path.basename(target))[0]
    out = args.out or os.path.dirname(os.path.abspath(target))
    _not_replacing(response_picture_paths(out, stem).values(), args.force)
    scene, = scenes_from_files([target])
    files = plot_response(scene, out, stem)
    print("wrote " + ", ".join(files))
    return 0


def cmd_respond(args) -> int:
    _output_dir(args.out, "--out")
    _not_replacing(_response_outputs(args.out, ["response"], simulate=args.simulate), args.force)
    character, motion = _load(args.motion, args.clip, args.rig, args.body_mass)
    character.rig.require("respond")
    params = None
    if args.params:
        params = load_params(args.params)
    shorthand = _shorthand_from_args(args)
    if args.threat:
        if shorthand:
            raise ValueError("give either --threat FILE or the shorthand options (--direction, --speed ...), not both")
        try:
            with open(args.threat) as f:
                spec = json.load(f)
        except FileNotFoundError:
            raise FileNotFoundError(f"{args.threat}: no such file") from None
        except json.JSONDecodeError as e:
            raise ValueError(f"{args.threat}: not valid JSON: line {e.lineno}: {e.msg}") from None
        except RecursionError:
            raise ValueError(f"{args.threat}: nested too deeply to be a threat") from None
        where = args.threat
    else:
        spec, where = shorthand, "options"
    appear = spec.get("appear_time", 0.3) if isinstance(spec, dict) else 0.3
    try:
        appear = float(appear)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: appear_time must be a number; got {appear!r}") from None
    clip = _clip_for(args, character, motion, appear, params)
    if not 0.0 <= appear < clip.duration_s:
        raise ValueError(f"{where}: appear_time {appear} s is outside the clip (0 to {clip.duration_s:.2f} s)")
    threat = threat_from_spec(spec, where, character, clip)
    library = None
    if args.library:
        if not args.simulate:
            raise ValueError("--library: the clips to return to after the impact need --simulate")
        library = _library(args.library, character, clip, args.motion, args.rig, args.body_mass)
    done = _run_responses(character, clip, [("threat", threat)], not args.no_startle, args.out, ["response"],
                          simulate=args.simulate, params=params, library=library)
    print(_table([r for r, _ in done]))
    print("wrote " + ", ".join(done[0][1]))
    return 0


def cmd_generate(args) -> int:
    _output_dir(args.out, "--out")  # a dataset is a folder (an unfinished one is resumed)
    cfg = read_generate_config(args.config, seed=args.seed)
    n = args.n if args.n is not None else cfg.n
    if n is None:
        raise ValueError(f"{args.config or 'the default configuration'}: no n: give --n or n = ... in the file")
    if n < 1:
        raise ValueError(f"--n must be at least 1 (got {n})")
    if args.chunk_size is not None and (args.chunk_size < cfg.lanes or args.chunk_size % cfg.lanes):
        raise ValueError(f"--chunk-size must be a positive multiple of the lanes ({cfg.lanes}); got {args.chunk_size}")
    chunk_size = cfg.chunk_size if args.chunk_size is None else args.chunk_size
    read_header(args.out)  # a folder that holds something else: one line, before the notice
    if args.config is None:  # once the arguments are known to be good
        print(f"anticipax generate: no --config: using {DEFAULT_CONFIG_DOC}", file=sys.stderr)
    character, motion = cfg.load_clip()
    library = cfg.load_library(character, motion)
    report = generate(character, motion, cfg.sampler, n, args.out, shard_size=cfg.shard_size,
                      chunk_size=chunk_size, lanes=cfg.lanes, startle=cfg.startle,
                      window_s=cfg.window_s, shards=args.shards, backend=args.backend, ray_address=args.ray_address,
                      repair=args.repair, progress=not args.quiet, fsync=args.fsync, simulate=cfg.simulate,
                      library=library)
    if args.quiet:
        print(report.summary())
    return 0


def cmd_tune(args) -> int:
    _output_dir(args.out, "--out")
    _not_replacing([os.path.join(args.out, n) for n in ("params.json", "tune_log.csv", "tune.png")], args.force)
    cfg = read_tune_config(args.config)
    character, clip, threats, examples, holdout, holdout_examples = cfg.load()
    options = dict(cfg.options)
    if args.steps is not None:
        if args.steps < 1:
            raise ValueError(f"--steps must be at least 1 (got {args.steps})")
        options["steps"] = args.steps
    n_h = 0 if holdout is None else int(holdout.radius_m.shape[0])
    print(f"tuning {len(cfg.free)} fields ({cfg.kind}) on {int(threats.radius_m.shape[0])} threats"
          f"{f', judged on {n_h} held out' if n_h else ''}; the first step compiles (minutes; seconds where an "
          f"earlier run kept the program and the cache holds it) ...", flush=True)
    os.makedirs(args.out, exist_ok=True)
    result = tune_params(character, clip, threats, cfg.objective, cfg.params0, examples=examples, holdout=holdout,
                     holdout_examples=holdout_examples, free=cfg.free, progress=not args.quiet, **options)
    files = [os.path.join(args.out, "params.json"), os.path.join(args.out, "tune_log.csv")]
    result.save(files[0])
    result.save_log(files[1])
    files.append(tuning_plot(result, os.path.join(args.out, "tune.png")))
    print(result.summary())
    print("wrote " + ", ".join(files))
    return 0


def cmd_info(args) -> int:
    character, motion = _load(args.motion, "walk", args.rig, args.mass)
    print(_summary(character, motion))
    return 0


def cmd_rig(args) -> int:
    png = args.png or os.path.splitext(os.path.basename(args.motion))[0] + "_rig.png"
    _output_file(png, "--png")
    if args.write:
        _output_file(args.write, "--write")
    _not_replacing([png] + ([args.write] if args.write else []), args.force)
    character, motion = _load(args.motion, "walk", args.rig, args.mass)
    names, rig = character.skeleton.names, character.rig
    how = {"structure": "from the skeleton's structure (no naming family matched)",
           "custom": "from the rig file", "none": "not resolved"}.get(rig.family, f"from the names ({rig.family} naming)")
    print(f"{args.motion}: {character.num_joints} joints; roles {how}")
    if not rig.resolved:
        print(f"  {rig.unresolved}")
    roles = rig.as_dict(names)
    width = max(len(r) for r in roles)
    for role, v in roles.items():
        shown = " > ".join(v) if isinstance(v, tuple) else ("-" if v is None else v)
        print(f"  {role:<{width}}  {shown}")
    used = {j for v in rig.as_index_dict().values() for j in (v if isinstance(v, tuple) else (v,)) if j >= 0}
    print(f"  ({character.num_joints - len(used)} joints have no role: helpers, twist bones, fingers, face)")
    frame = min(max(int(args.frame), 0), motion.num_frames - 1)
    positions = np.asarray(fk(character, motion))[frame]
    written = [rig_plot(character, positions, png, title=f"{os.path.basename(args.motion)}, frame {frame}: roles "
                        f"{how}")]
    if args.write:  # without roles, a template of the required ones to fill in
        mapping = rig.as_mapping(names) if rig.resolved else {r: None for r in REQUIRED_ROLES}
        write_bytes(args.write, (json.dumps(mapping, indent=1) + "\n").encode())
        written.append(args.write)
    print("wrote " + ", ".join(written))
    return 0


_FORCE_HELP = "replace outputs that exist already (without it, the command stops before any work)"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="anticipax", description="Motion-captured characters that anticipate impacts.")
    sub = p.add_subparsers(dest="command", required=True)
    d = sub.add_parser("demo", help="respond to three threats on the embedded default character and clip")
    d.add_argument("--motion", help="a BVH file instead of the embedded humanoid3d clip")
    d.add_argument("--clip", default="walk", help="which humanoid3d clip (default: walk)")
    d.add_argument("--out", default="anticipax-demo", help="output folder (default: anticipax-demo)")
    d.add_argument("--force", action="store_true", help=_FORCE_HELP)
    d.set_defaults(func=cmd_demo)
    r = sub.add_parser("respond", help="the response to one threat: BVH, archive (.npz) and metrics (JSON)")
    r.add_argument("--motion", help="a BVH file (default: the embedded humanoid3d clip)")
    r.add_argument("--clip", default="walk", help="which humanoid3d clip without --motion (default: walk)")
    r.add_argument("--rig", help="JSON file mapping roles to joint names, for rigs not recognised")
    r.add_argument("--body-mass", type=float, default=70.0, help="body mass in kg for de Leva segments (default 70)")
    r.add_argument("--threat", help="JSON file: {position, velocity, radius, mass, appear_time, gravity} or the "
                                    "shorthand keys below")
    r.add_argument("--direction", help="where it comes from: front, front-left, left, ... or an azimuth in degrees")
    r.add_argument("--target", help="head, chest, belly, knees (default chest)")
    r.add_argument("--speed", type=float, help="m/s (default 8)")
    r.add_argument("--size", type=float, help="radius in m (default 0.1)")
    r.add_argument("--object-mass", dest="mass", type=float, help="kg (default 0.5)")
    r.add_argument("--appear", dest="appear_time", type=float, help="when it appears, s on the clip (default 0.3)")
    r.add_argument("--flight", type=float, help="seconds from appearance to arrival (default 0.5)")
    r.add_argument("--elevation", type=float, help="degrees above the horizontal it comes from (default 0)")
    r.add_argument("--thrown", action="store_true", help="a ballistic arc instead of a straight line")
    r.add_argument("--no-startle", action="store_true", help="leave out the startle pose")
    r.add_argument("--params", help="JSON file of rule parameters (as anticipax tune writes them)")
    r.add_argument("--simulate", action="store_true",
                   help="also simulate the impact: response_simulated.bvh (the whole motion) and response_impact.json")
    r.add_argument("--library", help="with --simulate: clips to return to after the impact, besides the clip itself, "
                                     "comma-separated: embedded humanoid3d clips (walk,run,getup_faceup) or BVH files "
                                     "of the clip's skeleton; the impact file names the one chosen")
    r.add_argument("--out", default="anticipax-out", help="output folder (default: anticipax-out)")
    r.add_argument("--force", action="store_true", help=_FORCE_HELP)
    r.set_defaults(func=cmd_respond)
    g = sub.add_parser("generate", help="a dataset of responses to sampled threats (sharded, resumable)")
    g.add_argument("--config", help="TOML or JSON file: seed, [threat], [params], [clip], n, shard_size, lanes, "
                                    "chunk_size, startle (default: the embedded humanoid3d walk and default sampler; "
                                    "see docs/guide/datasets.md)")
    g.add_argument("--n", type=int, help="number of responses (default: n in the file)")
    g.add_argument("--seed", type=int, help="the sampler's seed (default: seed in the file, else 0)")
    g.add_argument("--out", required=True, help="dataset folder (created; an unfinished one is resumed)")
    g.add_argument("--shards", help="i:j: only shards i to j-1 (split a run over a scheduler's array job)")
    g.add_argument("--backend", choices=("local", "ray"), default="local", help="local devices (default) or Ray tasks")
    g.add_argument("--ray-address", help="a Ray cluster to join (default: start a local one)")
    g.add_argument("--chunk-size", type=int, help="responses computed between transfers to the host")
    g.add_argument("--repair", action="store_true", help="set corrupt shards aside as *.corrupt and redo them")
    g.add_argument("--fsync", action="store_true", help="flush every file to the disk before it is renamed")
    g.add_argument("--quiet", action="store_true", help="no progress bar; print the summary only")
    g.set_defaults(func=cmd_generate)
    v = sub.add_parser("view", help="show responses or dataset samples in the browser (or write one standalone "
                                    "HTML page, or a PNG still)")
    v.add_argument("responses", nargs="+", help="response archives (.npz), folders of them to page through, or a "
                                                "dataset folder")
    v.add_argument("--html", help="write a standalone page here instead of opening a browser")
    v.add_argument("--png", help="render a still of the (first) page at --time to this PNG (needs Chromium)")
    v.add_argument("--sample", help="of a dataset: samples to show, as 17, 3:9 or 1,4,9:12")
    v.add_argument("--where", action="append", metavar="COLUMN=VALUE",
                   help="of a dataset: keep the samples whose manifest column has this value or is within LO:HI "
                        "(either end open), as load_dataset takes them; repeat for more (timeline/active=true)")
    v.add_argument("--per-page", type=int, default=3, help="responses side by side (default 3)")
    v.add_argument("--time", type=float, default=0.0, help="clip time to start at, s (default 0)")
    v.add_argument("--first", type=int, default=0, help="from a folder: the first response to show, from 0")
    v.add_argument("--limit", type=int, default=48, help="at most this many responses in one page (default 48)")
    v.add_argument("--title", help="page title")
    v.add_argument("--force", action="store_true", help="replace the --html or --png file if it exists")
    v.set_defaults(func=cmd_view)
    pl = sub.add_parser("plot", help="PNG pictures of a response, or metric distributions of a folder of them "
                                      "or of a dataset")
    pl.add_argument("responses", help="a response archive (.npz), a folder of them, or a dataset folder")
    pl.add_argument("--out", help="output folder (default: beside the archive, or the folder itself)")
    pl.add_argument("--force", action="store_true", help="replace pictures that exist already")
    pl.set_defaults(func=cmd_plot)
    t = sub.add_parser("tune", help="tune the rule parameters by gradient: an objective over threats (TOML or JSON)")
    t.add_argument("--config", required=True, help="TOML or JSON file: kind (protect or match), [objective], "
                   "[threat], n_train, n_holdout, free, steps ... (see anticipax.read_tune_config)")
    t.add_argument("--out", default="anticipax-tune", help="output folder (default: anticipax-tune)")
    t.add_argument("--steps", type=int, help="at most this many steps (default: steps in the file)")
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    t.add_argument("--force", action="store_true", help=_FORCE_HELP)
    t.set_defaults(func=cmd_tune)

    rg = sub.add_parser("rig", help="the roles resolved for a BVH file's joints, with a picture; --write a rig file "
                                     "to edit")
    rg.add_argument("motion", help="a BVH file")
    rg.add_argument("--rig", help="a rig file (JSON of role to joint name) to apply instead of resolving")
    rg.add_argument("--write", help="write the roles as a rig file (JSON) to edit and pass back with --rig")
    rg.add_argument("--png", help="the picture (default: FILE_rig.png in the current folder)")
    rg.add_argument("--frame", type=int, default=0, help="the frame to draw (default 0)")
    rg.add_argument("--mass", type=float, default=70.0, help="body mass in kg (default 70)")
    rg.add_argument("--force", action="store_true", help=_FORCE_HELP)
    rg.set_defaults(func=cmd_rig)

    i = sub.add_parser("info", help="summarise a BVH file: rig roles, masses, COM and balance")
    i.add_argument("motion", help="a BVH file")
    i.add_argument("--rig", help="JSON file mapping roles to joint names, for rigs not recognised")
    i.add_argument("--mass", type=float, default=70.0, help="body mass in kg for de Leva segments (default 70)")
    i.set_defaults(func=cmd_info)
    return p


#: commands that compile more than they run: compiled with LLVM's optimisation off (:mod:`.xla`);
#: ``generate`` runs its program over many batches and keeps XLA's default, and ``tune``'s program
#: compiles at the default whatever the flags say (``xla.TUNING``: it runs once per step)
QUICK_COMMANDS = ("demo", "respond", "rig", "info", "view", "plot")


#: The failures whose message says what is wrong with an input; any other is a defect of anticipax.
_INPUT_ERRORS = (OSError, ValueError, KeyError, ImportError)


def _one_line(e: BaseException) -> str:
    """An exception as one line: its message (a KeyError's without the quotes), newlines folded;
    one that no input check raised is named as a defect to report, with how to see where."""
    msg = str(e.args[0]) if isinstance(e, KeyError) and e.args else str(e)
    msg = " ".join(part.strip() for part in msg.splitlines() if part.strip()) or type(e).__name__
    if isinstance(e, _INPUT_ERRORS):
        return msg
    return (f"{type(e).__name__}: {msg} (an input anticipax does not check, or a defect: please report it; "
            f"ANTICIPAX_DEBUG=1 shows where)")


#: How long after Ctrl-C the command may take to stop on its own before it is stopped (seconds).
_INTERRUPT_GRACE_S = 5.0


def _on_ctrl_c(message: str, handled: threading.Event):
    """Ctrl-C raises KeyboardInterrupt as usual, and also starts a watch: where the interrupt
    cannot be raised (the main thread waits in a computation) or is swallowed (raised inside a
    compile, whose callers catch it), the command prints ``message`` and exits with status 130
    after :data:`_INTERRUPT_GRACE_S`. Where it is lost outright (raised inside a garbage
    collector's callback, which Python reports as "Exception ignored in ..." with a traceback),
    the command stops at once with the same line and nothing else. Every file is written to a
    temporary name and renamed, so what was written is whole; a stopped run's temporary files are
    removed when it is resumed. Returns what to restore: the handler and the unraisable hook it
    replaced (None outside the main thread, where no handler can be set)."""
    def stop():
        print(message, file=sys.stderr, flush=True)
        os._exit(130)

    def stop_later():
        if not handled.wait(_INTERRUPT_GRACE_S):
            stop()

    def on_interrupt(signum, frame):
        threading.Thread(target=stop_later, daemon=True).start()
        raise KeyboardInterrupt

    hook = sys.unraisablehook

    def on_unraisable(unraisable):
        if isinstance(unraisable.exc_value, KeyboardInterrupt):
            stop()
        hook(unraisable)

    if threading.current_thread() is not threading.main_thread():
        return None
    previous = signal.signal(signal.SIGINT, on_interrupt)
    sys.unraisablehook = on_unraisable
    return previous, hook


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.command in QUICK_COMMANDS:
        xla.quick_compile()  # before the backend starts (a no-op in a process that computed already)
    _enable_compilation_cache()
    import warnings

    def one_line(message, category, filename, lineno, file=None, line=None):  # what to know, not where in the code
        print(f"anticipax {args.command}: warning: {message}", file=sys.stderr if file is None else file)

    shown, warnings.showwarning = warnings.showwarning, one_line
    interrupted = f"anticipax {args.command}: interrupted" + (
        " (run the same command again to resume: finished shards are kept)" if args.command == "generate" else "")
    handled = threading.Event()
    previous = _on_ctrl_c(interrupted, handled)
    try:
        return args.func(args)
    except KeyboardInterrupt:
        handled.set()
        print(interrupted, file=sys.stderr)
        return 130
    except RecursionError:
        print(f"anticipax {args.command}: error: an input is nested too deeply to be read", file=sys.stderr)
        return 2
    except Exception as e:  # the error boundary: one line, exit status 2 (ANTICIPAX_DEBUG=1: the traceback)
        if os.environ.get("ANTICIPAX_DEBUG") == "1":
            raise
        print(f"anticipax {args.command}: error: {_one_line(e)}", file=sys.stderr)
        return 2
    finally:
        warnings.showwarning = shown
        if previous is not None:
            signal.signal(signal.SIGINT, previous[0])
            sys.unraisablehook = previous[1]


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
