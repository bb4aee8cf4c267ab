"""Which voxels of a grid one LiDAR scan observed: the occlusion rule of every generated SemanticKITTI label.

A voxel is **seen through** from a scan when its centre lies in front of the surface the scan measured along the
centre's line of sight: the centre falls inside the LiDAR's field of view, and its distance from the sensor plus
half a voxel is less than the range of the beam nearest to that line of sight (the range image as a z-buffer). A
voxel is **hit** when a return of the scan lies in it. A beam without a return carries no free-space information
(a real sensor cannot tell sky from an absorbing surface), so it sees nothing through.

This per-voxel line-of-sight test is the one SemanticKITTI's voxelizer applies: a voxel is valid (not in
``*.invalid``) when the straight line from its centre to some sensor position of the frame's window is not blocked,
or when it holds a return, and ``*.occluded`` marks what the frame's own position does not see through (its
occupied voxels included). Every voxel in front of a measured surface is seen, however far apart the beams are; a
ray march along the beams (as the local map integrates scans) would leave the voxels between beams unseen at range
(the HDL-64E's beams are 0.3 m apart at 40 m, the voxels 0.2 m). So: ``.invalid`` = not ``seen through | hit`` by
any scan of the window, ``.occluded`` = not seen through by the frame's own scan, or hit by it.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from omega_jax.geometry.raycast import Lidar
from omega_jax.geometry.voxels import voxel_index

__all__ = ["observe"]


@functools.partial(jax.jit, static_argnames=("lidar", "shape", "voxel_size"))
def observe(lidar: Lidar, dist: jax.Array, origin: jax.Array, rot: jax.Array, grid_origin: jax.Array,
            shape: tuple[int, int, int], voxel_size: float) -> tuple[jax.Array, jax.Array]:
    """The voxels one scan of ``lidar`` saw through and hit: (free, hit), both bool ``shape``.

    dist (R,) m: the range of each beam of ``lidar.directions()`` (R = n_elevation * n_azimuth, elevation-major),
    not finite where the beam gave no return. origin (3,) m: the sensor (not the robot: ``lidar.offset`` is not
    applied) and rot (3, 3): the sensor's axes (columns), both in the grid's frame. The grid: voxel (i, j, k) covers
    ``grid_origin + [i, i + 1) * voxel_size`` (and so on), grid_origin (3,) m, cubic voxels of ``voxel_size`` m.
    The beams must lie on the regular elevation x azimuth lattice ``lidar.directions()`` makes.
    """
    lo, hi = lidar.elevation_deg
    n_el, n_az = lidar.n_elevation, lidar.n_azimuth
    centres = [grid_origin[a] + (jnp.arange(shape[a]) + 0.5) * voxel_size - origin[a] for a in range(3)]
    rel = [centres[a].reshape([-1 if b == a else 1 for b in range(3)]) for a in range(3)]
    x, y, z = (rel[0] * rot[0, c] + rel[1] * rot[1, c] + rel[2] * rot[2, c] for c in range(3))  # sensor frame
    horizontal = jnp.sqrt(x * x + y * y)
    distance = jnp.sqrt(horizontal * horizontal + z * z)
    step_el = (hi - lo) / max(n_el - 1, 1)
    row = jnp.round((jnp.degrees(jnp.arctan2(z, horizontal)) - lo) / step_el).astype(jnp.int32)
    az0 = float(lidar.azimuths()[0])
    col = jnp.round((jnp.arctan2(y, x) - az0) % (2 * np.pi) / (2 * np.pi) * n_az).astype(jnp.int32) % n_az
    in_fov = (row >= 0) & (row < n_el)
    image = jnp.where(jnp.isfinite(dist), dist, 0.0).reshape(n_el, n_az)
    free = in_fov & (distance + 0.5 * voxel_size < image[jnp.clip(row, 0, n_el - 1), col])
    returned = jnp.isfinite(dist)
    dirs = jnp.asarray(lidar.directions(), jnp.float32) @ rot.T
    points = origin + jnp.where(returned, dist, 0.0)[:, None] * dirs
    ijk, inside = voxel_index(points, grid_origin, voxel_size, shape)
    flat = jnp.ravel_multi_index(tuple(ijk.T), shape, mode="clip")
    size = int(np.prod(shape))
    hit = jnp.zeros(size, bool).at[jnp.where(returned & inside, flat, size)].set(True, mode="drop")
    return free, hit.reshape(shape)
