"""ESDF baseline planner (TABV / AGRNav style) for the paper's comparison, on the AGR-Planner pipeline.

Exact Euclidean distance transform of the inflated map (Felzenszwalb-Huttenlocher lower envelope of
parabolas, one pass per axis, each a ``lax.fori_loop`` vmapped over grid lines), the signed field of
Fast-Planner's ``sdf_map`` (d_pos - d_neg + res inside obstacles), trilinear interpolation on voxel
centres (differentiable in the query point), and the collision cost sum max(0, d0 - d(Q_i))^2.
Everything else (kinodynamic A*, B-spline, L-BFGS, restarts, time re-allocation, checks) is the
AGR-Planner's code; as in TABV the initial curve is the guide path, and there are no rebound pairs
and no topological alternatives. Same API and result type as ``planner.plan``.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from omega_jax.planning.inflated_map import OccupancyMap, make_map
from omega_jax.planning.planner import (
    PlannerConfig,
    PlanResult,
    batch_maps,
    plan_batch_with_collision,
    plan_with_collision,
)

__all__ = ["EsdfCollision", "edt_1d", "esdf", "plan_esdf", "plan_esdf_batch", "squared_edt", "trilinear"]

_BIG = 1e9


def edt_1d(f: jax.Array) -> jax.Array:
    """min_j (f_j + (i - j)^2) for every i, f (n,) (Felzenszwalb & Huttenlocher 2012, linear time)."""
    n = f.shape[0]
    idx = jnp.arange(n, dtype=f.dtype)

    def intersect(q, v_k):
        return ((f[q] + idx[q] ** 2) - (f[v_k] + idx[v_k] ** 2)) / (2.0 * (idx[q] - idx[v_k]))

    def add_parabola(q, carry):
        v, z, k = carry

        def hidden(c):
            k_, s_ = c
            return s_ <= z[k_]

        def pop(c):
            k_ = c[0] - 1
            return k_, intersect(q, v[k_])

        # z_0 = -inf, so popping stops at k = 0 at the latest.
        k, s = jax.lax.while_loop(hidden, pop, (k, intersect(q, v[k])))
        k = k + 1
        return v.at[k].set(q), z.at[k].set(s).at[k + 1].set(jnp.inf), k

    v0 = jnp.zeros(n, jnp.int32)
    z0 = jnp.full(n + 1, jnp.inf, f.dtype).at[0].set(-jnp.inf)
    v, z, k = jax.lax.fori_loop(1, n, add_parabola, (v0, z0, jnp.int32(0)))
    z = jnp.where(jnp.arange(n + 1) <= k, z, jnp.inf)  # drop stale boundaries of popped parabolas
    # Parabola k covers [z_k, z_k+1): the owner of i is the last k with z_k <= i.
    owner = jnp.searchsorted(z, idx, side="right") - 1
    j = v[jnp.clip(owner, 0, n - 1)]
    return (idx - j) ** 2 + f[j]


def squared_edt(seeds: jax.Array) -> jax.Array:
    """Squared distance (X, Y, Z) in voxels from every voxel to the nearest true voxel of ``seeds``."""
    d = jnp.where(seeds, 0.0, _BIG).astype(jnp.float32)
    for axis in range(3):
        moved = jnp.moveaxis(d, axis, -1)
        flat = moved.reshape(-1, moved.shape[-1])
        d = jnp.moveaxis(jax.vmap(edt_1d)(flat).reshape(moved.shape), -1, axis)
    return d


def esdf(m: OccupancyMap) -> jax.Array:
    """Signed distance (X, Y, Z) m: distance to the nearest obstacle outside, negative inside."""
    pos = jnp.sqrt(squared_edt(m.occupied))
    neg = jnp.sqrt(squared_edt(~m.occupied))
    return m.resolution * jnp.where(neg > 0, pos - neg + 1.0, pos)


def trilinear(field: jax.Array, m: OccupancyMap, p: jax.Array) -> jax.Array:
    """Field (X, Y, Z) interpolated at points p (..., 3) m between voxel centres (clamped to the grid)."""
    dims = jnp.array(field.shape)
    u = (p - m.origin) / m.resolution - 0.5
    base = jnp.clip(jnp.floor(u).astype(jnp.int32), 0, dims - 2)
    w = jnp.clip(u - base, 0.0, 1.0)
    out = 0.0
    for corner in range(8):
        bits = jnp.array([(corner >> a) & 1 for a in range(3)])
        idx = base + bits
        weight = jnp.prod(jnp.where(bits == 1, w, 1.0 - w), axis=-1)
        out = out + weight * field[idx[..., 0], idx[..., 1], idx[..., 2]]
    return out


@dataclasses.dataclass(frozen=True)
class EsdfCollision:
    """TABV's distance cost sum (d - d0)^2 for d < d0; rebounds and restarts leave it unchanged."""

    d0: float

    def cost(self, data, m, q, rows):
        d = trilinear(data, m, q)
        return jnp.sum(jnp.where(rows, jnp.maximum(self.d0 - d, 0.0) ** 2, 0.0))

    def new_hits(self, data, m, q, rows):
        return jnp.zeros(q.shape[0], bool)

    def on_rebound(self, data, m, q, rows, ground):
        return data, ground

    def on_restart(self, data, m, q, rows, ground):
        return data, ground

    def initial(self, m, q, rows, ground, guide):
        return esdf(m)[None], jnp.ones(1, bool), ground


def _tabv(config: PlannerConfig) -> PlannerConfig:
    # As TABV's planner: from the guide path, one attempt.
    return dataclasses.replace(config, init_from_guide=True, retry_other_init=False)


def plan_esdf(occupancy, origin, resolution, start_pos, start_vel, start_acc, goal, config: PlannerConfig = PlannerConfig(),
              movers=None, goal_vel=None, d0: float = 0.4) -> PlanResult:
    """The ESDF baseline with ``planner.plan``'s signature; the distance transform is part of the call. As TABV's
    planner it starts from the guide path and makes one attempt (``init_from_guide``, no ``retry_other_init``)."""
    config = _tabv(config)
    m = make_map(occupancy, origin, resolution, config.robot_radius, config.max_inflation_voxels)
    start_pos, start_vel, start_acc, goal = (jnp.asarray(a, jnp.float32) for a in (start_pos, start_vel, start_acc, goal))
    return plan_with_collision(EsdfCollision(d0=d0), m, start_pos, start_vel, start_acc, goal, config, movers, goal_vel)


def plan_esdf_batch(occupancy, origin, resolution, start_pos, start_vel, start_acc, goal,
                    config: PlannerConfig = PlannerConfig(), movers=None, goal_vel=None, d0: float = 0.4, *,
                    pool_size: int = 1024, harvest: int | None = None, harvest_when: int | None = None,
                    rare_when: int | None = None, active: jax.Array | None = None) -> PlanResult:
    """``vmap(plan_esdf)`` through lane pools, as ``planner.plan_batch`` is ``vmap(plan)``."""
    config = _tabv(config)
    m = batch_maps(occupancy, origin, resolution, config)
    start_pos, start_vel, start_acc, goal = (jnp.asarray(a, jnp.float32) for a in (start_pos, start_vel, start_acc, goal))
    return plan_batch_with_collision(EsdfCollision(d0=d0), m, start_pos, start_vel, start_acc, goal, config, movers,
                                     goal_vel, pool_size=pool_size, harvest=harvest, harvest_when=harvest_when,
                                     rare_when=rare_when, active=active)
