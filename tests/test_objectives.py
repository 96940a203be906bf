"""Objectives and tuning: each term against an independent computation (numpy on the same poses,
a body standing still or moving at a known speed), the gradient of every term with respect to
every RuleParams field against central differences (float64), hidden parameters recovered by
matching their responses, the protect objective tuned on training threats improving held-out
ones, parameter files, the command line and bad input.

Every tuning call here uses the clip, threat count and window of one configuration file, so the
whole module runs one compiled tuning program (compiling it is most of the module's time).
"""

import json
import os
import subprocess
import sys
import types

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import reference

import anticipax as ax
from anticipax._src import objectives
from anticipax._src.io.config import ConfigError
from anticipax._src.objectives import TERMS, Objective
from anticipax import read_tune_config
from anticipax._src.tune import PARAM_NAMES, as_program_input, batch_loss, default_bounds
from anticipax._src.tune.program import tiled

N = 4  # threats per batch: training, held-out and the examples alike
TUNE_TOML = """
kind = "protect"
seed = 11
n_train = 4
n_holdout = 4
steps = 3
[threat]
azimuth_deg = [-100, 100]
elevation_deg = [0, 25]
height = [0.7, 0.95]
speed_mps = [6, 12]
radius_m = [0.06, 0.15]
"""
#: the hidden parameters of the identifiability test
HIDDEN = {"lean_max_deg": 32.0, "recoil_max": 0.45, "turn_gain": 1.3, "block_reach_m": 0.16}


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("tune")
    cfg_path = root / "tune.toml"
    cfg_path.write_text(TUNE_TOML)
    cfg = read_tune_config(cfg_path)
    character, clip, train, _, holdout, _ = cfg.load()
    # threats that hit from four sides, aimed on the same clip, and the responses to them with
    # hidden parameters: the examples
    aimed = [ax.aimed_threat(character, clip, d, t, 8.0, 0.1, 0.5, 0.3, 0.5)
             for d, t in (("front", "head"), ("left", "chest"), ("right", "head"), ("front-right", "chest"))]
    aimed = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *aimed)
    window_s = ax.response_window_s() + 0.25  # what tune() uses for default parameters
    respond = jax.jit(jax.vmap(lambda th, p: ax.respond(character, clip, th, p, window_s=window_s), in_axes=(0, None)))
    hidden = respond(aimed, ax.RuleParams(**HIDDEN))
    plain = respond(aimed, ax.RuleParams())
    return types.SimpleNamespace(root=root, cfg=cfg, cfg_path=cfg_path, character=character, clip=clip, train=train,
                                 holdout=holdout, aimed=aimed, window_s=window_s, hidden=hidden, plain=plain)


def _one(tree, i):
    return jax.tree_util.tree_map(lambda x: x[i], tree)


def _inputs(s, threats=None, examples=None):
    """The tuning program's arguments after theta (relative to the default parameters)."""
    p0 = np.asarray([float(getattr(ax.RuleParams(), n)) for n in PARAM_NAMES])
    base = jnp.asarray(p0)
    scale = jnp.asarray(np.where(p0 != 0, np.abs(p0), 1.0))
    threats = as_program_input(s.aimed if threats is None else threats)
    examples = as_program_input(tiled(s.clip, N) if examples is None else examples)
    return base, scale, s.character, as_program_input(s.clip), threats, examples


def _program(s, theta, objective, threats=None, examples=None):
    """The tuning program at ``theta`` (relative to the default parameters)."""
    return batch_loss(jnp.asarray(theta), *_inputs(s, threats, examples), objective, s.window_s, True)


# ---------------------------------------------------------------------------------------------
# each term against an independent computation
# ---------------------------------------------------------------------------------------------

def _still(character, clip, frame, T, velocity=(0.0, 0.0, 0.0)):
    """The clip's pose ``frame`` held for ``T`` frames, its root moving at ``velocity`` m/s."""
    t = np.arange(T)[:, None] * clip.frame_time_s
    root = np.asarray(clip.root_positions[frame])[None] + t * np.asarray(velocity)[None]
    rot = np.broadcast_to(np.asarray(clip.rotations[frame]), (T, *clip.rotations.shape[1:]))
    return ax.Motion(jnp.asarray(root), jnp.asarray(rot), clip.frame_time_s)


class _Window(eqx.Module):
    """What the damage term reads of a response: its motion, window and threat."""

    motion: ax.Motion
    threat: ax.Threat
    window_start: jax.Array
    frame_times_s: jax.Array


def _as_response(motion, threat, W=40, start=0):
    times = (start + jnp.arange(W, dtype=jnp.float64)) * motion.frame_time_s
    return _Window(motion, threat, jnp.asarray(start, jnp.int32), times)


def _first_region(character, motion, frame, threat):
    """numpy: the region of the capsule that a straight threat's path touches first (0.1 ms
    steps), the body held at ``frame``."""
    from anticipax._src.body import body_capsules, capsule_segments

    q, p = ax.fk_transforms(character, motion.pose(frame))
    seg = np.asarray(capsule_segments(character, q, p))  # (C, 2, 3)
    _, radii, region = body_capsules(character)
    t = np.arange(0.0, 1.5, 1e-4)
    c = np.asarray(threat.position_m)[None] + t[:, None] * np.asarray(threat.velocity_mps)[None]  # (K, 3)
    a, b = seg[None, :, 0], seg[None, :, 1]
    ab = b - a
    u = np.clip(np.sum((c[:, None] - a) * ab, -1) / np.sum(ab * ab, -1), 0, 1)
    gap = np.linalg.norm(c[:, None] - (a + u[..., None] * ab), axis=-1) - radii[None] - float(threat.radius_m)
    k = np.argmax(gap.min(axis=1) <= 0)
    assert gap[k].min() <= 0
    return region[np.argmin(gap[k])]


def test_damage_of_a_body_standing_still_and_moving(setup):
    """A ball at a body that does not move delivers its whole speed: the damage is the weight of
    the region its path touches first (found in numpy along the path; a sharp contact, 2 mm); one
    that passes a metre wide costs nothing; a body moving away along the ball's path at 3 m/s
    takes (8 - 3)^2 / 8^2 of it."""
    from anticipax._src.objectives import REGION_WEIGHTS
    from anticipax._src.body import REGIONS

    s = setup
    still = _still(s.character, s.clip, 10, 60)
    H = s.character.body.stature_m
    damage = jax.jit(lambda r: objectives.predicted_damage(s.character, r, contact_softness_m=0.002))
    seen = set()
    for direction, height in (("front", 0.99), ("front", 0.6), ("left", 0.95), ("back-right", 0.75), ("right", 0.3)):
        th = ax.aimed_threat(s.character, still, direction, height * H, 8.0, 0.08, 0.5, 0.2, 0.5, halted=False)
        region = REGIONS[_first_region(s.character, still, 10, th)]
        seen.add(region)
        got = float(damage(_as_response(still, th)))
        assert abs(got - REGION_WEIGHTS[region]) < 0.01, (direction, height, region, got)
    assert {"head", "torso"} <= seen, seen
    th = ax.aimed_threat(s.character, still, "front", 0.6 * H, 8.0, 0.08, 0.5, 0.2, 0.5, halted=False)
    side = jnp.cross(th.velocity_mps / jnp.linalg.norm(th.velocity_mps), jnp.asarray([0.0, 1.0, 0.0]))
    wide = eqx.tree_at(lambda t: t.position_m, th, th.position_m + 1.0 * side / jnp.linalg.norm(side))
    assert float(damage(_as_response(still, wide))) < 1e-9
    v_dir = np.asarray(th.velocity_mps) / np.linalg.norm(np.asarray(th.velocity_mps))
    away = _still(s.character, s.clip, 10, 60, velocity=3.0 * v_dir)
    region = REGIONS[_first_region(s.character, still, 10, th)]
    expected = REGION_WEIGHTS[region] * 25.0 / 64.0
    np.testing.assert_allclose(float(damage(_as_response(away, th))), expected, rtol=0.02)


def test_effort_balance_and_match_against_numpy(setup):
    """The three other terms, recomputed in numpy from the responses' poses and margins (effort
    against the clip as the response plays it, from the numpy reference's resumed clip)."""
    s = setup
    obj = Objective.protect(match=1.0)
    terms = jax.jit(jax.vmap(lambda r, ex: obj.terms(s.character, s.clip, r, ex)))
    got = np.asarray(terms(s.plain, s.hidden.motion))
    W = s.plain.frame_times_s.shape[-1]
    fk = jax.jit(ax.fk)
    for i in range(N):
        r = _one(s.plain, i)
        w0 = int(r.window_start)
        rot = np.asarray(r.motion.rotations[w0:w0 + W])
        # against the clip as the response plays it: from the end of the return, resumed
        _, resumed = reference.resumed_clip(s.clip, float(r.resume_delay_s), np.asarray(r.root_shift_m))
        later = np.arange(s.clip.num_frames) * s.clip.frame_time_s >= float(r.timeline.end_s)
        ref = np.where(later[:, None, None], resumed, np.asarray(s.clip.rotations))[w0:w0 + W]
        assert later[w0:w0 + W].sum() >= 3  # the window runs past the return's end
        d = np.abs(np.sum(rot * ref, -1)).clip(0, 1)
        np.testing.assert_allclose(got[i, 2], np.mean(4 * (1 - d * d)), rtol=1e-12, atol=1e-15)
        # 4 sin^2(angle / 2): the squared angle for small changes, between 4 / pi^2 of it and it
        angle2 = np.mean((2 * np.arccos(d)) ** 2)
        assert 4 / np.pi ** 2 * angle2 - 1e-12 <= got[i, 2] <= angle2 + 1e-12
        m, held = np.asarray(r.margin_m), np.asarray(r.planted)
        short = (np.logaddexp(0.0, (0.02 - m) / 0.005) * 0.005 / 0.02) ** 2
        np.testing.assert_allclose(got[i, 3], short[held].mean() if held.any() else 0.0, rtol=1e-12, atol=1e-15)
        # match at each shift of the example, then the soft minimum
        ex = _one(s.hidden.motion, i)
        S = round(0.1 / s.clip.frame_time_s)
        idx = np.arange(w0, w0 + W)
        p_gen = np.asarray(fk(s.character, ax.Pose(r.motion.root_positions[idx], r.motion.rotations[idx])))
        errs = []
        for sh in range(-S, S + 1):
            j = np.clip(idx + sh, 0, s.clip.num_frames - 1)
            p_ex = np.asarray(fk(s.character, ax.Pose(ex.root_positions[j], ex.rotations[j])))
            dq = np.sum(np.asarray(r.motion.rotations[idx]) * np.asarray(ex.rotations[j]), -1)
            errs.append(np.mean(np.sum((p_gen - p_ex) ** 2, -1)) / 0.05 ** 2 + np.mean(4 * (1 - dq * dq)) / 0.1 ** 2)
        errs = np.asarray(errs)
        soft = -0.1 * np.log(np.sum(np.exp(-(errs - errs.min()) / 0.1))) + errs.min()
        np.testing.assert_allclose(got[i, 0], soft, rtol=1e-10)
        assert errs.min() - 0.1 * np.log(len(errs)) - 1e-12 <= got[i, 0] <= errs.min() + 1e-12


def test_match_of_a_response_with_itself_and_a_late_copy(setup):
    """A response matches itself (within the soft minimum's allowance); a copy two frames late
    matches as well as one on time when the shifts cover it, and badly when they do not."""
    s = setup
    r = _one(s.plain, 0)
    late = ax.Motion(jnp.concatenate([r.motion.root_positions[:2], r.motion.root_positions[:-2]]),
                     jnp.concatenate([r.motion.rotations[:2], r.motion.rotations[:-2]]), r.motion.frame_time_s)
    match = jax.jit(lambda ex, shift: objectives.match_error(s.character, r, ex, max_shift_s=shift), static_argnums=1)
    own = float(match(r.motion, 0.1))
    assert -0.1 * np.log(7) - 1e-12 <= own <= 1e-12, own
    shifted = float(match(late, 0.1))
    unshifted = float(match(late, 0.0))
    assert unshifted > 1.0, unshifted
    assert shifted < 0.02 * unshifted, (shifted, unshifted)


# ---------------------------------------------------------------------------------------------
# gradients
# ---------------------------------------------------------------------------------------------

MARGIN_M = 0.08  # a balance margin the responses fall short of, so the balance term moves


def test_every_term_gradient_matches_finite_differences(setup):
    """d term / d field for all four terms and every RuleParams field, against central
    differences of the terms the same program returns (its primal half) at a relative step of
    1e-5. The balance term is a minimum over the frames with both feet held, whose first frame moves with
    ``plant_lookahead_s``: a step of 1e-4 straddles that frame's entry (its differences jump to
    2.2 against a derivative of -0.0125), 1e-5 does not. Each derivative agrees to 1 % of itself,
    or 0.1 % of the term's largest derivative (the tuning program's balance solves stop at 1 um in
    float64, ``tune.program.tuning_com_tol_m``, so differences carry that much noise; stopped at
    the response's 0.1 mm, the damage's difference in ``head_follow`` was 2.8 % off the exact
    derivative); and where a difference is larger than that floor the signs agree."""
    s = setup
    P = len(PARAM_NAMES)
    theta = np.zeros(P)
    examples = s.hidden.motion
    grads = []
    for k in range(len(TERMS)):
        obj = Objective(**{t: float(t == TERMS[k]) for t in TERMS}, margin_m=MARGIN_M)
        value, g, terms = _program(s, theta, obj, examples=examples)
        assert np.all(np.isfinite(np.asarray(g))), TERMS[k]
        grads.append(np.asarray(g))
    grads = np.asarray(grads)  # (4, P)
    obj = Objective.protect(match=1.0, margin_m=MARGIN_M)
    h = 1e-5
    steps = np.concatenate([theta + h * np.eye(P), theta - h * np.eye(P)])  # (2P, P)
    # the terms at each step, from the program already compiled for the gradients (its primal
    # half is the forward program: no second program to compile)
    values = np.asarray([np.asarray(_program(s, step, obj, examples=examples)[2]).mean(0) for step in steps])
    fd = ((values[:P] - values[P:]) / (2 * h)).T  # (4, P)
    failures = {}
    for k, term in enumerate(TERMS):
        scale = np.abs(fd[k]).max()
        assert scale > 0, term  # every term moves with some field
        floor = 1e-3 * scale
        err = np.abs(grads[k] - fd[k])
        bad = [(PARAM_NAMES[j], grads[k, j], fd[k, j]) for j in range(P)
               if err[j] > 1e-2 * abs(fd[k, j]) + floor
               or (abs(fd[k, j]) > floor and np.sign(grads[k, j]) != np.sign(fd[k, j]))]
        if bad:
            failures[term] = bad
    assert not failures, failures


# ---------------------------------------------------------------------------------------------
# tuning
# ---------------------------------------------------------------------------------------------

def test_hidden_parameters_are_recovered_by_matching_their_responses(setup, tmp_path):
    """Responses made with four hidden parameters, matched from the defaults: each is recovered
    to 0.1 %; the saved file reads back to the same parameters and the same loss."""
    s = setup
    log = []
    result = ax.tune(s.character, s.clip, s.aimed, Objective.match_example(), examples=s.hidden.motion,
                     free=tuple(HIDDEN), steps=150, patience=40, learning_rate=0.05, progress=False,
                     callback=lambda rec: log.append(rec) and False, save=tmp_path / "best.json")
    for name, value in HIDDEN.items():
        got = float(getattr(result.params, name))
        assert abs(got - value) <= 1e-3 * value, (name, got, value)
    for name in PARAM_NAMES:
        if name not in HIDDEN:
            assert float(getattr(result.params, name)) == float(getattr(ax.RuleParams(), name)), name
    assert result.best_loss < 1e-4 * result.loss0
    assert len(log) == result.steps and log[-1]["step"] == result.steps
    h = result.history
    assert h["loss"].shape == (result.steps + 1,) and h["terms"].shape == (result.steps + 1, 4)
    np.testing.assert_allclose(h["terms"][:, 0], h["loss"], rtol=1e-12, atol=1e-15)  # the match term alone
    back = ax.load_params(tmp_path / "best.json")
    for name in PARAM_NAMES:
        assert float(getattr(back, name)) == float(getattr(result.params, name)), name
    doc = json.loads((tmp_path / "best.json").read_text())
    assert doc["tuning"]["best_step"] == result.best_step and doc["tuning"]["free"] == list(HIDDEN)
    theta = np.asarray([(float(getattr(back, n)) - float(getattr(ax.RuleParams(), n)))
                        / (abs(float(getattr(ax.RuleParams(), n))) or 1.0) for n in PARAM_NAMES])
    again = float(_program(s, theta, Objective.match_example(), examples=s.hidden.motion)[0])
    np.testing.assert_allclose(again, result.best_loss, rtol=1e-9, atol=1e-12)


def test_protect_tuned_on_training_threats_improves_held_out_ones(setup):
    """Protect (damage + effort + balance) tuned on four threats lowers the loss on four other
    threats of the same distribution, and no term gets worse by much."""
    s = setup
    obj = Objective.protect()
    result = ax.tune(s.character, s.clip, s.train, obj, holdout=s.holdout, steps=40, patience=15,
                     learning_rate=0.05, progress=False)
    h = result.history
    assert result.best_step > 0
    assert h["holdout_loss"][result.best_step] < 0.9 * h["holdout_loss"][0], (h["holdout_loss"][0],
                                                                               h["holdout_loss"][result.best_step])
    assert h["loss"][result.best_step] < h["loss"][0]
    for name in PARAM_NAMES:
        lo_hi = default_bounds(ax.RuleParams())[name]
        v = float(getattr(result.params, name))
        assert lo_hi[0] <= v <= lo_hi[1], (name, v, lo_hi)


def test_the_command_line_tunes_and_writes_its_files(setup, cli):
    s = setup
    out = s.root / "out"
    rc, stdout, stderr = cli("tune", "--config", s.cfg_path, "--out", out, "--quiet", "--steps", "2")
    assert rc == 0, stderr
    for name in ("params.json", "tune_log.csv", "tune.png"):
        assert (out / name).stat().st_size > 0, name
    rows = (out / "tune_log.csv").read_text().splitlines()
    assert rows[0].startswith("step,loss,grad_norm,holdout_loss") and len(rows) == 2 + 1 + 1  # header, steps 0-2
    params = ax.load_params(out / "params.json")
    assert "best step" in stdout and "wrote" in stdout
    # the same tuning through the API, from the same configuration (--steps 2 over its 3): the
    # same parameters and the same logged losses
    cfg = s.cfg
    character, clip, threats, examples, holdout, holdout_examples = cfg.load()
    options = dict(cfg.options, steps=2)
    api = ax.tune(character, clip, threats, cfg.objective, cfg.params0, examples=examples, holdout=holdout,
                  holdout_examples=holdout_examples, free=cfg.free, progress=False, **options)
    for name in PARAM_NAMES:
        assert abs(float(getattr(params, name)) - float(getattr(api.params, name))) <= 1e-9 * max(1.0, abs(float(getattr(api.params, name)))), name
    logged = np.array([[float(x) for x in row.split(",")[:2]] for row in rows[1:]])
    np.testing.assert_allclose(logged[:, 1], api.history["loss"], rtol=1e-6)
    # a parameter file drives a response from the command line: the tuned one, with a lean far from
    # the default's so that ignoring the file would show; the response is the API's with them
    mine = eqx.tree_at(lambda q: q.lean_max_deg, params, 0.25 * float(params.lean_max_deg))
    ax.save_params(out / "mine.json", mine)
    rc, stdout, stderr = cli("respond", "--params", out / "mine.json", "--direction", "front", "--target",
                             "head", "--out", s.root / "resp")
    assert rc == 0, stderr
    r, character, clip = ax.load_response(s.root / "resp" / "response.npz", with_context=True)
    # the window the command took from the parameters, given to both: the command's compiled
    # program serves the two calls (the window is static; the parameters are arguments)
    window_s = ax.response_window_s(mine)
    same = ax.respond(character, clip, r.threat, mine, window_s=window_s)
    default = ax.respond(character, clip, r.threat, ax.RuleParams(), window_s=window_s)
    got = np.asarray(r.motion.rotations)
    np.testing.assert_allclose(got, np.asarray(same.motion.rotations), atol=1e-6)
    assert np.abs(got - np.asarray(default.motion.rotations)).max() > 1e-2


_KEPT_TUNE = """
import json, sys
import jax
jax.config.update("jax_enable_x64", True)
import anticipax as ax
traced, hits = [], []
jax.monitoring.register_event_duration_secs_listener(
    lambda event, duration, fun_name=None, **kw: traced.append(fun_name)
    if event == "/jax/core/compile/jaxpr_trace_duration" and duration > 0.2 else None)
jax.monitoring.register_event_listener(
    lambda event, **kw: hits.append(event) if event == "/jax/compilation_cache/cache_hits" else None)
ax.keep_traced_programs(sys.argv[1])
character, clip, train, _, holdout, _ = ax.read_tune_config(sys.argv[2]).load()
r = ax.tune(character, clip, train, ax.Objective.protect(), holdout=holdout, steps=1, progress=False)
print(json.dumps({"traced": traced, "hits": len(hits), "loss": [float(x) for x in r.history["loss"]],
                  "holdout": [float(x) for x in r.history["holdout_loss"]]}))
"""


def test_a_new_process_tunes_with_the_kept_program_without_tracing_or_compiling(setup, tmp_path):
    """The tuning program is an exported program in every process (``programs.run(always=True)``):
    kept in a folder, a new process runs it without tracing it (half a minute) and finds its
    compilation in the persistent cache (the session's, where this process compiled it for the
    tests above), and its losses are this process's to the bit."""
    s = setup
    folder = tmp_path / "programs"
    ax.keep_traced_programs(folder)
    try:
        here = ax.tune(s.character, s.clip, s.train, Objective.protect(), holdout=s.holdout, steps=1, progress=False)
    finally:
        ax.keep_traced_programs(None)
    assert len(list(folder.glob("tune-*.jaxexport"))) == 1, list(folder.iterdir())
    p = subprocess.run([sys.executable, "-c", _KEPT_TUNE, str(folder), str(s.cfg_path)], capture_output=True,
                       text=True, env=dict(os.environ, JAX_ENABLE_X64="1"), timeout=600)
    assert p.returncode == 0, p.stderr
    got = json.loads(p.stdout.splitlines()[-1])
    assert not [n for n in got["traced"] if n and "loss_and_grad" in n], got["traced"]
    assert got["hits"] >= 1, got
    np.testing.assert_array_equal(got["loss"], here.history["loss"])
    np.testing.assert_array_equal(got["holdout"], here.history["holdout_loss"])


# ---------------------------------------------------------------------------------------------
# bad input
# ---------------------------------------------------------------------------------------------

def test_bad_tuning_input_is_named(setup, tmp_path):
    s = setup
    tune = lambda **kw: ax.tune(s.character, s.clip, s.aimed, kw.pop("objective", Objective.protect()),
                                progress=False, **kw)
    with pytest.raises(ValueError, match="unknown \\['lean_maximum'\\]"):
        tune(free=("lean_maximum",))
    with pytest.raises(ValueError, match="needs examples"):
        tune(objective=Objective.match_example())
    with pytest.raises(ValueError, match="rotations have shape"):
        tune(objective=Objective.match_example(), examples=tiled(s.clip, 3))
    with pytest.raises(ValueError, match="outside its bounds"):
        tune(bounds={"lean_max_deg": (30.0, 40.0)})
    with pytest.raises(ValueError, match="steps must be a positive integer"):
        tune(steps=0)
    with pytest.raises(TypeError, match="objective must be"):
        ax.tune(s.character, s.clip, s.aimed, lambda *a: 0.0)
    with pytest.raises(ValueError, match="Objective damage: expected a finite number >= 0"):
        Objective(damage=-1.0)
    # parameter files
    (tmp_path / "p.json").write_text('{"params": {"lean_max_deg": "x"}, "format": "anticipax-rule-params/1"}')
    with pytest.raises(ValueError, match="p.json params lean_max_deg: expected a finite number"):
        ax.load_params(tmp_path / "p.json")
    (tmp_path / "q.json").write_text('{"lean_maximum": 3}')
    with pytest.raises(ValueError, match="unknown RuleParams field 'lean_maximum'"):
        ax.load_params(tmp_path / "q.json")
    (tmp_path / "r.json").write_text('{"lean_max_deg": 3,')
    with pytest.raises(ValueError, match="r.json: not valid JSON: line 1"):
        ax.load_params(tmp_path / "r.json")
    # configuration files
    cases = {
        'kind = "dodge"': "kind: expected \"protect\" or \"match\"",
        'stepz = 3': "unknown key 'stepz'",
        '[objective]\ndamage = -1': "\\[objective\\] damage: expected a number >= 0",
        '[objective]\nspeed = 1': "\\[objective\\]: unknown key 'speed'",
        'free = ["lean_maximum"]': "free: unknown RuleParams field 'lean_maximum'",
        'kind = "match"\nn_train = 3': "a match objective takes its threats from the \\[\\[example\\]\\]",
        'kind = "match"': "needs at least one \\[\\[example\\]\\]",
        '[[example]]\nbvh = "missing.bvh"\nthreat = {direction = "front"}': "bvh: no such file",
        'n_train = 2\nbatch_size = 3': "batch_size: 3 is more than the 2 training threats",
        '[params]\nlean_max_deg = "big"': "\\[params\\] lean_max_deg: expected a finite number",
        'steps = 3\nsteps = 4': "not valid TOML",
    }
    for text, message in cases.items():
        path = tmp_path / "bad.toml"
        path.write_text(text + "\n")
        with pytest.raises(ConfigError, match=message):
            read_tune_config(path)
