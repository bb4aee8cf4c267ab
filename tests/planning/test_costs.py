"""The B-spline cost terms: autodiff gradients against float64 finite differences; finite on degenerate curves."""

import jax
import jax.numpy as jnp
import numpy as np
from jax.test_util import check_grads

from omega_jax.planning.anchor_pairs import PairSet
from omega_jax.planning.bspline_optimizer import OptimizerConfig
from omega_jax.planning.costs import (
    Problem,
    cost_terms,
    curvature_cost,
    dynamic_cost,
    feasibility_cost,
    fitness_cost,
    smoothness_cost,
    terminal_cost,
)
from omega_jax.planning.inflated_map import OccupancyMap
from omega_jax.planning.planner import PairCollision, PairData
from omega_jax.planning.planner_esdf import EsdfCollision, trilinear

N = 12
MASK = np.arange(N) < 10


def _points(rng):
    return jnp.asarray(np.cumsum(rng.normal(scale=0.6, size=(N, 3)), 0))


def _map(rng):
    return OccupancyMap(occupied=jnp.zeros((8, 8, 8), bool), origin=jnp.full(3, -2.0), resolution=jnp.float64(0.5))


def _check(f, q):
    check_grads(f, (q,), order=1, modes=("rev",), eps=1e-6, atol=1e-5, rtol=1e-5)


def test_term_gradients_match_finite_differences():
    with jax.enable_x64(True):
        rng = np.random.default_rng(0)
        q = _points(rng)
        mask = jnp.asarray(MASK)
        ground = jnp.asarray(np.arange(N) % 4 != 3)
        ref = _points(rng)
        _check(lambda x: smoothness_cost(x, mask), q)
        _check(lambda x: feasibility_cost(x, mask, 0.4, 0.8, 1.5), q)
        _check(lambda x: terminal_cost(x, mask, jnp.array([1.0, 2.0, 0.5])), q)
        _check(lambda x: curvature_cost(x, mask, ground, 0.3), q)
        _check(lambda x: fitness_cost(x, mask, ref), q)
        pairs = PairSet(
            p=q[:, None, :] + jnp.asarray(rng.normal(scale=0.3, size=(N, 2, 3))),
            v=jnp.asarray(rng.normal(size=(N, 2, 3))),
            valid=jnp.ones((N, 2), bool),
            count=jnp.full(N, 2),
        )
        term = PairCollision(clearance=0.5, slots=2, march_steps=4, edge_samples=4, ground_judge=0.1, topo_segments=1, air_margin=1)
        rows = mask & (jnp.arange(N) >= 3)
        _check(lambda x: term.cost(PairData(pairs=pairs, guide=q), None, x, rows), q)
        m = _map(rng)
        field = jnp.asarray(rng.normal(size=(8, 8, 8)))
        inside = jnp.asarray(rng.uniform(-1.5, 1.5, size=(N, 3)))
        _check(lambda x: EsdfCollision(d0=2.0).cost(field, m, x, rows), inside)
        _check(lambda x: jnp.sum(trilinear(field, m, x)), inside)


def _movers(rng, q, m=3):
    """Movers that pass near the curve q (N, 3): x, y, vx, vy, collision radius."""
    xy = np.asarray(q[rng.integers(3, N - 2, m), :2]) + rng.normal(scale=0.3, size=(m, 2))
    return jnp.asarray(np.concatenate([xy, rng.normal(scale=0.5, size=(m, 2)), np.full((m, 1), 0.6)], 1))


def test_dynamic_cost_gradient_and_value():
    with jax.enable_x64(True):
        rng = np.random.default_rng(3)
        q = _points(rng)
        rows = jnp.asarray(MASK) & (jnp.arange(N) >= 3)
        movers = _movers(rng, q)
        dt = 0.4
        _check(lambda x: dynamic_cost(x, rows, dt, movers, 0.5), q)
        # A direct sum over control points and movers.
        expected = 0.0
        for i in np.flatnonzero(np.asarray(rows)):
            t = (i - 1) * dt
            for mx, my, vx, vy, r in np.asarray(movers):
                gap = np.hypot(q[i, 0] - (mx + vx * t), q[i, 1] - (my + vy * t)) - r
                expected += max(0.5 - gap, 0.0) ** 3
        assert expected > 0
        np.testing.assert_allclose(float(dynamic_cost(q, rows, dt, movers, 0.5)), expected, rtol=1e-6)


def test_total_cost_finite_on_straight_and_degenerate_curves():
    cfg = OptimizerConfig()
    straight = jnp.stack([jnp.linspace(0, 3, N), jnp.zeros(N), jnp.zeros(N)], 1)
    repeated = jnp.zeros((N, 3)).at[6:].set(1.0)  # zero-length segments and one jump
    term = PairCollision(clearance=0.5, slots=2, march_steps=4, edge_samples=4, ground_judge=0.1, topo_segments=1, air_margin=1)
    for q in (straight, repeated):
        # A mover standing on the curve, where the distance's gradient would be 0 / 0 without its epsilon.
        problem = Problem(base=q, free=jnp.asarray(MASK), mask=jnp.asarray(MASK), dt=jnp.float32(0.3), goal=q[9],
                          z_ground=jnp.float32(0.0), reference=q, movers=jnp.array([[*q[5, :2], 0.0, 0.0, 0.5]]))
        pairs = PairSet(p=q[:, None] - 0.1, v=jnp.ones((N, 2, 3)) / np.sqrt(3), valid=jnp.ones((N, 2), bool), count=jnp.ones(N, jnp.int32))
        data = PairData(pairs=pairs, guide=q)
        ground = jnp.ones(N, bool)
        for refine in (False, True):
            def total(x, problem=problem, ground=ground, data=data, refine=refine):
                t = cost_terms(x, problem, ground, cfg, term, data, None, refine)
                return sum(jax.tree.leaves(t))
            value, grad = jax.value_and_grad(total)(q)
            assert np.isfinite(float(value)) and np.all(np.isfinite(np.asarray(grad)))
        assert float(curvature_cost(straight, jnp.asarray(MASK), ground, 0.1)) == 0.0
