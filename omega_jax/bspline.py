"""Uniform cubic B-splines with a fixed number of control points and a validity mask.

Conventions (EGO-Planner's ``UniformBspline``): order 3, control points Q_0..Q_{n-1} valid (``mask``
true on the first n rows of a fixed (N, 3) array), knot interval ``dt``; the curve lives on
[0, (n-3) dt] and segment k (t in [k dt, (k+1) dt)) uses Q_k..Q_{k+3}. Rows past n are padding and
never influence the curve.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "BASIS",
    "derivative_control_points",
    "duration",
    "evaluate_bspline",
    "fit_bspline",
    "num_valid",
    "retime_bspline",
]

# p(s) = [1, s, s^2, s^3] @ BASIS @ [Q_k, Q_k+1, Q_k+2, Q_k+3], s in [0, 1].
BASIS = np.array([[1.0, 4.0, 1.0, 0.0], [-3.0, 0.0, 3.0, 0.0], [3.0, -6.0, 3.0, 0.0], [-1.0, 3.0, -3.0, 1.0]]) / 6.0


def num_valid(mask: jax.Array) -> jax.Array:
    """Number n () int32 of valid control points."""
    return jnp.sum(mask.astype(jnp.int32))


def duration(mask: jax.Array, dt: jax.Array) -> jax.Array:
    """Time span () s of the curve: (n - 3) dt."""
    return (num_valid(mask) - 3) * dt


def evaluate_bspline(control_points: jax.Array, mask: jax.Array, dt: jax.Array, t: jax.Array):
    """Position, velocity and acceleration, each (..., 3), at times t (...) s (clamped to the span).

    control_points (N, 3) m, mask (N,) bool, dt () s.
    """
    n = num_valid(mask)
    t = jnp.clip(t, 0.0, (n - 3) * dt)
    k = jnp.clip(jnp.floor(t / dt).astype(jnp.int32), 0, n - 4)
    s = t / dt - k
    window = control_points[k[..., None] + jnp.arange(4)]  # (..., 4, 3)
    coeff = jnp.einsum("ij,...jd->...id", jnp.asarray(BASIS, control_points.dtype), window)  # (..., 4 powers, 3)
    one, zero = jnp.ones_like(s), jnp.zeros_like(s)
    powers = jnp.stack([one, s, s * s, s * s * s], -1)
    dpowers = jnp.stack([zero, one, 2 * s, 3 * s * s], -1)
    ddpowers = jnp.stack([zero, zero, 2 * one, 6 * s], -1)
    pos = jnp.einsum("...i,...id->...d", powers, coeff)
    vel = jnp.einsum("...i,...id->...d", dpowers, coeff) / dt
    acc = jnp.einsum("...i,...id->...d", ddpowers, coeff) / dt**2
    return pos, vel, acc


def derivative_control_points(control_points: jax.Array, dt: jax.Array):
    """Velocity (N-1, 3), acceleration (N-2, 3) and jerk (N-3, 3) control points of Q (N, 3)."""
    q = control_points
    vel = (q[1:] - q[:-1]) / dt
    acc = (q[2:] - 2 * q[1:-1] + q[:-2]) / dt**2
    jerk = (q[3:] - 3 * q[2:-1] + 3 * q[1:-2] - q[:-3]) / dt**3
    return vel, acc, jerk


def fit_bspline(samples: jax.Array, num_samples: jax.Array, dt: jax.Array, boundary: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Least-squares uniform B-spline through samples, EGO's ``parameterizeToBspline``.

    samples (N-2, 3) m at times 0, dt, 2 dt, ... (the first ``num_samples`` rows are used, 4 <= it <= N-2);
    boundary (4, 3): start velocity, end velocity (m/s), start acceleration, end acceleration (m/s^2).
    Returns control points (N, 3) (padding rows repeat the last valid one) and mask (N,).
    The derivative rows are scaled by dt and dt^2 so every row is O(metres): the float32 normal
    equations stay well conditioned, and the fit is exact whenever the data are consistent.
    """
    m_max = samples.shape[0]
    size = m_max + 2
    n = num_samples + 2
    rows = jnp.arange(m_max)
    pos_rows = jnp.zeros((m_max, size)).at[rows[:, None], rows[:, None] + jnp.arange(3)].set(jnp.array([1.0, 4.0, 1.0]) / 6.0)
    # Padding rows pin the unused control points to the last sample.
    pad_rows = jax.nn.one_hot(rows + 2, size)
    used = rows < num_samples
    a_pos = jnp.where(used[:, None], pos_rows, pad_rows)
    last = samples[num_samples - 1]
    b_pos = jnp.where(used[:, None], samples, last)
    start = jnp.arange(size)
    end = start - (n - 3)
    vel_row = jnp.array([-0.5, 0.0, 0.5])
    acc_row = jnp.array([1.0, -2.0, 1.0])

    def stencil(offsets, weights):
        return jnp.sum(jnp.where(offsets[None, :] == jnp.arange(3)[:, None], weights[:, None], 0.0), axis=0)

    a_der = jnp.stack([stencil(start, vel_row), stencil(end, vel_row), stencil(start, acc_row), stencil(end, acc_row)])
    b_der = boundary * jnp.array([dt, dt, dt**2, dt**2])[:, None]
    a = jnp.concatenate([a_pos, a_der]).astype(samples.dtype)
    b = jnp.concatenate([b_pos, b_der]).astype(samples.dtype)
    q = jnp.linalg.solve(a.T @ a, a.T @ b)
    mask = jnp.arange(size) < n
    q = jnp.where(mask[:, None], q, q[n - 1])
    return q, mask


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
