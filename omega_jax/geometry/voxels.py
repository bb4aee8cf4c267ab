"""Voxel indexing of a regular grid: voxel (i, j, k) covers ``origin + [i, i + 1) * resolution`` (and so on).

The one rule every grid of the package uses: the robot's local map (:mod:`omega_jax.mapping.local_map`) and the
planner's inflated grid (:mod:`omega_jax.planning.inflated_map`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["voxel_index"]


def voxel_index(points: jax.Array, origin: jax.Array, resolution, shape) -> tuple[jax.Array, jax.Array]:
    """Integer voxel indices (..., 3) int32 of points (..., 3) m in the grid at ``origin`` (3,) m with cubic
    voxels of ``resolution`` m and ``shape`` (3,) voxels, and whether each lies inside the grid (...) bool."""
    ijk = jnp.floor((points - origin) / resolution).astype(jnp.int32)
    inside = jnp.all((ijk >= 0) & (ijk < jnp.asarray(shape, jnp.int32)), axis=-1)
    return ijk, inside
