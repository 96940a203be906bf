"""A damped least-squares solver for small systems, and its implicit derivative.

:func:`solve` finds ``x`` with ``fn(context, args, x)[0] = 0`` (``m`` residuals in ``n``
unknowns) by Levenberg-Marquardt-damped Gauss-Newton steps, or, given an initial Jacobian, the
same damped steps with the Jacobian estimated by Broyden's secant updates (no derivatives in the
loop: about half the program). The whole search is one ``lax.while_loop``; under ``vmap`` every
element runs until the last one stops, and each reports its own steps.

Derivatives come by implicit differentiation at the solution, whatever the steps were: with
``r(args, x*) = 0``, ``dx* = -(dr/dx)^-1 (dr/dargs . dargs)``, and the auxiliary output (the pose
built at ``x``) changes with both. One linearisation of ``fn`` at the solution serves all three.
The rule is a JVP (:data:`DERIVATIVES` ``"jvp"``: forward and reverse mode) or a VJP (``"vjp"``:
reverse mode only): reverse mode through the JVP rule computes the Jacobian's ``n`` columns, and
the auxiliary output's, in the forward pass and transposes the linearisation in the backward one,
where the VJP rule only pulls ``1 + m`` cotangents back through one linearisation (the per-frame
balance's gradient program is a fifth smaller).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

__all__ = ["solve", "damped_least_squares", "DERIVATIVES"]

#: How :func:`solve`'s implicit derivative is defined: ``"jvp"`` (forward and reverse mode) or
#: ``"vjp"`` (reverse mode only, a smaller program).
DERIVATIVES = ("jvp", "vjp")


def damped_least_squares(fn, x0, aux0, tol, max_steps, m, J0=None):
    """Levenberg-Marquardt-damped Gauss-Newton on ``fn(x) -> (residuals (m,), aux)``.

    One linearisation per step, all of them inside one ``lax.while_loop`` (the start is the
    first candidate, so the residual graph appears once). With ``J0 (m, n)`` the Jacobian is not
    differentiated but estimated: it starts at ``J0`` and every candidate, kept or not, corrects
    it by Broyden's rank-one secant update. A candidate that does not lower the residual is
    rejected and the damping grows; an accepted one shrinks it. Steps are capped at a fifth of a
    metre. Stops when ``|r| <= tol``, when the damping blows up (no progress) or after
    ``max_steps`` steps. Returns ``(x, steps, aux)`` at the best point found; ``aux0`` (and
    ``x0``) stand where no candidate was finite.
    """
    dtype = x0.dtype
    n = x0.shape[-1]
    eye = jnp.eye(n, dtype=dtype)
    secant = J0 is not None

    def evaluate(x):
        if secant:
            r, aux = fn(x)
            return r, None, aux
        r, lin, aux = jax.linearize(fn, x, has_aux=True)
        return r, jax.vmap(lin, out_axes=-1)(eye), aux

    def cond(s):
        x, r, J, aux, x_try, mu, k = s
        return (k <= max_steps) & (jnp.linalg.norm(r) > tol) & (mu < 1e10)

    def body(s):
        x, r, J, aux, x_try, mu, k = s
        rn, Jn, auxn = evaluate(x_try)
        finite = jnp.all(jnp.isfinite(rn))
        if secant:  # the secant through the last base point and the candidate (none at the start)
            dx, dr = x_try - x, rn - r
            ss = jnp.sum(dx * dx)
            upd = jnp.outer(dr - J @ dx, dx) / jnp.maximum(ss, 1e-30)
            J = jnp.where((k > 0) & finite & (ss > 1e-24), J + upd, J)
            Jn = J
        else:
            Jn = jnp.where(jnp.isfinite(Jn), Jn, 0.0)  # a lost derivative stalls the step, not the solve
        accept = finite & (jnp.sum(rn * rn) < jnp.sum(r * r))
        pick = lambda a, b: jax.tree_util.tree_map(lambda u, v: jnp.where(accept, u, v), a, b)
        x, r, J, aux = pick((x_try, rn, Jn, auxn), (x, r, J, aux))
        mu = jnp.where(accept, jnp.maximum(mu * 0.1, 1e-12), mu * 10.0)
        JtJ = J.T @ J
        A = JtJ + mu * (jnp.diag(jnp.diag(JtJ)) + 1e-12 * eye)
        dx = -jnp.linalg.solve(A, J.T @ r)
        dx = dx * jnp.minimum(1.0, 0.2 / jnp.maximum(jnp.linalg.norm(dx), 1e-30))
        dx = jnp.where(jnp.all(jnp.isfinite(dx)), dx, 0.0)
        return x, r, J, aux, x + dx, mu, k + 1

    r_none = jnp.full((m,), 1e15, dtype)  # worse than any candidate
    J_start = jnp.zeros((m, n), dtype) if J0 is None else jnp.asarray(J0, dtype)
    init = (x0, r_none, J_start, aux0, x0, jnp.asarray(1e-5, dtype), jnp.asarray(0, jnp.int32))
    x, r, J, aux, x_try, mu, k = jax.lax.while_loop(cond, body, init)
    return x, jnp.maximum(k - 1, 0), aux


def solve(args, x0, *, fn, context, aux0, tol, max_steps, jacobian0=None, derivative="jvp"):
    """``(x, steps, aux)`` with ``fn(context, args, x) = (residuals (m,), aux)`` driven to zero from
    ``x0 (n,)`` (see the module docstring). ``args`` is differentiated (implicitly), ``x0`` and the
    keyword arguments are not: ``context`` (a pytree the residuals read), ``aux0`` (returned where no
    candidate was finite), the tolerance ``tol`` on ``|r|``, ``max_steps``, and ``jacobian0 (m,
    n)``: Broyden's secant steps from it, or None for Gauss-Newton. ``steps`` is a float (so
    that every output has a tangent). The keyword arguments carry no derivative: a tangent on them
    (an ``aux0`` computed from differentiated inputs) is dropped. ``derivative``: one of
    :data:`DERIVATIVES` (see the module docstring)."""
    nograd = lambda t: jax.tree_util.tree_map(lambda v: jax.lax.stop_gradient(v) if eqx.is_array(v) else v, t)
    if derivative == "vjp":
        return _solve_reverse(args, nograd(x0), fn, nograd(context), nograd(aux0), nograd(tol), max_steps,
                              nograd(jacobian0))
    if derivative != "jvp":
        raise ValueError(f"solve: derivative must be one of {', '.join(DERIVATIVES)}; got {derivative!r}")
    return _solve(args, x0, fn=fn, context=nograd(context), aux0=nograd(aux0), tol=nograd(tol), max_steps=max_steps,
                  jacobian0=nograd(jacobian0))


def _search(args, x0, fn, context, aux0, tol, max_steps, jacobian0):
    m = jax.eval_shape(lambda: fn(context, args, x0))[0].shape[-1]
    x, k, aux = damped_least_squares(lambda x: fn(context, args, x), x0, aux0, tol, max_steps, m, jacobian0)
    return x, k.astype(x.dtype), aux


@eqx.filter_custom_jvp
def _solve(args, x0, *, fn, context, aux0, tol, max_steps, jacobian0=None):
    return _search(args, x0, fn, context, aux0, tol, max_steps, jacobian0)


@_solve.def_jvp
def _solve_jvp(primals, tangents, *, fn, context, aux0, tol, max_steps, jacobian0=None):
    args, x0 = primals
    t_args, _ = tangents
    x, k, aux = _solve(args, x0, fn=fn, context=context, aux0=aux0, tol=tol, max_steps=max_steps, jacobian0=jacobian0)
    if t_args is None:
        t_args = jax.tree_util.tree_map(jnp.zeros_like, args)
    else:  # symbolic zeros (None) become zeros, flattened along the primal's structure
        t_args = jax.tree_util.tree_map(lambda p, t: jnp.zeros_like(p) if t is None else t, args, t_args)
    x = jax.lax.stop_gradient(x)
    # one linearisation of the residuals and the aux at the solution serves the Jacobian in x,
    # the residuals' change with the arguments, and the aux's change with both
    _, lin = jax.linearize(lambda a, xx: fn(context, a, xx), args, x)
    zero_args = jax.tree_util.tree_map(jnp.zeros_like, args)
    eye = jnp.eye(x.shape[-1], dtype=x.dtype)
    dr_x, daux_x = jax.vmap(lambda e: lin(zero_args, e))(eye)  # (n, m), (n, ...)
    dr_a, daux_a = lin(t_args, jnp.zeros_like(x))
    dx = -jnp.linalg.solve(dr_x.T, dr_a)
    d_aux = jax.tree_util.tree_map(lambda a, b: a + jnp.tensordot(dx, b, axes=1), daux_a, daux_x)
    return (x, k, aux), (dx, jnp.zeros_like(k), d_aux)


@eqx.filter_custom_vjp
def _solve_reverse(args, x0, fn, context, aux0, tol, max_steps, jacobian0):
    return _search(args, x0, fn, context, aux0, tol, max_steps, jacobian0)


@_solve_reverse.def_fwd
def _solve_reverse_fwd(perturbed, args, x0, fn, context, aux0, tol, max_steps, jacobian0):
    out = _search(args, x0, fn, context, aux0, tol, max_steps, jacobian0)
    return out, out[0]


@_solve_reverse.def_bwd
def _solve_reverse_bwd(x, cotangents, perturbed, args, x0, fn, context, aux0, tol, max_steps, jacobian0):
    """With ``x_bar`` and ``aux_bar`` the cotangents of the solution and the aux: ``args_bar =
    aux_bar . daux/dargs + lam . dr/dargs``, ``lam = -(dr/dx)^-T (x_bar + aux_bar . daux/dx)``;
    one pull-back through the linearisation at the solution, batched over ``aux_bar`` and the
    ``m`` residual directions, gives every term."""
    x_bar, _, aux_bar = cotangents
    (r, aux), pull = jax.vjp(lambda a, xx: fn(context, a, xx), args, x)
    m = r.shape[-1]
    zeros_aux = jax.tree_util.tree_map(jnp.zeros_like, aux)
    aux_bar = jax.tree_util.tree_map(lambda z, g: z if g is None else g, zeros_aux, aux_bar)
    x_bar = jnp.zeros_like(x) if x_bar is None else x_bar
    cot_r = jnp.concatenate([jnp.zeros((1, m), r.dtype), jnp.eye(m, dtype=r.dtype)])  # (1 + m, m)
    cot_aux = jax.tree_util.tree_map(lambda g, z: jnp.concatenate([g[None], jnp.broadcast_to(z, (m, *z.shape))]),
                                     aux_bar, zeros_aux)
    a_bar, xs_bar = jax.vmap(lambda cr, ca: pull((cr, ca)))(cot_r, cot_aux)
    dr_dx = xs_bar[1:]  # row i: e_i . dr/dx
    lam = -jnp.linalg.solve(dr_dx.T, x_bar + xs_bar[0])
    return jax.tree_util.tree_map(lambda g: g[0] + jnp.tensordot(lam, g[1:], axes=1), a_bar)
