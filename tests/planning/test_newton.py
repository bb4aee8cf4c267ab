"""newton: damped Newton steps with a fixed-work line search, on small functions with known minima."""

import jax
import jax.numpy as jnp
import numpy as np

from omega_jax.planning.newton import banded_hessian, line_step, newton_step

A = jnp.array([[4.0, 1.0, 0.0], [1.0, 3.0, 0.5], [0.0, 0.5, 2.0]])
B = jnp.array([1.0, -2.0, 0.5])


def _quadratic(x):
    """0.5 x^T A x - b^T x on the first row of x (2, 3), plus a term on the second row that moves its minimum
    away from where it starts (the masked row must stay put anyway)."""
    return 0.5 * x[0] @ A @ x[0] - B @ x[0] + jnp.sum((x[1] - 5.0) ** 2)


def test_a_newton_step_solves_a_quadratic_and_keeps_the_masked_entries():
    x = jnp.zeros((2, 3))
    vm = jnp.array([[True, True, True], [False, False, False]])
    x1 = newton_step(_quadratic, x, vm, damping=0.0, backtracks=12)
    np.testing.assert_allclose(np.asarray(x1[0]), np.linalg.solve(np.asarray(A), np.asarray(B)), rtol=1e-5)
    assert np.all(np.asarray(x1[1]) == 0.0)


def test_an_ascent_direction_is_replaced_by_steepest_descent_only_with_the_fallback():
    # At x = (0.1, 0) the Hessian is about diag(-2, 2): Newton's step goes uphill, to the saddle at 0.
    fun = lambda x: -x[0] ** 2 + x[1] ** 2 + 0.25 * x[0] ** 4
    x = jnp.array([0.1, 0.0])
    vm = jnp.ones(2, bool)
    assert np.all(np.asarray(newton_step(fun, x, vm, 0.0, 12)) == np.asarray(x))
    x1 = newton_step(fun, x, vm, 0.0, 12, fallback=True)
    assert float(fun(x1)) < float(fun(x))


def test_the_line_search_skips_trial_points_where_the_cost_is_not_finite():
    fun = lambda x: jnp.where(x[0] > 1.0, jnp.nan, (x[0] - 3.0) ** 2)
    x, d = jnp.zeros(1), jnp.array([3.0])
    value, g = jax.value_and_grad(fun)(x)
    x1 = line_step(fun, x, d, value, jnp.sum(g * d), backtracks=4)
    np.testing.assert_allclose(np.asarray(x1), [0.75])  # 1 and 1/2 of the step land where the cost is NaN
    none = line_step(fun, x, d, value, jnp.sum(g * d), backtracks=2)
    assert np.all(np.asarray(none) == 0.0)


def test_the_banded_hessian_equals_the_dense_one_for_a_banded_function():
    # Third differences over four rows (a jerk cost), a quartic per row and a product of neighbouring rows: band 3.
    def fun(x):
        jerk = x[3:] - 3 * x[2:-1] + 3 * x[1:-2] - x[:-3]
        return jnp.sum(jerk**2) + jnp.sum(x**4) + jnp.sum(x[1:, 0] * x[:-1, 1] ** 2)

    x = jnp.asarray(np.random.default_rng(0).normal(size=(11, 3)), jnp.float32)
    dense = jax.hessian(lambda z: fun(z.reshape(x.shape)))(x.reshape(-1))
    np.testing.assert_allclose(banded_hessian(fun, x, 3), dense, rtol=1e-5, atol=1e-4)
