"""Batches of threats and parameters: built three ways (arrays with shared scalars,
``Threat.stack``, ``Threat.batch``) they give, through ``jax.vmap(respond)``, the responses of
single calls; a mis-shaped field is named before any tracing."""

import equinox as eqx
import jax
import numpy as np
import pytest

import anticipax as ax


@pytest.fixture(scope="module")
def eight(default_character):
    character, clip = default_character
    clip = ax.cycle(clip, 3.0)
    singles = [ax.aimed_threat(character, clip, direction=float(a), target="chest", speed_mps=8.0, radius_m=0.12,
                               mass_kg=0.6, appear_time_s=0.4) for a in np.linspace(-180, 135, 8)]
    return character, clip, singles


def test_three_ways_to_batch_give_the_single_responses(eight):
    character, clip, singles = eight
    P = np.stack([np.asarray(t.position_m) for t in singles])
    V = np.stack([np.asarray(t.velocity_mps) for t in singles])
    shared = ax.Threat(P, V, 0.12, 0.6, 0.4)  # scalars shared by the batch
    stacked = ax.Threat.stack(singles)
    built = ax.Threat.batch(position=P, velocity=V, radius=0.12, mass=0.6, appear_time=0.4)
    for b in (shared, built):
        for f in ("position_m", "velocity_mps", "radius_m", "mass_kg", "appear_time_s", "gravity"):
            np.testing.assert_array_equal(np.asarray(getattr(b, f)), np.asarray(getattr(stacked, f)), err_msg=f)
    run = eqx.filter_jit(jax.vmap(ax.respond, in_axes=(None, None, 0)))
    outs = [run(character, clip, b) for b in (shared, stacked, built)]
    for o in outs[1:]:  # the same inputs: the same program, the same bits
        np.testing.assert_array_equal(np.asarray(o.motion.rotations), np.asarray(outs[0].motion.rotations))
    rot = np.asarray(outs[0].motion.rotations)
    assert np.asarray(outs[0].timeline.active).all()
    for i, t in enumerate(singles):
        one = ax.respond(character, clip, t)
        # a batched program rounds differently from a single one, and a frame's balance search may
        # then stop a step earlier or later inside its 0.1 mm tolerance: 1e-4 rad (0.1 mm on a 1 m lever)
        np.testing.assert_allclose(rot[i], np.asarray(one.motion.rotations), atol=1e-4, err_msg=f"threat {i}")


def test_a_misshaped_field_is_named():
    P, V = np.zeros((8, 3)) + [0.0, 1.0, 3.0], np.zeros((8, 3)) + [0.0, 0.0, -8.0]
    with pytest.raises(ValueError, match=r"^Threat radius: batch shape \(5,\) does not fit the others' \(8,\)"):
        ax.Threat.batch(position=P, velocity=V, radius=np.full(5, 0.1))
    with pytest.raises(ValueError, match=r"^Threat velocity must have 3 numbers in its last axis"):
        ax.Threat(P, np.zeros((8, 2)), 0.1, 0.5, 0.3)
    with pytest.raises(ValueError) as e:
        ax.Threat(P, V[:7], 0.1, 0.5, 0.3)
    assert "\n" not in str(e.value) and "velocity" in str(e.value)


def test_parameter_batches():
    b = ax.RuleParams.batch(hold_s=[0.1, 0.2, 0.3])
    assert np.asarray(b.hold_s).tolist() == pytest.approx([0.1, 0.2, 0.3])
    assert np.asarray(b.lean_gain).shape == (3,) and np.all(np.asarray(b.lean_gain) == ax.RuleParams().lean_gain)
    s = ax.RuleParams.stack([ax.RuleParams(), ax.RuleParams(hold_s=0.3)])
    assert np.asarray(s.hold_s).tolist() == pytest.approx([float(ax.RuleParams().hold_s), 0.3])
    with pytest.raises(ValueError, match="return_s must be a 1-D array of 3 values"):
        ax.RuleParams.batch(hold_s=[0.1, 0.2, 0.3], return_s=[0.5, 0.6])
    with pytest.raises(ValueError, match="unknown fields"):
        ax.RuleParams.batch(hold=[0.1])
