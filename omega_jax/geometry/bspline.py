"""Uniform cubic B-splines with a fixed number of control points and a validity mask.

Conventions (EGO-Planner's ``UniformBspline``): order 3, control points Q_0..Q_{n-1} valid (``mask``
true on the first n rows of a fixed (N, 3) array), knot interval ``dt``; the curve lives on
[0, (n-3) dt] and segment k (t in [k dt, (k+1) dt)) uses Q_k..Q_{k+3}. Rows past n are padding and
never influence the curve.

The basis is evaluated in one place: ``locate_segment`` (segment and local parameter of a time),
``segment_coefficients`` (power-basis coefficients of a segment's four control points) and ``segment_derivatives``
(position, velocity, acceleration by Horner); ``evaluate_bspline`` and the controller's reference
(``omega_jax.sim.control.reference_at``) are both built from them.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "BASIS",
    "boundary_control_points",
    "derivative_control_points",
    "duration",
    "evaluate_bspline",
    "fit_bspline",
    "locate_segment",
    "num_valid",
    "retime_bspline",
    "segment_coefficients",
    "segment_derivatives",
]

# p(s) = [1, s, s^2, s^3] @ BASIS @ [Q_k, Q_k+1, Q_k+2, Q_k+3], s in [0, 1].
BASIS = np.array([[1.0, 4.0, 1.0, 0.0], [-3.0, 0.0, 3.0, 0.0], [3.0, -6.0, 3.0, 0.0], [-1.0, 3.0, -3.0, 1.0]]) / 6.0


def num_valid(mask: jax.Array) -> jax.Array:
    """Number n () int32 of valid control points."""
    return jnp.sum(mask.astype(jnp.int32))


def duration(mask: jax.Array, dt: jax.Array) -> jax.Array:
    """Time span () s of the curve: (n - 3) dt."""
    return (num_valid(mask) - 3) * dt


def locate_segment(x: jax.Array, num_segments) -> tuple[jax.Array, jax.Array]:
    """Segment index k (...) int32 in [0, num_segments - 1] and local parameter s = x - k (...) in [0, 1] of the times
    x (...) in knot intervals (t / dt), which the caller has clamped to [0, num_segments]."""
    k = jnp.minimum(jnp.floor(x).astype(jnp.int32), num_segments - 1)
    return k, x - k


def segment_coefficients(windows: jax.Array) -> jax.Array:
    """Power-basis coefficients c (..., 4, 3) of segments from their control points Q_k..Q_k+3 (..., 4, 3) m:
    p(s) = c_0 + c_1 s + c_2 s^2 + c_3 s^3 = [1, s, s^2, s^3] @ BASIS @ window, s in [0, 1]."""
    return jnp.einsum("ij,...jd->...id", jnp.asarray(BASIS, windows.dtype), windows)


def segment_derivatives(coefficients: jax.Array, s: jax.Array, dt: jax.Array, k: jax.Array | None = None):
    """Position (m), velocity (m/s) and acceleration (m/s^2), each (..., 3), at local parameters s (...) by Horner.

    coefficients: power-basis coefficients (``segment_coefficients``) of the segment of each sample (..., 4, 3), or
    of every segment (S, 4, 3) with k (...) the segment of each sample; dt () s the knot interval.
    """
    # How the coefficients are read decides how XLA fuses the terms, and so where it contracts a product and a sum
    # into one fused multiply-add (last-bit rounding): a single segment's are read where used, gathered ones once.
    if k is None:
        def c(i):
            return coefficients[..., i, :]
    else:
        gathered = [coefficients[k, i] for i in range(4)]

        def c(i):
            return gathered[i]

    s = s[..., None]
    pos = c(0) + s * (c(1) + s * (c(2) + s * c(3)))
    vel = (c(1) + s * (2.0 * c(2) + 3.0 * s * c(3))) / dt
    acc = (2.0 * c(2) + 6.0 * s * c(3)) / dt**2
    return pos, vel, acc


def evaluate_bspline(control_points: jax.Array, mask: jax.Array, dt: jax.Array, t: jax.Array):
    """Position, velocity and acceleration, each (..., 3), at times t (...) s (clamped to the span).

    control_points (N, 3) m, mask (N,) bool, dt () s.
    """
    n = num_valid(mask)
    k, s = locate_segment(jnp.clip(t, 0.0, (n - 3) * dt) / dt, n - 3)
    # The power-basis coefficients of every segment once, then Horner per sample: cheaper than a 4 x 4 product
    # per sample when samples outnumber segments (the tail rows' windows are never used).
    rows = jnp.minimum(jnp.arange(control_points.shape[0])[:, None] + jnp.arange(4), control_points.shape[0] - 1)
    segments = segment_coefficients(control_points[rows])  # (N, 4, 3)
    return segment_derivatives(segments, s, dt, k)


def derivative_control_points(control_points: jax.Array, dt: jax.Array):
    """Velocity (N-1, 3), acceleration (N-2, 3) and jerk (N-3, 3) control points of Q (N, 3)."""
    q = control_points
    vel = (q[1:] - q[:-1]) / dt
    acc = (q[2:] - 2 * q[1:-1] + q[:-2]) / dt**2
    jerk = (q[3:] - 3 * q[2:-1] + 3 * q[1:-2] - q[:-3]) / dt**3
    return vel, acc, jerk


def boundary_control_points(p: jax.Array, v: jax.Array, a: jax.Array, dt: jax.Array) -> jax.Array:
    """The three control points (3, 3) whose curve has position p, velocity v and acceleration a at their
    middle knot: Q_mid = p - a dt^2 / 6, Q_mid -+ v dt + a dt^2 / 2 (inverting p = (Q0 + 4Q1 + Q2) / 6,
    v = (Q2 - Q0) / 2dt, a = (Q0 - 2Q1 + Q2) / dt^2). At rest all three equal p bit for bit."""
    mid = p - a * dt**2 / 6.0
    return jnp.stack([mid - v * dt + 0.5 * a * dt**2, mid, mid + v * dt + 0.5 * a * dt**2])


def fit_bspline(samples: jax.Array, num_samples: jax.Array, dt: jax.Array, boundary: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Uniform B-spline through samples with an exact start and end state (EGO's ``parameterizeToBspline``
    with its boundary rows made hard constraints).

    samples (N-2, 3) m at times 0, dt, 2 dt, ... (the first ``num_samples`` rows are used, 4 <= it <= N-2);
    boundary (4, 3): start velocity, end velocity (m/s), start acceleration, end acceleration (m/s^2).
    The first and last three control points follow in closed form from the first/last sample and the
    boundary derivatives (``boundary_control_points``); the others are the least-squares fit of the
    interior samples. Exact boundary rows matter: EGO's soft rows leave float32 noise of ~1e-4 m
    between the coincident points of a start at rest, and the ground curvature cost reads that noise
    as a sharp turn. Returns control points (N, 3) (padding rows repeat the last valid one), mask (N,).
    """
    m_max = samples.shape[0]
    size = m_max + 2
    n = num_samples + 2
    idx = jnp.arange(size)
    head = boundary_control_points(samples[0], boundary[0], boundary[2], dt)
    tail = boundary_control_points(samples[num_samples - 1], boundary[1], boundary[3], dt)
    from_end = idx - (n - 3)
    known = (idx < 3) | (from_end >= 0)
    q_known = jnp.where((idx < 3)[:, None], head[jnp.clip(idx, 0, 2)], tail[jnp.clip(from_end, 0, 2)]).astype(samples.dtype)
    rows = jnp.arange(m_max)
    a = jnp.zeros((m_max, size), samples.dtype).at[rows[:, None], rows[:, None] + jnp.arange(3)].set(jnp.array([1.0, 4.0, 1.0]) / 6.0)
    a = jnp.where((rows < num_samples)[:, None], a, 0.0)
    # Normal equations of the free rows, known rows moved to the right-hand side; the identity on the
    # known rows only keeps the matrix invertible (it is block diagonal), their values are set after.
    a_free = jnp.where(known[None, :], 0.0, a)
    rhs = samples - jnp.where(known[None, :], a, 0.0) @ q_known
    lhs = a_free.T @ a_free + jnp.diag(known.astype(samples.dtype))
    q = jnp.where(known[:, None], q_known, jnp.linalg.solve(lhs, a_free.T @ rhs))
    return q, idx < n


def retime_bspline(control_points: jax.Array, mask: jax.Array, dt: jax.Array, ratio: jax.Array, start_vel: jax.Array, start_acc: jax.Array):
    """Slow a curve down by ``ratio`` >= 1 keeping the start state (EGO's lengthenTime + reparamBspline).

    The knot positions p(k dt) are re-fitted at the interval dt * ratio with the true start velocity and
    acceleration and the end derivatives scaled by 1/ratio, 1/ratio^2. Returns (Q (N, 3), mask, new dt).
    """
    n = num_valid(mask)
    m_max = control_points.shape[0] - 2
    times = jnp.arange(m_max) * dt
    pos, _, _ = evaluate_bspline(control_points, mask, dt, times)
    t_end = (n - 3) * dt
    _, v_end, a_end = evaluate_bspline(control_points, mask, dt, t_end)
    new_dt = dt * ratio
    boundary = jnp.stack([start_vel, v_end / ratio, start_acc, a_end / ratio**2])
    q, new_mask = fit_bspline(pos, n - 2, new_dt, boundary)
    return q, new_mask, new_dt
