"""omega_jax.planning.linesearch against optax's zoom line search: the same L-BFGS steps, one evaluation per iteration."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from omega_jax.planning import linesearch

DIM = 6


def rosenbrock(x):
    return jnp.sum(100.0 * (x[1:] - x[:-1] ** 2) ** 2 + (1.0 - x[:-1]) ** 2)


def run_lbfgs(tx, fun, x0, iterations):
    """``iterations`` L-BFGS steps of ``tx`` on ``fun`` from x0: the iterates (iterations + 1, dim) and the line
    searches' evaluation counts."""

    def body(carry, _):
        x, state = carry
        value, grad = jax.value_and_grad(fun)(x)
        updates, state = tx.update(grad, state, x, value=value, grad=grad, value_fn=fun)
        x = optax.apply_updates(x, updates)
        return (x, state), (x, optax.tree.get(state, "num_linesearch_steps"))

    _, (xs, counts) = jax.lax.scan(body, (x0, tx.init(x0)), None, length=iterations)
    return jnp.concatenate([x0[None], xs]), counts


def lbfgs(ours: bool, steps: int = 12):
    search = (linesearch.scale_by_zoom_linesearch if ours else optax.scale_by_zoom_linesearch)(
        steps, initial_guess_strategy="one"
    )
    return optax.lbfgs(memory_size=8, linesearch=search)


@pytest.fixture(scope="module")
def starts():
    return jnp.asarray(np.random.default_rng(0).uniform(-2.0, 2.0, (4, DIM)), jnp.float32)


@pytest.mark.cross_program
@pytest.mark.parametrize("steps", [12, 3])
def test_same_iterates_and_counts_as_optax_one_by_one(starts, steps):
    for x0 in starts:
        ours = jax.jit(lambda x: run_lbfgs(lbfgs(True, steps), rosenbrock, x, 40))(x0)
        ref = jax.jit(lambda x: run_lbfgs(lbfgs(False, steps), rosenbrock, x, 40))(x0)
        np.testing.assert_array_equal(ours[1], ref[1])
        np.testing.assert_array_equal(ours[0], ref[0])
    assert int(ref[1].max()) > 2  # the zoom phase ran, not only the first guess


@pytest.mark.cross_program
def test_vmapped_iterates_equal_optaxs_vmapped(starts):
    ours = jax.jit(jax.vmap(lambda x: run_lbfgs(lbfgs(True), rosenbrock, x, 40)))(starts)
    ref = jax.jit(jax.vmap(lambda x: run_lbfgs(lbfgs(False), rosenbrock, x, 40)))(starts)
    np.testing.assert_array_equal(ours[1], ref[1])
    np.testing.assert_array_equal(ours[0], ref[0])


def test_one_cost_evaluation_per_iteration_under_vmap(starts):
    """Counted by a callback in the cost, 30 L-BFGS steps of two lanes: each step evaluates once at its start,
    then the line search runs as many iterations as the lane with the most, evaluating once per lane and
    iteration here and twice (in both of its phases) in optax's."""
    calls = []

    def counted(x):
        jax.debug.callback(lambda _: calls.append(1), x[0])
        return rosenbrock(x)

    for ours, per_iteration in ((True, 1), (False, 2)):
        calls.clear()
        _, counts = jax.block_until_ready(jax.jit(jax.vmap(lambda x: run_lbfgs(lbfgs(ours), counted, x, 30)))(starts[:2]))
        counts = np.asarray(counts)
        assert counts.max() > 1
        assert len(calls) == 2 * np.sum(1 + per_iteration * counts.max(axis=0)), (ours, len(calls))


def test_extra_arguments_are_refused():
    tx = linesearch.scale_by_zoom_linesearch(4)
    x = jnp.ones(3)
    with pytest.raises(TypeError, match="unexpected arguments"):
        tx.update(x, tx.init(x), x, value=1.0, grad=x, value_fn=jnp.sum, data=1)
