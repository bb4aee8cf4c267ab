"""omega_jax.lbfgs against optax.lbfgs with optax's zoom line search: the same iterates, one evaluation per step.

In float64: the two programs fuse their arithmetic differently (1 ulp apart in float32 from the third iterate
on), so the iterates are compared to 1e-8 over 40 iterations of Rosenbrock; the line searches' evaluation
counts, which any difference in the steps' logic changes, exactly.
"""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from optax._src import linesearch as optax_linesearch

from omega_jax.lbfgs import LBFGS, trial_stepsize

DIM, MEMORY, ITERATIONS, STEPS = 6, 8, 40, 600


def rosenbrock(x):
    return jnp.sum(100.0 * (x[1:] - x[:-1] ** 2) ** 2 + (1.0 - x[:-1]) ** 2)


def optax_lbfgs(fun, x0, linesearch_steps):
    """``ITERATIONS`` updates of optax.lbfgs from x0 (the value and gradient reused from the line search, as
    optax's docs do it): the iterates (ITERATIONS, dim) and each update's number of line-search evaluations."""
    tx = optax.lbfgs(memory_size=MEMORY, linesearch=optax.scale_by_zoom_linesearch(
        linesearch_steps, initial_guess_strategy="one"))  # fmt: skip

    value_and_grad = optax.value_and_grad_from_state(fun)

    def body(carry, _):
        x, state = carry
        value, grad = value_and_grad(x, state=state)
        updates, state = tx.update(grad, state, x, value=value, grad=grad, value_fn=fun)
        x = optax.apply_updates(x, updates)
        return (x, state), (x, optax.tree.get(state, "num_linesearch_steps"))

    return jax.lax.scan(body, (x0, tx.init(x0)), None, length=ITERATIONS)[1]


def stepwise(fun, x0, linesearch_steps):
    """``STEPS`` rounds of ask, evaluate, tell (a new search whenever none runs): per step whether x moved, x,
    and the search's evaluation count."""
    solver = LBFGS(memory_size=MEMORY, linesearch_steps=linesearch_steps)

    def body(state, _):
        value, grad = jax.value_and_grad(fun)(solver.ask(state))
        state, moved = solver.tell(state, value, grad)
        out = (moved, state.x, state.search.count)
        return jax.lax.cond(state.searching, lambda s: s, solver.start_search, state), out

    return jax.lax.scan(body, solver.init(x0), None, length=STEPS)[1]


def moves(moved, xs, counts):
    """The first ITERATIONS iterates, their evaluation counts and the steps at which they arrived."""
    steps = np.flatnonzero(np.asarray(moved))[:ITERATIONS]
    assert len(steps) == ITERATIONS
    return np.asarray(xs)[steps], np.asarray(counts)[steps], steps


@pytest.fixture(autouse=True)
def float64():
    with jax.enable_x64(True):
        yield


@pytest.fixture
def starts(float64):
    return jnp.asarray(np.random.default_rng(0).uniform(-2.0, 2.0, (4, DIM)), jnp.float64)


def assert_close(xs, ref_xs):
    np.testing.assert_allclose(xs, ref_xs, rtol=0.0, atol=1e-8)


@pytest.mark.parametrize("linesearch_steps", [12, 3])
def test_same_iterates_and_counts_as_optax_one_by_one(starts, linesearch_steps):
    most = 0
    for x0 in starts:
        xs, counts, _ = moves(*jax.jit(lambda x: stepwise(rosenbrock, x, linesearch_steps))(x0))
        ref_xs, ref_counts = jax.jit(lambda x: optax_lbfgs(rosenbrock, x, linesearch_steps))(x0)
        np.testing.assert_array_equal(counts, ref_counts)
        assert_close(xs, ref_xs)
        most = max(most, int(ref_counts.max()))
    assert most > 2  # the zoom phase ran, not only the first guess


def test_vmapped_lanes_do_not_wait_for_each_other(starts):
    """Under vmap each lane has optax's iterates, and its k-th iterate arrives after exactly one evaluation of
    x0 plus its own searches' evaluations: lanes with short searches run ahead."""
    out = jax.jit(jax.vmap(lambda x: stepwise(rosenbrock, x, 12)))(starts)
    ref_xs, ref_counts = jax.jit(jax.vmap(lambda x: optax_lbfgs(rosenbrock, x, 12)))(starts)
    arrivals = []
    for lane in range(len(starts)):
        xs, counts, steps = moves(*(a[lane] for a in out))
        np.testing.assert_array_equal(counts, ref_counts[lane])
        assert_close(xs, ref_xs[lane])
        np.testing.assert_array_equal(steps, np.cumsum(counts))
        arrivals.append(steps[-1])
    assert len(set(arrivals)) > 1  # the lanes' searches differ in length, so they did not march in step


def test_tell_without_a_search_records_the_iterates_cost():
    solver = LBFGS(memory_size=4, linesearch_steps=5)
    x = jnp.array([0.5, -1.0, 2.0])
    state = solver.init(x)
    assert not bool(state.searching) and np.isinf(state.value)
    np.testing.assert_array_equal(solver.ask(state), x)
    value, grad = jax.value_and_grad(rosenbrock)(x)
    state, moved = solver.tell(state, value, grad)
    assert not bool(moved)
    np.testing.assert_array_equal(state.x, x)
    assert float(state.value) == float(value)
    np.testing.assert_array_equal(state.grad, grad)
    state = solver.start_search(state)
    assert bool(state.searching)
    # the first trial is the full step along optax's first L-BFGS direction: -g / max(1, |g|)
    np.testing.assert_allclose(solver.ask(state), x - grad / max(1.0, float(jnp.linalg.norm(grad))), rtol=1e-6)


def test_trial_stepsize_is_the_step_optax_takes():
    """On random line-search states (both phases, intervals of every shape, so each of the cubic, quadratic
    and bisection choices is made), the step size optax's zoom iteration evaluates next."""
    init, step, _ = optax_linesearch.zoom_linesearch(max_linesearch_steps=50)
    taken_by = jax.jit(lambda st: step(st, value_and_grad_fn=lambda x: (jnp.sum(x), jnp.ones_like(x)), fn_kwargs={}).stepsize)
    ours_by = jax.jit(lambda st: trial_stepsize(st, increase_factor=2.0))
    rng = np.random.default_rng(1)
    chosen = set()
    for _ in range(300):
        low, high = rng.uniform(0.0, 3.0, 2)
        u = rng.normal(size=6)
        start = init(jnp.array([-1.0]), jnp.array([0.0]), value=u[0], grad=jnp.array([abs(u[1])]))
        state = start._replace(
            count=jnp.asarray(rng.integers(0, 5)), stepsize=jnp.asarray(rng.uniform(0.1, 2.0)),
            interval_found=jnp.asarray(rng.random() < 0.8), low=jnp.asarray(low), high=jnp.asarray(high),
            value_low=jnp.asarray(u[2]), slope_low=jnp.asarray(u[3]), value_high=jnp.asarray(u[4]),
            cubic_ref=jnp.asarray(rng.uniform(0.0, 3.0)), value_cubic_ref=jnp.asarray(u[5]),
        )  # fmt: skip
        ours, taken = ours_by(state), taken_by(state)
        np.testing.assert_allclose(float(ours), float(taken), rtol=1e-12)  # two programs: an ulp apart at times
        if bool(state.interval_found):
            delta = abs(high - low)
            chosen.add("bisection" if abs(float(ours) - (low + high) / 2) < 1e-12 else
                       "interpolant" if min(low, high) + 0.1 * delta < float(ours) < max(low, high) - 0.1 * delta
                       else "other")  # fmt: skip
    assert {"bisection", "interpolant"} <= chosen
