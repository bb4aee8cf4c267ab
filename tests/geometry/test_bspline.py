"""Uniform cubic B-spline: evaluation against scipy's BSpline, least-squares fit with exact boundary states, re-timing."""

import jax.numpy as jnp
import numpy as np
from scipy.interpolate import BSpline

from omega_jax.geometry.bspline import (
    evaluate_bspline,
    fit_bspline,
    locate_segment,
    retime_bspline,
    segment_coefficients,
    segment_derivatives,
)

N = 16


def _curve():
    rng = np.random.default_rng(0)
    q = np.zeros((N, 3), np.float32)
    q[:12] = np.cumsum(rng.normal(size=(12, 3)), 0)
    q[12:] = q[11]
    return q, np.arange(N) < 12, 0.3


def test_evaluate_matches_scipy():
    q, mask, dt = _curve()
    knots = (np.arange(12 + 4) - 3) * dt
    ref = BSpline(knots, q[:12].astype(np.float64), 3)
    t = np.linspace(0.0, 9 * dt, 57)
    pos, vel, acc = evaluate_bspline(jnp.asarray(q), jnp.asarray(mask), dt, jnp.asarray(t, jnp.float32))
    np.testing.assert_allclose(pos, ref(t), atol=1e-4)
    np.testing.assert_allclose(vel, ref(t, 1), atol=1e-3)
    np.testing.assert_allclose(acc, ref(t, 2), atol=1e-2)


def test_segment_pieces_locate_knots_and_match_the_curve():
    q, mask, dt = _curve()
    k, s = locate_segment(jnp.array([0.0, 0.5, 3.0, 8.75, 9.0]), 9)
    np.testing.assert_array_equal(k, [0, 0, 3, 8, 8])  # the end belongs to the last segment, at s = 1
    np.testing.assert_array_equal(s, [0.0, 0.5, 0.0, 0.75, 1.0])
    windows = jnp.asarray(q)[np.asarray(k)[:, None] + np.arange(4)]  # (5, 4, 3) each sample's segment
    per_sample = segment_derivatives(segment_coefficients(windows), s, dt)
    rows = np.minimum(np.arange(N)[:, None] + np.arange(4), N - 1)
    every = segment_derivatives(segment_coefficients(jnp.asarray(q)[rows]), s, dt, k)
    curve = evaluate_bspline(jnp.asarray(q), jnp.asarray(mask), dt, jnp.array([0.0, 0.5, 3.0, 8.75, 9.0]) * dt)
    for a, b, c in zip(per_sample, every, curve):
        np.testing.assert_allclose(a, c, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(b, c, rtol=1e-5, atol=1e-5)


def test_fit_reproduces_samples_and_boundary_derivatives():
    t = np.linspace(0.0, 2.0, 11)
    dt = t[1] - t[0]
    traj = np.stack([t, t**2, np.sin(t)], 1)
    boundary = np.array([[1, 0, 1], [1, 4, np.cos(2.0)], [0, 2, 0], [0, 2, -np.sin(2.0)]])
    samples = np.zeros((N - 2, 3), np.float32)
    samples[:11] = traj
    q, mask = fit_bspline(jnp.asarray(samples), 11, dt, jnp.asarray(boundary, jnp.float32))
    assert int(mask.sum()) == 13
    pos, vel, acc = evaluate_bspline(q, mask, dt, jnp.asarray(t, jnp.float32))
    np.testing.assert_allclose(pos, traj, atol=2e-3)
    np.testing.assert_allclose(np.stack([vel[0], vel[-1], acc[0], acc[-1]]), boundary, atol=2e-2)
    np.testing.assert_allclose(q[13:], np.broadcast_to(q[12], (3, 3)))


def test_fit_boundary_states_are_exact_and_interior_is_least_squares():
    rng = np.random.default_rng(1)
    n_s, dt = 9, 0.3
    samples = np.zeros((N - 2, 3), np.float32)
    samples[:n_s] = np.cumsum(rng.normal(size=(n_s, 3)), 0)  # noisy: no spline passes through them
    boundary = rng.normal(size=(4, 3)).astype(np.float32)
    q, mask = fit_bspline(jnp.asarray(samples), n_s, dt, jnp.asarray(boundary))
    end = (n_s - 1) * dt
    pos, vel, acc = evaluate_bspline(q, mask, dt, jnp.asarray([0.0, end], jnp.float32))
    np.testing.assert_allclose(pos, samples[[0, n_s - 1]], atol=1e-5)
    np.testing.assert_allclose(vel, boundary[:2], atol=1e-4)
    np.testing.assert_allclose(acc, boundary[2:], atol=1e-3)
    # Interior rows minimise the squared sample error: its gradient in each of them vanishes.
    q64 = np.asarray(q, np.float64)[: n_s + 2]
    knots = (q64[:-2] + 4 * q64[1:-1] + q64[2:]) / 6.0
    err = knots - samples[:n_s]
    grad = np.zeros_like(q64)
    for w, shift in ((1 / 6, 0), (4 / 6, 1), (1 / 6, 2)):
        grad[shift : shift + n_s] += w * err
    np.testing.assert_allclose(grad[3:-3], 0.0, atol=1e-5)
    # At rest the three boundary points coincide bit for bit (no spurious turn for the curvature cost).
    q_rest, _ = fit_bspline(jnp.asarray(samples), n_s, dt, jnp.zeros((4, 3)))
    assert np.all(q_rest[:3] == q_rest[0]) and np.all(q_rest[n_s - 1 : n_s + 2] == samples[n_s - 1])


def test_retime_scales_derivatives_and_keeps_start_state():
    q, mask, dt = _curve()
    q[:3] = q[2]  # start at rest: the slowed-down curve can keep v0 = a0 = 0 exactly
    q, mask = jnp.asarray(q), jnp.asarray(mask)
    zero = jnp.zeros(3)
    q2, mask2, dt2 = retime_bspline(q, mask, dt, 1.5, zero, zero)
    assert dt2 == np.float32(dt * 1.5) and int(mask2.sum()) == 12
    _, v1, a1 = evaluate_bspline(q2, mask2, dt2, jnp.float32(0.0))
    np.testing.assert_allclose(v1, 0.0, atol=1e-3)
    np.testing.assert_allclose(a1, 0.0, atol=1e-2)
    t_old = jnp.linspace(0.0, 9 * dt, 200)
    p_old, v_old, _ = evaluate_bspline(q, mask, dt, t_old)
    p_new, v_new, _ = evaluate_bspline(q2, mask2, dt2, t_old * 1.5)
    np.testing.assert_allclose(p_new, p_old, atol=0.1 * float(jnp.max(jnp.abs(q))))
    assert float(jnp.max(jnp.abs(v_new))) < float(jnp.max(jnp.abs(v_old))) / 1.5 * 1.15
