"""The tuning gradient: the objective over N threats and its gradient with respect to every
RuleParams field, by reverse mode through the whole response (what ``anticipax.tune`` runs per
step), against the gradient by central differences (2 P + 1 evaluations of the same loss, the
forward program only: what a tool without derivatives would do), in the same process.

    python benchmarks/tune.py [--x64] [--batches 4,16]

The clip is humanoid3d's walk (as ``anticipax tune`` loads it for the default sampler), threats
drawn from the default sampler, the protect objective. For each batch: compile time of the
gradient program and of the forward program, the median time of one gradient each way, and the
ratio.
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(__file__))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--x64", action="store_true", help="float64 (default float32)")
    p.add_argument("--batches", default="4,16", help="threats per batch, comma-separated")
    args = p.parse_args()
    import jax

    jax.config.update("jax_enable_x64", args.x64)
    import jax.numpy as jnp
    import numpy as np

    import anticipax as ax
    from anticipax._src.io.clips import load_clip
    from anticipax._src.sampler import Sampler, draw
    from anticipax._src.tune import PARAM_NAMES, as_program_input
    from anticipax._src.tune.program import batch_loss_program
    from common import header, table, time_compiled

    print(header("tuning gradient: reverse mode against central differences"))
    sampler = Sampler(seed=0)
    window_s = ax.response_window_s() + 0.25
    character, clip = load_clip({"name": "walk"}, "benchmark", sampler.appear_s[1] + window_s + 0.5)
    objective = ax.Objective.protect()
    p0 = np.asarray([float(getattr(ax.RuleParams(), n)) for n in PARAM_NAMES])
    dtype = jnp.result_type(float)
    base, scale = jnp.asarray(p0, dtype), jnp.asarray(np.where(p0 != 0, np.abs(p0), 1.0), dtype)
    clip_in = as_program_input(clip)
    P = len(PARAM_NAMES)
    rows = []
    for n in (int(b) for b in args.batches.split(",")):
        threats = as_program_input(jax.jit(jax.vmap(lambda i: draw(sampler, character, clip, i)[0]))(jnp.arange(n)))
        tile = lambda x: jnp.broadcast_to(x, (n, *x.shape))
        examples = ax.Motion(tile(clip_in.root_positions), tile(clip_in.rotations), clip.frame_time_s)
        theta = jnp.zeros(P, dtype)
        grad_fn = batch_loss_program  # value, gradient and terms: one program
        c_grad, t_grad = time_compiled(grad_fn, theta, base, scale, character, clip_in, threats, examples, objective,
                                       window_s, repeats=5, min_time=0.5)

        def loss(th, base, scale, character, clip, threats, examples, objective):
            from anticipax._src.tune.program import params_from_vector as _params

            params = _params(base + scale * th)
            terms = jax.vmap(lambda t, e: objective.terms(character, clip, ax.respond(character, clip, t, params,
                                                                                    window_s=window_s), e))(threats, examples)
            return jnp.mean(terms @ objective.weights)

        fwd = jax.jit(loss)
        c_fwd, t_fwd = time_compiled(fwd, theta, base, scale, character, clip_in, threats, examples, objective,
                                     repeats=5, min_time=0.5)
        t_fd = (2 * P + 1) * t_fwd
        rows.append({"batch": n, "fields": P, "grad compile s": f"{c_grad:.1f}", "fwd compile s": f"{c_fwd:.1f}",
                     "reverse-mode gradient s": f"{t_grad:.3f}", "forward s": f"{t_fwd:.4f}",
                     "central-difference gradient s": f"{t_fd:.3f}", "speed-up": f"{t_fd / t_grad:.1f}x",
                     "steps/s": f"{1 / t_grad:.1f}"})
        print(table(rows[-1:], list(rows[-1])), flush=True)
    print()
    print(table(rows, list(rows[0])))


if __name__ == "__main__":
    main()
