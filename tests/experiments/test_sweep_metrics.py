"""Plan measures (experiments.metrics) against independent references: energy, duration and smoothness of a
B-spline by dense sampling and finite differences, clearance by brute force over the occupied voxels; a summary
against numpy on hand-set measures."""

import types

import jax.numpy as jnp
import numpy as np
import pytest

from omega_jax.experiments import metrics
from omega_jax.geometry.bspline import evaluate_bspline
from omega_jax.planning.planner import OFF_MAP


def _curve():
    rng = np.random.default_rng(0)
    q = np.zeros((12, 3), np.float32)
    q[:9] = np.cumsum(rng.uniform(0.1, 0.3, (9, 3)), 0) * [1.0, 0.5, 0.2] + [1.0, 1.0, 0.05]
    mask = np.arange(12) < 9
    return jnp.asarray(q), jnp.asarray(mask), jnp.float32(0.3)


def test_energy_smoothness_and_clearance_match_dense_references():
    q, mask, dt = _curve()
    occ = np.zeros((40, 30, 10), bool)
    occ[18:22, 20:24, :6] = True
    origin, res = np.zeros(3, np.float32), np.float32(0.1)
    result = types.SimpleNamespace(control_points=q, mask=mask, dt=dt, success=jnp.bool_(True), status=jnp.int32(0),
                                   duration=6 * dt, air_time=jnp.float32(0.0), iterations=jnp.int32(3))
    field = metrics.distance_field(jnp.asarray(occ), origin, res)
    m = metrics.plan_metrics(result, field, origin, res, w_air=10.0, samples=4001)
    t = np.linspace(0.0, float(6 * dt), 20001)
    pos, _, acc = (np.asarray(a, np.float64) for a in evaluate_bspline(q, mask, dt, jnp.asarray(t, jnp.float32)))
    air = 1 / (1 + np.exp(-(pos[:, 2] - 0.05 - 0.1) / 0.02))
    energy = np.trapezoid(np.sum(acc**2, -1) + 10.0 * air, t) + 10.0 * t[-1]
    assert float(m.energy) == pytest.approx(energy, rel=1e-3)
    # Jerk by differences of the sampled acceleration, away from the knots (where it jumps).
    jerk = np.diff(acc, axis=0) / np.diff(t)[:, None]
    mid = 0.5 * (t[1:] + t[:-1])
    away = np.abs(mid / float(dt) - np.round(mid / float(dt))) > 1e-3
    smooth = np.sum(np.sum(jerk**2, -1)[away] * np.diff(t)[away])
    assert float(m.smoothness) == pytest.approx(smooth, rel=2e-3)
    # Clearance: distance from the sampled curve to the nearest occupied voxel centre, by brute force; the field is
    # exact at voxel centres and interpolated between them (within half a voxel).
    centres = (np.argwhere(occ) + 0.5) * 0.1
    brute = np.min(np.sqrt(np.sum((pos[::50, None] - centres[None]) ** 2, -1)))
    assert brute > 0.3 and float(m.clearance) == pytest.approx(brute, abs=0.05)
    assert float(m.duration) == pytest.approx(1.8)


def test_summary_against_numpy():
    rng = np.random.default_rng(1)
    n = 50
    success = rng.uniform(size=n) < 0.7
    status = np.where(success, 0, rng.integers(1, OFF_MAP + 1, n))
    values = {k: rng.uniform(0.1, 2.0, n) for k in metrics.METRICS}
    m = metrics.PlanMetrics(success=success, status=status, **values)
    row = metrics.summarize(m)
    assert row["plans"] == n and row["success_rate"] == pytest.approx(success.mean())
    assert row["status_counts"] == [int(np.sum(status == s)) for s in range(OFF_MAP + 1)]
    for k in metrics.METRICS:
        assert row[f"{k}_mean"] == pytest.approx(values[k][success].mean())
        assert row[f"{k}_median"] == pytest.approx(np.median(values[k][success]))
    c = values["clearance"][success]
    assert row["clearance_q05"] == pytest.approx(np.quantile(c, 0.05))
    assert row["clearance_q00"] == pytest.approx(c.min())
    assert sum(row["clearance_histogram"]) == success.sum()
    none = metrics.summarize(metrics.PlanMetrics(success=np.zeros(2, bool), status=np.full(2, 3),
                                                 **{k: np.ones(2) for k in metrics.METRICS}))
    assert none["success_rate"] == 0.0 and np.isnan(none["energy_mean"]) and np.isnan(none["clearance_q50"])
