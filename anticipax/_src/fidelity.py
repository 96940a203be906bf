"""How faithful a response is to a humanlike one, measured from its motion alone (numpy, outside
the programs): single-frame spikes, joint limits, feet flat on the clip's floor through the hold,
the head off the threat's line, skate. The measures are independent of how the response was
made (they read the motion, the clip and the threat), so tests and ``benchmarks/fidelity.py``
judge responses with them.

Definitions (the any-rig issue's):

- a **spike** is a joint turning faster than ``12 rad/s`` in a frame while turning more than 3
  times the median of its 3 frames on either side, outside the startle's own frames (from the
  appearance to 0.1 s after the startle pose), and not in the clip at the same frame (from the
  end of the return, the clip as the response resumes it, :func:`~anticipax._src.respond.resumed_clip`);
- the feet are **flat** in a frame when every sole point of both feet (heel and toe corners) is
  within ``flat_tol_m`` of the clip's floor (its lowest sole point over the whole clip);
- the head **leaves the threat's line** when, at contact, its distance from the line of the
  threat's path is larger by more than 1 cm than the head's of the character that does not react
  (the clip halted where the response halts it).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from .kinematics import fk, foot_contact_points
from .limits import max_limit_excess, with_clip_range
from .motion import halt
from .respond import resumed_clip
from .threat import threat_position
from .rig import needs_roles

__all__ = ["angular_speeds", "spikes", "fidelity", "SPIKE_SPEED_RPS", "SPIKE_RATIO", "FLAT_TOL_M"]

SPIKE_SPEED_RPS = 12.0
SPIKE_RATIO = 3.0
SPIKE_HALF_WINDOW = 3
FLAT_TOL_M = 0.015
STARTLE_MARGIN_S = 0.1


def angular_speeds(rotations, dt: float) -> np.ndarray:
    """Each joint's angular speed ``(T-1, J)`` rad/s between consecutive frames of local
    rotations ``(T, J, 4)`` (wxyz)."""
    q = np.asarray(rotations, np.float64)
    a, b = q[:-1], q[1:]
    dot = np.abs(np.sum(a * b, axis=-1))
    return 2.0 * np.arccos(np.clip(dot, -1.0, 1.0)) / dt


def spikes(speeds: np.ndarray) -> np.ndarray:
    """Where a joint turns faster than :data:`SPIKE_SPEED_RPS` while more than
    :data:`SPIKE_RATIO` times the median of its :data:`SPIKE_HALF_WINDOW` frames on either side:
    a bool mask like ``speeds (T-1, J)``."""
    n, h = speeds.shape[0], SPIKE_HALF_WINDOW
    out = np.zeros(speeds.shape, bool)
    for t in range(n):
        around = np.concatenate([speeds[max(0, t - h):t], speeds[t + 1:t + 1 + h]], axis=0)
        if len(around) == 0:
            continue
        med = np.median(around, axis=0)
        out[t] = (speeds[t] > SPIKE_SPEED_RPS) & (speeds[t] > SPIKE_RATIO * med)
    return out


@functools.cache
def _programs():
    soles = jax.jit(foot_contact_points)
    joints = jax.jit(fk)
    excess = jax.jit(jax.vmap(max_limit_excess, in_axes=(None, 0, 0)))
    return soles, joints, excess


@needs_roles
def fidelity(character, clip, response, flat_tol_m: float = FLAT_TOL_M) -> dict:
    """The measures of one response (not a batch) of ``character`` playing ``clip``: a dict of
    ``spikes`` (count outside the startle and the clip's own), ``spike_joints`` (their names),
    ``spikes_by_phase`` (``approach``: from the appearance to the sustained pose, outside the
    startle's frames; ``hold``; ``return``, and ``return_legs``: the return's in the thighs, shins
    and feet; ``arms``: those in the upper arms and forearms, in any phase outside the startle),
    ``pelvis_drop_m`` (the largest drop of the pelvis below the clip's height in the window),
    ``peak_speed_ratio`` (the response's fastest joint over the clip's fastest, in the window),
    ``limit_excess_rad`` (the final motion's largest excursion past the limits widened by the clip's
    range of motion and its own pose at that frame), ``skate_cm``, ``flat_fraction`` (of the hold's frames with both feet
    flat), ``flat`` (every hold frame flat), ``head_off_line_m`` (at contact, the response's
    distance from the threat's line less the clip's), ``block_error_m`` (the blocking hands'
    largest), ``converged`` and ``active``."""
    tl, m = response.timeline, response.metrics
    dt = float(clip.frame_time_s)
    active = bool(tl.active)
    rot, clip_rot = np.asarray(response.motion.rotations), np.asarray(clip.rotations)
    i0 = int(response.window_start)
    W = int(np.shape(response.frame_times_s)[0])
    # the clip as the response plays it: resumed behind its clock from the end of the return.
    # Its speeds and spikes are the clip's own before the end and the resumed clip's after, each
    # taken on a continuous clip (the seam between the two, at the end, is no motion of the clip's)
    resumed = np.asarray(resumed_clip(clip, response.resume_delay_s, response.root_shift_m).rotations, clip_rot.dtype)
    w = angular_speeds(rot, dt)
    t = np.arange(w.shape[0]) * dt  # frame t turns between t and t + dt
    later = (t >= float(tl.end_s))[:, None]
    w_raw, w_res = angular_speeds(clip_rot, dt), angular_speeds(resumed, dt)
    w_clip = np.where(later, w_res, w_raw)
    s = spikes(w) & ~np.where(later, spikes(w_res), spikes(w_raw))
    in_startle = (t + dt >= float(tl.appear_s)) & (t <= float(tl.startle_s) + STARTLE_MARGIN_S)
    if bool(tl.startle_on):
        s[in_startle] = False
    win = slice(i0, i0 + W - 1)
    peak = float(w[win].max()) / max(float(w_clip[win].max()), 1e-9)
    # the feet through the hold: from the sustained pose to the release
    soles_fn, fk_fn, excess_fn = _programs()
    soles = np.asarray(soles_fn(character, response.motion))
    clip_soles = np.asarray(soles_fn(character, clip))
    floor = float(clip_soles[..., 1].min())
    times = np.arange(rot.shape[0]) * dt
    hold = (times >= float(tl.sustain_s)) & (times <= float(tl.release_s))
    flat = np.all(np.abs(soles[..., 1] - floor) <= flat_tol_m, axis=(-1, -2))
    flat_fraction = float(flat[hold].mean()) if hold.any() else 1.0
    # the head off the threat's line at contact
    kc = int(np.argmin(np.abs(times - float(tl.contact_s))))
    head = character.rig.head
    p_r = np.asarray(fk_fn(character, response.motion))[kc, head]
    # against the character that does not react: the clip halted as the response halts it
    still = halt(character, clip, tl.appear_s, response.params.plant_lookahead_s)
    p_c = np.asarray(fk_fn(character, still))[kc, head]
    th = response.threat
    c0 = np.asarray(threat_position(th, tl.contact_s), np.float64)
    c1 = np.asarray(threat_position(th, tl.contact_s + 1e-2), np.float64)
    d = (c1 - c0) / max(np.linalg.norm(c1 - c0), 1e-12)
    off = lambda x: float(np.linalg.norm((x - c0) - d * ((x - c0) @ d)))
    blocking = np.asarray(m.block_weight) >= 0.5
    names = character.skeleton.names
    # spikes by phase: the startle's own frames and the approach (to the sustained pose), the hold
    # and the return; the return's in the legs apart (the steps back to the clip)
    def mask(*groups):  # the rig's joints of these roles (-1: a role the rig lacks)
        out = np.zeros(s.shape[1], bool)
        out[[j for group in groups for j in group if j >= 0]] = True
        return out

    rig = character.rig
    legs, arms = mask(rig.thighs, rig.shins, rig.feet), mask(rig.upper_arms, rig.forearms)
    phase = lambda a, b: (t + dt > float(a)) & (t < float(b))
    ret = phase(tl.release_s, tl.end_s)
    by_phase = {"approach": int(s[phase(tl.appear_s, tl.sustain_s)].sum()),
                "hold": int(s[phase(tl.sustain_s, tl.release_s)].sum()), "return": int(s[ret].sum()),
                "return_legs": int(s[ret][:, legs].sum()), "arms": int(s[:, arms].sum())}
    # the pelvis below the clip's (its height only: the response may stand elsewhere on the ground)
    pelvis = rig.pelvis
    drop = np.asarray(fk_fn(character, clip))[i0:i0 + W, pelvis, 1] - np.asarray(fk_fn(character, response.motion))[
        i0:i0 + W, pelvis, 1]
    # the final motion against the limits widened by the clip's own pose at each frame
    widened = with_clip_range(character, jnp.asarray(clip.rotations))
    excess = float(np.max(np.asarray(excess_fn(widened, response.motion.rotations, clip.rotations))[i0:i0 + W]))
    return {"active": active, "spikes": int(s.sum()), "spike_joints": sorted({names[j] for j in np.nonzero(s)[1]}),
            "spikes_by_phase": by_phase, "pelvis_drop_m": float(drop.max()),
            "peak_speed_ratio": peak, "limit_excess_rad": excess,
            "skate_cm": float(m.foot_skate_cm), "flat_fraction": flat_fraction, "flat": flat_fraction >= 1.0,
            "head_off_line_m": off(p_r) - off(p_c),
            "block_error_m": float(np.max(np.where(blocking, np.asarray(m.block_error_m), 0.0))),
            "converged": float(m.converged_fraction)}
