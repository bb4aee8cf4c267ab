"""Damped Newton steps on a small dense system, with a line search of fixed work.

The variables are an array x (for the planner: control points (N, 3) m, at most 3N = 96 unknowns) of which a
boolean mask ``vm`` (x's shape) marks the entries that move; the others keep their values. One step:

- the Hessian H of ``fun`` over the flattened variables, by ``jax.hessian`` (size Hessian-vector products), or,
  for a function whose Hessian couples only rows of x at most ``band`` apart (a B-spline cost of local terms), by
  (2 band + 1) x (x's columns) products of colour-grouped rows (``banded_hessian``); the masked entries' rows and
  columns replaced by the identity and Tikhonov damping lambda = damping * max(1, max |diag H|) added on the
  variables;
- the direction d = -H^-1 g (one dense solve; zero where it is not finite);
- Armijo's condition J(x + alpha d) <= J(x) + 1e-4 alpha g.d + 16 ulp |J(x)| tried at the ``backtracks`` step
  sizes 1, 1/2, 1/4, ... *all at once* (``jax.vmap`` over the trial points), the largest one that meets it taken,
  none where none does. The line search therefore costs the same ``backtracks`` evaluations of ``fun`` in every
  call: under ``vmap`` no lane waits for another.

``differentiable`` polishes a plan's stationary point with these steps; ``bspline_optimizer``'s fixed-work back
end minimises with them (``fallback``: a non-descent Newton direction, where H is indefinite, is replaced by
steepest descent, scaled to at most a unit step).
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

__all__ = ["banded_hessian", "damped_hessian", "line_step", "masked_solve", "newton_step"]


def banded_hessian(fun: Callable[[jax.Array], jax.Array], x: jax.Array, band: int) -> jax.Array:
    """The Hessian (size, size) of ``fun`` at x (R, C), for a function whose Hessian couples only rows of x at most
    ``band`` apart (entries between rows further apart are taken as zero, not computed): rows of equal index mod
    2 band + 1 share a Hessian-vector product, (2 band + 1) C products in all (R C for the dense Hessian)."""
    rows, cols = x.shape
    period = 2 * band + 1
    colour = jnp.arange(rows) % period
    # probe (c, a): ones at the entries (i, a) with i = c mod period
    probes = (colour[None, None, :, None] == jnp.arange(period)[:, None, None, None]) & (
        jnp.arange(cols)[None, :, None, None] == jnp.arange(cols)[None, None, None, :])
    probes = probes.reshape(period * cols, rows, cols).astype(x.dtype)
    hv = jax.vmap(lambda v: jax.jvp(jax.grad(fun), (x,), (v,))[1])(probes).reshape(period, cols, rows, cols)
    # H[(i, b), (j, a)] = hv[j mod period, a, i, b] for |i - j| <= band: the one row of j's colour within reach
    near = jnp.abs(jnp.arange(rows)[:, None] - jnp.arange(rows)[None, :]) <= band  # (i, j)
    h = jnp.transpose(hv[colour], (2, 3, 0, 1)) * near[:, None, :, None]
    return h.reshape(rows * cols, rows * cols)


def damped_hessian(fun: Callable[[jax.Array], jax.Array], x: jax.Array, vm: jax.Array, damping: float,
                   band: int | None = None):
    """(H, vm_flat): the damped Hessian (size, size) of ``fun`` at x over the entries where ``vm`` (x's shape)
    holds, the identity on the others; and ``vm`` flattened (size,). ``band``: x is (R, C) and the Hessian
    couples only rows at most this far apart (``banded_hessian``); None: dense."""
    size = x.size
    vm = vm.reshape(size)
    if band is None:
        h = jax.hessian(lambda z: fun(z.reshape(x.shape)))(x.reshape(size))
    else:
        h = banded_hessian(fun, x, band)
    h = jnp.where(vm[:, None] & vm[None, :], h, 0.0)
    lam = damping * jnp.maximum(1.0, jnp.max(jnp.abs(jnp.diag(h))))
    return h + jnp.diag(jnp.where(vm, lam, 1.0)), vm


def masked_solve(h: jax.Array, vm: jax.Array, r: jax.Array) -> jax.Array:
    """h^-1 r (size,) on the variables ``vm`` (size,), zero elsewhere; zero where the solve is not finite."""
    v = jnp.where(vm, jnp.linalg.solve(h, jnp.where(vm, r, 0.0)), 0.0)
    return jnp.where(jnp.all(jnp.isfinite(v)), v, 0.0)


def line_step(fun, x: jax.Array, d: jax.Array, value: jax.Array, slope: jax.Array, backtracks: int) -> jax.Array:
    """x + alpha d for the first alpha of 1, 1/2, ... (``backtracks`` of them) meeting Armijo's condition
    J(x + alpha d) <= J(x) + 1e-4 alpha slope + 16 ulp |J(x)|; x where none does (all trial costs are computed at
    once)."""
    alphas = 0.5 ** jnp.arange(backtracks, dtype=x.dtype)
    trial = jax.vmap(fun)(x[None] + alphas.reshape((backtracks,) + (1,) * x.ndim) * d[None])
    # Slack of a few ulps of J: at the minimum a step that changes J only by rounding is still taken.
    slack = 16 * jnp.finfo(x.dtype).eps * jnp.abs(value)
    ok = jnp.isfinite(trial) & (trial <= value + 1e-4 * alphas * slope + slack)
    alpha = jnp.where(jnp.any(ok), alphas[jnp.argmax(ok)], 0.0)
    return x + alpha * d


def newton_step(fun, x: jax.Array, vm: jax.Array, damping: float, backtracks: int, fallback: bool = False,
                band: int | None = None) -> jax.Array:
    """One damped Newton step on ``fun`` from x over the entries ``vm`` (module doc; ``band`` as
    ``damped_hessian``'s); x itself where the direction is not a descent direction (``fallback``: then steepest
    descent -g / max(1, |g|) instead)."""
    value, g = jax.value_and_grad(fun)(x)
    g = jnp.where(vm, g, 0.0)
    h, vm_flat = damped_hessian(fun, x, vm, damping, band)
    d = -masked_solve(h, vm_flat, g.reshape(-1)).reshape(x.shape)
    slope = jnp.sum(g * d)
    if fallback:
        d = jnp.where(slope < 0, d, -g / jnp.maximum(1.0, jnp.sqrt(jnp.sum(g**2))))
        slope = jnp.sum(g * d)
    x_new = line_step(fun, x, d, value, jnp.minimum(slope, 0.0), backtracks)
    return jnp.where(slope < 0, x_new, x)
