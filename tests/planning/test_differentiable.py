"""Differentiable plans: implicit gradients against central finite differences (float64, the discrete parts
fixed), against a long unrolled solve, vmap = loop, and flagged finite gradients where a plan did not converge."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

from omega_jax.experiments.problems import random_problems
from omega_jax.geometry.bspline import boundary_control_points
from omega_jax.planning import differentiable as D
from omega_jax.planning.inflated_map import make_map
from omega_jax.planning.planner import OK, PlannerConfig, pair_term, plan
from omega_jax.planning.planner_esdf import esdf

CFG = PlannerConfig()
TERM = pair_term(CFG)
ZERO = jnp.zeros(3, jnp.float32)


def _args(problems, i):
    return (problems.occupancy[i], problems.origin[i].astype(np.float32), np.float32(problems.resolution[i]),
            problems.start[i].astype(np.float32), problems.goal[i].astype(np.float32))


@jax.jit
def _fixed(occ, origin, res, start, goal):
    m = make_map(occ, origin, res, CFG.robot_radius, CFG.max_inflation_voxels)
    return D.plan_fixed(TERM, m, start, ZERO, ZERO, goal, CFG)


@pytest.fixture(scope="module")
def problems():
    return random_problems(seed=1, count=4)


@pytest.fixture(scope="module")
def fixed(problems):
    """The discrete forwards of the problems (float32)."""
    return [_fixed(*_args(problems, i)) for i in range(len(problems.start))]


def _theta(f):
    return D.plan_params(f.start_pos, f.start_vel, f.start_acc, f.goal, CFG)


def _scalars(sol, field):
    """Scalars of a plan (K,): a fixed projection of the control points, each cost term, energy, clearance."""
    w = jnp.sin(jnp.arange(sol.control_points.size, dtype=sol.control_points.dtype)).reshape(sol.control_points.shape)
    t = sol.terms
    return jnp.stack([jnp.sum(w * sol.control_points), sol.cost, t.smoothness, t.collision, t.feasibility, t.terminal,
                      t.curvature, D.energy(sol), D.soft_clearance(sol, field)])


def test_the_discrete_forward_is_the_planners_plan(problems, fixed):
    single = jax.jit(lambda o, org, r, s, g: plan(o, org, r, s, ZERO, ZERO, g, CFG))
    for i, f in enumerate(fixed):
        ref = single(*_args(problems, i))
        for a, b in zip(jax.tree.leaves(ref), jax.tree.leaves(f.result)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        # theta's start rows are the problem's at the forward's start state
        dt = f.problem.dt
        np.testing.assert_allclose(f.problem.base[:3], boundary_control_points(f.start_pos, f.start_vel, f.start_acc, dt), atol=1e-6)


_jacobian = jax.jit(jax.jacrev(lambda t, f, field: _scalars(D.solve(TERM, t, f), field)))
# Re-solves from the solution with more Newton steps: the back end with the discrete parts fixed.
_resolve = jax.jit(jax.vmap(lambda t, f, field: _scalars(D.solve(TERM, t, f, D.SolveOptions(newton_steps=8)), field),
                            in_axes=(0, None, None)))


def test_gradients_of_control_points_and_scalars_match_central_differences(fixed):
    """d(scalars)/d(theta) by the implicit gradient vs central differences of re-solves (discrete parts fixed)."""
    with jax.enable_x64(True):
        checked = 0
        for f in fixed:
            if int(f.result.status) != OK:
                continue
            f64 = D.to_dtype(f, jnp.float64)
            theta = D.to_dtype(_theta(f), jnp.float64)
            field = esdf(f64.m).astype(jnp.float64)
            flat, unravel = ravel_pytree(theta)
            sol = D.solve(TERM, theta, f64)
            assert bool(sol.converged)
            jac = jax.vmap(lambda row: ravel_pytree(row)[0])(_jacobian(theta, f64, field))  # (K, P)
            h = 1e-6 * jnp.maximum(1.0, jnp.abs(flat))
            steps = jnp.diag(h)
            refit = f64.replace(x0=sol.control_points)
            plus, minus = (_resolve(jax.vmap(unravel)(flat + sign * steps), refit, field) for sign in (1, -1))
            fd = ((plus - minus) / (2 * h[:, None])).T  # (K, P)
            for k in range(jac.shape[0]):
                scale = float(jnp.linalg.norm(fd[k]))
                if scale < 1e-9:  # an inactive term (no collision, say): its gradient is zero too
                    assert float(jnp.max(jnp.abs(jac[k]))) < 1e-6
                    continue
                err = float(jnp.linalg.norm(jac[k] - fd[k])) / scale
                assert err <= 1e-3, (k, err)
            # the start state and goal really move the plan
            assert float(jnp.linalg.norm(jac[0])) > 0.1
            checked += 1
        assert checked >= 2


def _value(sol):
    """A scalar of a plan: a fixed projection of its control points plus its cost."""
    w = jnp.cos(jnp.arange(sol.control_points.size, dtype=sol.control_points.dtype)).reshape(sol.control_points.shape)
    return jnp.sum(w * sol.control_points) + sol.cost


def _value_and_points(sol):
    return _value(sol), sol.control_points


# d value / d theta and the control points (one compiled function for the tests below)
_implicit = jax.jit(jax.grad(lambda t, f: _value_and_points(D.solve(TERM, t, f)), has_aux=True))


def test_implicit_gradient_equals_a_long_unroll(fixed):
    # Problem 2: from its initial curve, the damped Newton unroll reaches the back end's minimum (on problem 1 it
    # stalls at another point; the check of the same minimum below would say so).
    f = fixed[2]
    assert int(f.result.status) == OK
    with jax.enable_x64(True):
        f64 = D.to_dtype(f, jnp.float64)
        theta = D.to_dtype(_theta(f), jnp.float64)
        implicit, q = _implicit(theta, f64)
        unrolled, q_unrolled = jax.jit(jax.grad(lambda t: _value_and_points(D.solve_unrolled(TERM, t, f64, 12)), has_aux=True))(theta)
        np.testing.assert_allclose(q_unrolled, q, atol=1e-8)  # the same minimum
        a, b = ravel_pytree(implicit)[0], ravel_pytree(unrolled)[0]
        assert float(jnp.linalg.norm(a)) > 0.1
        assert float(jnp.linalg.norm(a - b) / jnp.linalg.norm(a)) < 1e-5


def test_vmap_of_the_gradient_equals_a_loop(fixed):
    with jax.enable_x64(True):
        plans = [D.to_dtype(f, jnp.float64) for f in fixed[:3]]
        thetas = [D.to_dtype(_theta(f), jnp.float64) for f in fixed[:3]]
        looped = [_implicit(t, f)[0] for t, f in zip(thetas, plans)]
        stack = lambda xs: jax.tree.map(lambda *a: jnp.stack(a), *xs)
        batched = jax.jit(jax.vmap(_implicit))(stack(thetas), stack(plans))[0]
        for a, b in zip(jax.tree.leaves(stack(looped)), jax.tree.leaves(batched)):
            np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)


def test_a_non_converged_plan_gives_a_flagged_finite_gradient(fixed):
    options = D.SolveOptions(newton_steps=0, damping=0.0)

    @jax.jit
    def grad(t, f):
        def value(t):
            sol = D.solve(TERM, t, f, options)
            return sol.cost, (sol.stationary, sol.converged)

        return jax.grad(value, has_aux=True)(t)

    def finite(g):
        return all(bool(jnp.all(jnp.isfinite(leaf))) for leaf in jax.tree.leaves(g))

    f = fixed[0]
    theta = _theta(f)
    # The initial curve, not polished and undamped: far from stationary, flagged, finite.
    g, (stationary, converged) = grad(theta, f.replace(x0=f.init))
    assert not bool(stationary) and not bool(converged) and finite(g)
    # A singular Hessian (the smoothness and terminal weights zero, no damping): still finite.
    zero = theta.replace(lambda_smooth=jnp.float32(0.0), lambda_terminal=jnp.float32(0.0))
    g, _ = grad(zero, f.replace(x0=f.init))
    assert finite(g)
    # A plan the back end did not solve (NOT_CONVERGED) is flagged, its gradient finite.
    failed = [f for f in fixed if int(f.result.status) != OK]
    assert failed
    for f in failed:
        g, (_, converged) = grad(_theta(f), f)
        assert not bool(converged) and finite(g)
