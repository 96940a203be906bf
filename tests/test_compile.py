"""Compile time as users meet it: another clip of the same rig, or a parameter set to a Python
number, runs the compiled response without compiling again; a new process runs a kept program
without tracing it; and the gradient of a response with respect to its parameters (forward
mode through the whole pipeline, the balance solves' implicit derivatives included) agrees with
central differences in float64."""

import json
import os
import subprocess
import sys

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import anticipax as ax
from anticipax._src import programs
from anticipax._src.respond import bucket_frames
from anticipax.viz import make_scene


class _Compiles:
    """What JAX traced, lowered and compiled while active (jax.monitoring's duration events): the
    step, the function's name and the seconds, for each."""

    STEPS = {"/jax/core/compile/jaxpr_trace_duration": "trace",
             "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
             "/jax/core/compile/backend_compile_duration": "compile"}

    def __init__(self):
        self.seen = []
        self.on = False
        jax.monitoring.register_event_duration_secs_listener(self._listen)

    def _listen(self, event, duration, fun_name="?", **kwargs):
        if self.on and event in self.STEPS:
            self.seen.append((self.STEPS[event], fun_name, duration))

    def __enter__(self):
        self.seen, self.on = [], True
        return self

    def __exit__(self, *exc):
        self.on = False

    def compiled(self) -> int:
        """How many programs compiled."""
        return sum(step == "compile" for step, _, _ in self.seen)

    def assert_no_response_program(self, what):
        """The response program (``respond_window``) was neither traced nor lowered again (a
        persistent-cache hit would still trace it), and nothing compiled for anywhere near its
        seconds (about 20): what may compile is a copy of new arrays onto the device (milliseconds
        each). Judged by name first, so that a loaded machine's slower copies do not fail it."""
        assert not any("respond" in name for _, name, _ in self.seen), f"{what}: {self.seen}"
        assert all(d < 2.0 for step, _, d in self.seen if step == "compile"), f"{what}: {self.seen}"


_COUNTER = _Compiles()


def test_another_clip_of_the_rig_does_not_recompile(default_character):
    """Nor does its scene compile more than one program per piece."""
    character, walk = default_character
    _, run = ax.load_default("run")
    a, b = ax.cycle(walk, 3.0), ax.cycle(run, 3.0)
    assert a.num_frames != b.num_frames  # other lengths, one length bucket
    assert bucket_frames(a.num_frames) == bucket_frames(b.num_frames)
    ta = ax.aimed_threat(character, a, "front-left", "head")
    tb = ax.aimed_threat(character, b, "right", "chest", speed_mps=10.0)
    ax.respond(character, a, ta)  # compiles (or loads) the program
    make_scene(character, ax.respond(character, a, ta), a)
    with _COUNTER:
        r = ax.respond(character, b, tb)
    assert bool(r.timeline.active)
    _COUNTER.assert_no_response_program("another clip")
    # outside the program, the clip assembled around its window is one program of the new length
    # (its operations one at a time compiled 63)
    assert _COUNTER.compiled() <= 2, _COUNTER.seen
    with _COUNTER:
        make_scene(character, r, b)  # what the pictures and the viewer draw
    assert _COUNTER.compiled() <= 10, _COUNTER.seen  # 9 programs (51 operations one at a time)


def test_a_parameter_set_to_a_number_does_not_recompile(default_character):
    """A field that ``eqx.tree_at`` sets to a Python number (bypassing RuleParams' converter)
    reaches the program as an argument, not a constant: two values run the default parameters'
    compiled program, and give the responses of those values."""
    character, walk = default_character
    a = ax.cycle(walk, 3.0)
    ta = ax.aimed_threat(character, a, "front-left", "head")
    ax.respond(character, a, ta)  # compiles (or finds) the program
    lean = [eqx.tree_at(lambda q: q.lean_max_deg, ax.RuleParams(), v) for v in (5.0, 40.0)]
    assert all(type(p.lean_max_deg) is float for p in lean)
    with _COUNTER:
        r = [ax.respond(character, a, ta, p) for p in lean]
    _COUNTER.assert_no_response_program("a parameter's value")
    same = ax.respond(character, a, ta, ax.RuleParams(lean_max_deg=40.0))
    np.testing.assert_array_equal(np.asarray(r[1].motion.rotations), np.asarray(same.motion.rotations))
    assert np.abs(np.asarray(r[0].motion.rotations) - np.asarray(r[1].motion.rotations)).max() > 1e-3


def test_response_gradient_matches_central_differences(default_character):
    """d(the pelvis path and the left shoulder's rotation over the window) / d(brace_shift_m,
    lean_max_deg, turn_max_deg): forward mode against central differences (h = 1e-6), float64, every
    frame's balance solved to 1e-12 m, to 1e-4 relative to the largest derivative (they agree to
    1e-6). The balance search is the default secant one: the derivative is implicit, taken at the
    solution whatever the steps, and its program is half the Gauss-Newton one's."""
    character, clip = default_character
    clip = ax.cycle(clip, 3.0)
    threat = ax.aimed_threat(character, clip, "front-left", "head", speed_mps=6.0, radius_m=0.15, appear_time_s=0.4)
    names = ("brace_shift_m", "lean_max_deg", "turn_max_deg")
    base = ax.RuleParams()
    window = 1.7
    rig = character.rig

    def out(theta):
        p = eqx.tree_at(lambda q: tuple(getattr(q, n) for n in names), base,
                        tuple(getattr(base, n) + theta[k] for k, n in enumerate(names)))
        r = ax.respond(character, clip, threat, p, window_s=window, solver="broyden", max_steps=40,
                       com_tol_m=1e-12)
        return jnp.concatenate([r.motion.root_positions.ravel(), r.motion.rotations[:, rig.upper_arms[0]].ravel()])

    theta = jnp.zeros(len(names))
    # one program: its primal output gives the central differences, its tangent the derivative;
    # compiled as the suite compiles, with LLVM's optimisation off (its tangents came out NaN there
    # until the minima it differentiates were maths.lowest)
    jvp = jax.jit(lambda t, v: jax.jvp(out, (t,), (v,)))
    J = np.stack([np.asarray(jvp(theta, jnp.eye(len(names))[k])[1]) for k in range(len(names))], -1)
    h = 1e-6
    f = lambda t: np.asarray(jvp(t, jnp.zeros_like(t))[0])
    fd = np.stack([(f(theta.at[k].add(h)) - f(theta.at[k].add(-h))) / (2 * h) for k in range(len(names))], -1)
    for k, n in enumerate(names):
        scale = np.abs(fd[:, k]).max()
        assert scale > 1e-4, f"{n}: the outputs do not move"
        err = np.abs(J[:, k] - fd[:, k]).max()
        assert err <= 1e-4 * scale, f"{n}: forward mode {err:.3g} from central differences (scale {scale:.3g})"
        # a wrong sign or a zero derivative fails: the derivatives agree in direction too
        assert np.dot(J[:, k], fd[:, k]) > 0.99 * np.linalg.norm(J[:, k]) * np.linalg.norm(fd[:, k])


_KEPT = """
import json, sys
import jax, numpy as np
import anticipax as ax
traced = []
jax.monitoring.register_event_duration_secs_listener(
    lambda event, duration, fun_name=None, **kw: traced.append(fun_name)
    if event == "/jax/core/compile/jaxpr_trace_duration" and duration > 0.2 else None)
ax.keep_traced_programs(sys.argv[1])
character, walk = ax.load_default()
clip = ax.cycle(walk, 3.0)
r = ax.respond(character, clip, ax.aimed_threat(character, clip, "front-left", "head"))
np.save(sys.argv[2], np.asarray(r.motion.rotations))
print(json.dumps(traced))
"""


def _kept_run(tmp_path, name, xla_flags=None):
    env = dict(os.environ, JAX_ENABLE_X64="1")  # the session's float64, and its compilation cache
    if xla_flags is not None:
        env["XLA_FLAGS"] = xla_flags
    out = tmp_path / f"{name}.npy"
    p = subprocess.run([sys.executable, "-c", _KEPT, str(tmp_path / "programs"), str(out)], capture_output=True,
                       text=True, env=env, timeout=600)
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout.splitlines()[-1]), np.load(out), p.stderr


def test_a_new_process_runs_a_kept_program_without_tracing(default_character, tmp_path):
    """``keep_traced_programs``: the first process traces the response and keeps it; a second
    runs it without tracing it and gives the same bits as this process's
    ordinary program; a program an older source kept is removed; a damaged file is named in a
    warning (and traced again)."""
    character, walk = default_character
    clip = ax.cycle(walk, 3.0)
    plain = np.asarray(ax.respond(character, clip, ax.aimed_threat(character, clip, "front-left", "head")).motion.rotations)
    response = {"kept_respond_window", "respond_window"}  # the kept program's trace, the ordinary one's
    (tmp_path / "programs").mkdir()
    older = tmp_path / "programs" / "respond-00000000-0.jaxexport"
    older.write_bytes(b"kept by an older source of the package")
    traced, first, _ = _kept_run(tmp_path, "first")
    assert "kept_respond_window" in traced, traced
    kept = sorted((tmp_path / "programs").glob("respond-*.jaxexport"))
    assert len(kept) == 1 and kept[0] != older, kept  # the older source's program is removed
    traced, second, _ = _kept_run(tmp_path, "second")
    assert not response & set(traced), f"a warm process traced {traced}"
    np.testing.assert_array_equal(first, plain)
    np.testing.assert_array_equal(second, plain)
    damaged = tmp_path / "damaged.jaxexport"
    damaged.write_bytes(kept[0].read_bytes()[:1000])
    with pytest.warns(RuntimeWarning, match=f"{damaged.name}: a stored program could not be read"):
        assert programs._load(damaged) is None  # so the caller traces it again and replaces the file


def test_the_suites_quick_compile_computes_what_the_default_compiles(default_character, tmp_path):
    """The suite compiles with LLVM's optimisation off (conftest; the command line's demo
    and respond do too): a new process compiling the same response at XLA's default level
    gives the same motion, to 1e-9 rad in float64 (the HLO is the same program; the machine code
    may order or fuse floating-point operations otherwise)."""
    from anticipax._src.xla import QUICK_FLAGS

    character, walk = default_character
    clip = ax.cycle(walk, 3.0)
    quick = np.asarray(ax.respond(character, clip, ax.aimed_threat(character, clip, "front-left", "head")).motion.rotations)
    flags = " ".join(f for f in os.environ.get("XLA_FLAGS", "").split() if f not in QUICK_FLAGS)
    assert "xla_backend_optimization_level" not in flags, flags
    _, default, _ = _kept_run(tmp_path, "default", xla_flags=flags)
    assert np.all(np.isfinite(default))
    np.testing.assert_allclose(default, quick, rtol=0, atol=1e-9)
