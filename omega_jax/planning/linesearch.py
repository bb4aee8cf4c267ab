"""optax's zoom line search with one cost evaluation per iteration, under ``vmap`` too.

``optax.scale_by_zoom_linesearch`` runs each iteration as a ``lax.cond`` between its two phases (search for an
interval, Nocedal and Wright's Algorithm 3.5; zoom into it, Algorithm 3.6), and each phase evaluates the cost.
Under ``vmap`` the condition is batched, the cond becomes a select, and every lane evaluates the cost in both
phases at every iteration. Here each iteration first computes the step size that the lane's phase is about to
try (``trial_stepsize``: the interval search's guess or enlarged step, or the zoom's interpolation), evaluates the
cost there once, and hands that value to optax's own iteration (``zoom_linesearch``'s step function), so the
accepted steps, values and bookkeeping are optax's: only the evaluations differ in number.

It reads optax's zoom state and uses two of its private helpers (``optax._src.linesearch``: ``zoom_linesearch``,
``_cubicmin``, ``_quadmin``); tests/planning/test_linesearch.py checks the steps against ``optax.scale_by_zoom_linesearch``
for the pinned optax.
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
import optax
from optax._src import linesearch as _optax_linesearch

__all__ = ["scale_by_zoom_linesearch", "trial_stepsize"]


def trial_stepsize(state: Any, increase_factor: float) -> jax.Array:
    """The step size at which optax's zoom iteration will evaluate the cost from ``state`` (a
    ``ZoomLinesearchState``): while no interval is found, the initial guess, then ``increase_factor`` times the
    last step; in the zoom, the cubic interpolation's minimiser if well inside the interval, else the
    quadratic's, else the bisection (the same expressions as optax's, so the same floats)."""
    search = jnp.where(state.count == 0, state.stepsize_guess, increase_factor * state.stepsize)
    low, high = state.low, state.high
    delta = jnp.abs(high - low)
    left, right = jnp.minimum(high, low), jnp.maximum(high, low)
    cubic = _optax_linesearch._cubicmin(low, state.value_low, state.slope_low, high, state.value_high,
                                        state.cubic_ref, state.value_cubic_ref)  # fmt: skip
    use_cubic = (cubic > left + 0.2 * delta) & (cubic < right - 0.2 * delta)
    quad = _optax_linesearch._quadmin(low, state.value_low, state.slope_low, high, state.value_high)
    use_quad = ~use_cubic & (quad > left + 0.1 * delta) & (quad < right - 0.1 * delta)
    middle = jnp.where(use_cubic, cubic, state.cubic_ref)
    middle = jnp.where(use_quad, quad, middle)
    middle = jnp.where(~use_cubic & ~use_quad, (low + high) / 2.0, middle)
    return jnp.where(state.interval_found, middle, search)


def scale_by_zoom_linesearch(
    max_linesearch_steps: int,
    *,
    initial_guess_strategy: str = "keep",
    increase_factor: float = 2.0,
    slope_rtol: float = 1e-4,
    curv_rtol: float = 0.9,
    approx_dec_rtol: float | None = 1e-6,
    stepsize_precision: float = 1e-5,
) -> optax.GradientTransformationExtraArgs:
    """``optax.scale_by_zoom_linesearch`` (no maximal step size, tolerance 0: its defaults) with one evaluation
    of ``value_fn`` per iteration. Same state (``optax.ScaleByZoomLinesearchState``: learning_rate, value, grad,
    info) and update signature ``update(updates, state, params, *, value, grad, value_fn)``; ``value_fn`` takes
    the parameters only."""
    init_ls, step_ls, cond_ls = _optax_linesearch.zoom_linesearch(
        max_linesearch_steps=max_linesearch_steps, max_stepsize=None, tol=0.0, increase_factor=increase_factor,
        slope_rtol=slope_rtol, curv_rtol=curv_rtol, approx_dec_rtol=approx_dec_rtol,
        interval_threshold=stepsize_precision,
    )  # fmt: skip
    reference = optax.scale_by_zoom_linesearch(max_linesearch_steps, initial_guess_strategy=initial_guess_strategy)

    def step(state, value_and_grad_fn: Callable):
        trial = optax.tree.add_scale(state.params, trial_stepsize(state, increase_factor), state.updates)
        evaluated = value_and_grad_fn(trial)
        # Both phases' updates run under vmap; each gets this one evaluation, which is the right one for the
        # phase the lane is in (the other phase's result is discarded by the select).
        return step_ls(state, value_and_grad_fn=lambda *_, **__: evaluated, fn_kwargs={})

    def update_fn(updates, state, params, *, value, grad, value_fn, **extra_args):
        if extra_args:
            raise TypeError(f"scale_by_zoom_linesearch.update: unexpected arguments {sorted(extra_args)}; "
                            "value_fn takes the parameters only")  # fmt: skip
        value_and_grad_fn = jax.value_and_grad(value_fn)
        start = init_ls(updates, params, value=value, grad=grad, prev_stepsize=state.learning_rate,
                        initial_guess_strategy=initial_guess_strategy)  # fmt: skip
        final = jax.lax.while_loop(cond_ls, lambda s: step(s, value_and_grad_fn), start)
        info = _optax_linesearch.ZoomLinesearchInfo(
            num_linesearch_steps=final.count, decrease_error=final.decrease_error, curvature_error=final.curvature_error
        )
        new_state = optax.ScaleByZoomLinesearchState(
            learning_rate=final.stepsize, value=final.value, grad=final.grad, info=info
        )
        return optax.tree.scale(final.stepsize, updates), optax.tree.cast_like(new_state, other_tree=state)

    return optax.GradientTransformationExtraArgs(reference.init, update_fn)
