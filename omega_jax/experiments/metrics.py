"""What the experiments measure of a plan (``plan_metrics``, per plan, jit- and vmap-able) and how a configuration's
plans are summarised (``summarize``, numpy).

Per plan: success and status (``planner`` codes), energy (``differentiable.curve_energy``: int |a|^2 dt +
10 T + w_air x airborne time, the search's units), duration T s, smoothness int |jerk|^2 dt (m^2/s^5: the
optimiser's jerk cost over dt^5, exact for a uniform cubic B-spline, whose jerk is constant per knot interval),
clearance m (the minimum over the curve of the raw grid's distance field, ``planner_esdf.esdf`` without
inflation, trilinear: the distance from the robot's centre to the nearest occupied voxel; the grid's edge and the
floor are not obstacles), air time s, L-BFGS iterations.
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from omega_jax.geometry.bspline import evaluate_bspline, num_valid
from omega_jax.planning.costs import smoothness_cost
from omega_jax.planning.differentiable import curve_energy
from omega_jax.planning.inflated_map import OccupancyMap, floor_height, make_map
from omega_jax.planning.planner import OFF_MAP, PlanResult
from omega_jax.planning.planner_esdf import esdf, trilinear

__all__ = ["CLEARANCE_BINS", "METRICS", "QUANTILES", "PlanMetrics", "distance_field", "plan_metrics", "summarize"]

METRICS = ("energy", "duration", "smoothness", "clearance", "air_time", "iterations")
QUANTILES = (0.0, 0.05, 0.25, 0.5, 0.75, 0.95)
CLEARANCE_BINS = np.linspace(0.0, 1.0, 21)  # m; the histogram's last bin also counts clearances beyond 1 m


@flax.struct.dataclass
class PlanMetrics:
    """One plan's measures (each (), or (B,) batched): success bool, status int32, energy, duration s, smoothness
    m^2/s^5, clearance m, air_time s, iterations (module doc)."""

    success: jax.Array
    status: jax.Array
    energy: jax.Array
    duration: jax.Array
    smoothness: jax.Array
    clearance: jax.Array
    air_time: jax.Array
    iterations: jax.Array


def distance_field(occupancy: jax.Array, origin: jax.Array, resolution: jax.Array) -> jax.Array:
    """(X, Y, Z) m: the signed distance field (``planner_esdf.esdf``) of the raw grid occupancy (X, Y, Z), origin
    (3,) m, resolution () m, not inflated; the same for every planner and configuration, so a sweep computes it
    once per problem."""
    return esdf(make_map(occupancy, origin, resolution, 0.0, 0))


def plan_metrics(result: PlanResult, field: jax.Array, origin: jax.Array, resolution: jax.Array,
                 w_air: float = 10.0, samples: int = 128) -> PlanMetrics:
    """The measures of one plan ``result`` on a grid of origin (3,) m and resolution () m whose
    ``distance_field`` is ``field`` (X, Y, Z) m; energy with flying-energy weight ``w_air``, clearance and energy
    over ``samples`` uniform times."""
    raw = OccupancyMap(occupied=field <= 0, origin=jnp.asarray(origin, jnp.float32),
                       resolution=jnp.asarray(resolution, jnp.float32))
    q, mask, dt = result.control_points, result.mask, result.dt
    t = jnp.linspace(0.0, 1.0, samples) * (num_valid(mask) - 3) * dt
    pos, _, _ = evaluate_bspline(q, mask, dt, t)
    return PlanMetrics(
        success=result.success,
        status=result.status,
        energy=curve_energy(q, mask, dt, floor_height(raw), w_air, samples),
        duration=result.duration,
        smoothness=smoothness_cost(q, mask) / dt**5,
        clearance=jnp.min(trilinear(field, raw, pos)),
        air_time=result.air_time,
        iterations=result.iterations,
    )


def _stat(values: np.ndarray, fn) -> float:
    return float(fn(values)) if values.size else float("nan")


def summarize(metrics: PlanMetrics) -> dict:
    """A configuration's row (JSON-ready) from its plans' measures (B,): plans, success_rate, status_counts
    (per code 0..OFF_MAP) and, over the successful plans, the mean and median of each of ``METRICS``, the
    clearance's ``QUANTILES`` (clearance_q05 ...) and its histogram over ``CLEARANCE_BINS``
    (clearance_histogram, counts)."""
    m = jax.tree.map(np.asarray, metrics)
    ok = m.success.astype(bool)
    row = {"plans": int(ok.size), "success_rate": _stat(ok, np.mean),
           "status_counts": np.bincount(m.status.astype(int), minlength=OFF_MAP + 1).tolist()}
    for name in METRICS:
        values = np.asarray(getattr(m, name), float)[ok]
        row[f"{name}_mean"], row[f"{name}_median"] = _stat(values, np.mean), _stat(values, np.median)
    clearance = np.asarray(m.clearance, float)[ok]
    for q in QUANTILES:
        row[f"clearance_q{round(100 * q):02d}"] = _stat(clearance, lambda v, q=q: np.quantile(v, q))
    row["clearance_histogram"] = np.histogram(np.minimum(clearance, CLEARANCE_BINS[-1]), CLEARANCE_BINS)[0].tolist()
    return row
