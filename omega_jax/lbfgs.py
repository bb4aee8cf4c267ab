"""L-BFGS with optax's zoom line search, stepped one cost evaluation at a time.

``optax.lbfgs`` runs its line search (a while loop of cost evaluations) inside every update. In a batch (vmap,
or the planner's lane pool) every lane of an update then waits for the lane whose search is longest: the
planner's lanes needed 1.5 evaluations per iteration on average, but a batch of 256 ran 7.2 per iteration.
Here the minimiser is a state machine driven from outside: ``ask`` gives the point at which the cost is needed
next (the iterate itself when its value is not known yet, else the running line search's trial), ``tell`` takes
the value and gradient there. A batched loop of ask, evaluate, tell advances every lane by one evaluation per
step, whatever the others are doing; the caller decides when a lane starts its next line search
(``start_search``), so it can stop or restart between iterations.

The directions are ``optax.scale_by_lbfgs``'s, the line search's bookkeeping is optax's zoom (Nocedal and
Wright's Algorithms 3.5 and 3.6: the step function of ``optax._src.linesearch.zoom_linesearch``), and the trial
step sizes use optax's private interpolants (``_cubicmin``, ``_quadmin``) in optax's expressions, so the iterates
equal ``optax.lbfgs``'s with ``optax.scale_by_zoom_linesearch(..., initial_guess_strategy="one")`` to the bit
(tests/test_lbfgs.py checks that for the pinned optax).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import optax
from optax._src import linesearch as _optax_linesearch

__all__ = ["LBFGS", "LBFGSState", "trial_stepsize"]


@flax.struct.dataclass
class LBFGSState:
    """x (n,) the iterate; value, grad: the cost and its gradient at x (value inf until told); memory: optax's
    ``ScaleByLBFGSState``; search: the running line search (optax's ``ZoomLinesearchState``: its direction is
    ``search.updates``); searching: whether a search runs (the next evaluation is its trial)."""

    x: jax.Array
    value: jax.Array
    grad: jax.Array
    memory: Any
    search: Any
    searching: jax.Array


def trial_stepsize(search: Any, increase_factor: float) -> jax.Array:
    """The step size at which optax's zoom iteration evaluates the cost next from ``search`` (a
    ``ZoomLinesearchState``): while no interval is found, the initial guess, then ``increase_factor`` times the
    last step; in the zoom, the cubic interpolation's minimiser if well inside the interval, else the
    quadratic's, else the bisection (the same expressions as optax's, so the same floats)."""
    s = search
    grow = jnp.where(s.count == 0, s.stepsize_guess, increase_factor * s.stepsize)
    low, high = s.low, s.high
    delta = jnp.abs(high - low)
    left, right = jnp.minimum(high, low), jnp.maximum(high, low)
    cubic = _optax_linesearch._cubicmin(low, s.value_low, s.slope_low, high, s.value_high, s.cubic_ref, s.value_cubic_ref)
    use_cubic = (cubic > left + 0.2 * delta) & (cubic < right - 0.2 * delta)
    quad = _optax_linesearch._quadmin(low, s.value_low, s.slope_low, high, s.value_high)
    use_quad = ~use_cubic & (quad > left + 0.1 * delta) & (quad < right - 0.1 * delta)
    middle = jnp.where(use_cubic, cubic, s.cubic_ref)
    middle = jnp.where(use_quad, quad, middle)
    middle = jnp.where(~use_cubic & ~use_quad, (low + high) / 2.0, middle)
    return jnp.where(s.interval_found, middle, grow)


@dataclasses.dataclass(frozen=True)
class LBFGS:
    """L-BFGS over a flat parameter vector, one cost evaluation per ``tell``.

    memory_size: pairs kept (optax's ``memory_size``); linesearch_steps: evaluations per line search at most
    (optax's ``max_linesearch_steps``); the rest are optax's zoom parameters with its defaults (no maximal step
    size, tolerance 0; the first trial of every search is step size 1).
    """

    memory_size: int = 10
    linesearch_steps: int = 20
    increase_factor: float = 2.0
    slope_rtol: float = 1e-4
    curv_rtol: float = 0.9
    approx_dec_rtol: float | None = 1e-6
    stepsize_precision: float = 1e-5

    def _zoom(self):
        return _optax_linesearch.zoom_linesearch(
            max_linesearch_steps=self.linesearch_steps, max_stepsize=None, tol=0.0,
            increase_factor=self.increase_factor, slope_rtol=self.slope_rtol, curv_rtol=self.curv_rtol,
            approx_dec_rtol=self.approx_dec_rtol, interval_threshold=self.stepsize_precision,
        )  # fmt: skip

    def _start(self, direction, x, value, grad):
        return self._zoom()[0](direction, x, value=value, grad=grad, initial_guess_strategy="one")

    def init(self, x: jax.Array) -> LBFGSState:
        """A fresh minimisation from x (n,): empty memory, value unknown (the first ``ask`` is x itself)."""
        grad = jnp.zeros_like(x)
        value = jnp.asarray(jnp.inf, x.dtype)
        return LBFGSState(x=x, value=value, grad=grad, memory=optax.scale_by_lbfgs(self.memory_size).init(x),
                          search=self._start(grad, x, value, grad), searching=jnp.asarray(False))  # fmt: skip

    def ask(self, state: LBFGSState) -> jax.Array:
        """The point (n,) whose cost and gradient the next ``tell`` takes."""
        step = trial_stepsize(state.search, self.increase_factor)
        return jnp.where(state.searching, optax.tree.add_scale(state.x, step, state.search.updates), state.x)

    def tell(self, state: LBFGSState, value: jax.Array, grad: jax.Array) -> tuple[LBFGSState, jax.Array]:
        """(state, moved): value and grad (n,) are the cost at ``ask(state)``. Without a running search they
        are x's; with one, the search takes a step, and when it ends x moves to the accepted point (whose value
        and gradient the search has): ``moved``. In both cases x's value and gradient are then known, and the
        caller may ``start_search`` (a search that has not ended leaves ``searching`` set)."""
        _, step_fn, cond_fn = self._zoom()
        search = step_fn(state.search, value_and_grad_fn=lambda *_, **__: (value, grad), fn_kwargs={})
        ended = state.searching & ~cond_fn(search)
        moved_x = optax.apply_updates(state.x, optax.tree.scale(search.stepsize, search.updates))
        x, value, grad = jax.tree.map(
            lambda a, b, c: jnp.where(ended, a, jnp.where(state.searching, b, c)),
            (moved_x, search.value, search.grad), (state.x, state.value, state.grad), (state.x, value, grad),
        )  # fmt: skip
        search = jax.tree.map(lambda a, b: jnp.where(state.searching, a, b), search, state.search)
        return state.replace(x=x, value=value, grad=grad, search=search, searching=state.searching & ~ended), ended

    def start_search(self, state: LBFGSState) -> LBFGSState:
        """The next iteration: optax's L-BFGS direction at x (its memory updated with x and its gradient, which
        must be known) and a line search along it."""
        direction, memory = optax.scale_by_lbfgs(self.memory_size).update(state.grad, state.memory, state.x)
        direction = -direction
        return state.replace(memory=memory, search=self._start(direction, state.x, state.value, state.grad),
                             searching=jnp.asarray(True))  # fmt: skip
