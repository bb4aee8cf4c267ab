"""Local 3-D occupancy grid for the planner: inflation, point queries, floor and ground height.

Conventions (EGO-Planner's grid map): voxel (i, j, k) covers ``origin + [i, i+1) * resolution`` (and so
on per axis); every query outside the grid is *occupied* (the floor is the layer below index 0, the
ceiling the layer above the top). The robot drives with its centre at the centre of layer 0, which
must therefore be free wherever it can drive. All functions are pure and shape-static.
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp

from omega_jax.geometry import voxels

__all__ = [
    "OccupancyMap",
    "floor_height",
    "ground_height",
    "height_above_floor",
    "inflate",
    "is_occupied",
    "make_map",
    "voxel_index",
]


@flax.struct.dataclass
class OccupancyMap:
    """An (inflated) occupancy grid. ``occupied``: (X, Y, Z) bool; ``origin``: (3,) m; ``resolution``: () m."""

    occupied: jax.Array
    origin: jax.Array
    resolution: jax.Array


def inflate(occupied: jax.Array, resolution: jax.Array, radius: float, max_voxels: int) -> jax.Array:
    """Dilate (X, Y, Z) bool ``occupied`` by a cube of half-width ceil(radius / resolution) voxels.

    The half-width is dynamic (``resolution`` may be traced) but capped by the static ``max_voxels``;
    the cube (not a ball) matches EGO-Planner's effective inflation ``res * ceil(r / res)``.
    """
    half = jnp.ceil(radius / resolution - 1e-6).astype(jnp.int32)
    out = occupied
    # A cube is separable: one 1-D dilation per axis instead of (2r+1)^3 shifted copies.
    for axis in range(3):
        pad = [(0, 0)] * 3
        pad[axis] = (max_voxels, max_voxels)
        padded = jnp.pad(out, pad, constant_values=False)
        acc = out
        for off in range(-max_voxels, max_voxels + 1):
            if off == 0:
                continue
            start = [0, 0, 0]
            start[axis] = max_voxels + off
            window = jax.lax.dynamic_slice(padded, start, out.shape)
            acc = acc | (window & (abs(off) <= half))
        out = acc
    return out

def make_map(occupancy: jax.Array, origin: jax.Array, resolution: jax.Array, radius: float, max_voxels: int) -> OccupancyMap:
    """Build an inflated map from a raw (X, Y, Z) bool/uint8 grid (non-zero = occupied)."""
    resolution = jnp.asarray(resolution, jnp.float32)
    occ = inflate(jnp.asarray(occupancy) != 0, resolution, radius, max_voxels)
    return OccupancyMap(occupied=occ, origin=jnp.asarray(origin, jnp.float32), resolution=resolution)


def voxel_index(m: OccupancyMap, p: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Integer voxel index (..., 3) of points p (..., 3) m, and whether it lies inside the grid (...)."""
    return voxels.voxel_index(p, m.origin, m.resolution, m.occupied.shape)


def grid_value(m: OccupancyMap, grid: jax.Array, p: jax.Array, outside: bool) -> jax.Array:
    """Values (...) of ``grid`` (X, Y, Z) bool, a grid of m's shape, at the voxels of points p (..., 3) m;
    ``outside`` where a point lies outside the grid."""
    idx, inside = voxel_index(m, p)
    idx = jnp.clip(idx, 0, jnp.array(grid.shape, jnp.int32) - 1)
    return jnp.where(inside, grid[idx[..., 0], idx[..., 1], idx[..., 2]], outside)


def is_occupied(m: OccupancyMap, p: jax.Array) -> jax.Array:
    """Occupancy (...) bool of points p (..., 3) m; outside the grid counts as occupied."""
    return grid_value(m, m.occupied, p, True)


def floor_height(m: OccupancyMap) -> jax.Array:
    """Height () m of the robot centre when driving: the centre of voxel layer 0."""
    return m.origin[2] + 0.5 * m.resolution


def height_above_floor(m: OccupancyMap, p: jax.Array) -> jax.Array:
    """Height (...) m of points p (..., 3) above the driving height; > ground_judge means airborne."""
    return p[..., 2] - floor_height(m)


def ground_height(m: OccupancyMap, xy: jax.Array) -> jax.Array:
    """Terrain height (...) m under xy (..., 2): centre of the lowest free voxel of the column.

    A column blocked from the floor up (an obstacle) gives the height just above its top; a fully
    occupied column gives the centre of the layer above the grid; off-map xy gives the floor height.
    """
    nz = m.occupied.shape[2]
    p = jnp.concatenate([xy, jnp.broadcast_to(floor_height(m), xy.shape[:-1])[..., None]], axis=-1)
    idx, inside = voxel_index(m, p)
    dims = jnp.array(m.occupied.shape, jnp.int32)
    idx = jnp.clip(idx, 0, dims - 1)
    column = m.occupied[idx[..., 0], idx[..., 1], :]
    first_free = jnp.where(jnp.any(~column, axis=-1), jnp.argmax(~column, axis=-1), nz)
    layer = jnp.where(inside, first_free, 0)
    return m.origin[2] + (layer + 0.5) * m.resolution
