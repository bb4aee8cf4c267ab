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

A forward depth camera (:class:`~omega_jax.geometry.raycast.DepthCamera`) follows the same rule on its pixel grid:
a voxel centre is in view when it projects into the image (in front of the camera, inside its horizontal and
vertical field of view), its beam is the pixel it projects into, and the camera's range image (rows x columns, the
ray order of ``camera.directions()``) is the z-buffer. Voxels outside the frustum are never seen through.

A cloud whose points do not lie on the beam lattice (a real scan, the centres of a voxelized scan) is first cast
into a range image on a chosen lattice (:func:`range_image`: each beam cell keeps its nearest point), and the same
rule runs on that image (:func:`observe_points`).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from omega_jax.geometry.raycast import DepthCamera, Lidar
from omega_jax.geometry.voxels import voxel_index

__all__ = ["in_view", "observe", "observe_points", "range_image"]


def _beam_cell(lidar: Lidar, x: jax.Array, y: jax.Array, z: jax.Array):
    """The beam of ``lidar``'s lattice nearest to the line of sight to sensor-frame offsets (x, y, z) m (arrays of
    one shape): its row and column (int32; the row may lie outside 0..n_elevation - 1), the distance m, and
    in_fov (bool): whether that row exists."""
    lo, hi = lidar.elevation_deg
    n_el, n_az = lidar.n_elevation, lidar.n_azimuth
    horizontal = jnp.sqrt(x * x + y * y)
    distance = jnp.sqrt(horizontal * horizontal + z * z)
    step_el = (hi - lo) / max(n_el - 1, 1)
    row = jnp.round((jnp.degrees(jnp.arctan2(z, horizontal)) - lo) / step_el).astype(jnp.int32)
    az0 = float(lidar.azimuths()[0])
    col = jnp.round((jnp.arctan2(y, x) - az0) % (2 * np.pi) / (2 * np.pi) * n_az).astype(jnp.int32) % n_az
    return row, col, distance, (row >= 0) & (row < n_el)


def _pixel_cell(camera: DepthCamera, x: jax.Array, y: jax.Array, z: jax.Array):
    """The pixel of ``camera`` that the line of sight to sensor-frame offsets (x, y, z) m (arrays of one shape)
    passes through: its row and column (int32, clipped into the image), the distance m, and in_fov (bool): whether
    the offset lies in front of the camera and projects inside the image."""
    tan_h, tan_v = np.tan(np.radians(camera.hfov_deg) / 2), np.tan(np.radians(camera.vfov_deg) / 2)
    distance = jnp.sqrt(x * x + y * y + z * z)
    ahead = x > 0
    safe = jnp.where(ahead, x, 1.0)
    # directions() puts pixel centres at tan = tan_half * ((i + 0.5) / n * 2 - 1), image right = -y, down = -z.
    u = (-y / safe / tan_h + 1) / 2 * camera.width
    v = (-z / safe / tan_v + 1) / 2 * camera.height
    in_fov = ahead & (u >= 0) & (u < camera.width) & (v >= 0) & (v < camera.height)
    col = jnp.clip(jnp.floor(u), 0, camera.width - 1).astype(jnp.int32)
    row = jnp.clip(jnp.floor(v), 0, camera.height - 1).astype(jnp.int32)
    return row, col, distance, in_fov


def _lattice(sensor: Lidar | DepthCamera) -> tuple[int, int]:
    """(rows, columns) of the sensor's rays in ``directions()`` order: (elevations, azimuths) or (height, width)."""
    if isinstance(sensor, DepthCamera):
        return sensor.height, sensor.width
    return sensor.n_elevation, sensor.n_azimuth


def _cell(sensor: Lidar | DepthCamera, x: jax.Array, y: jax.Array, z: jax.Array):
    """:func:`_beam_cell` of a LiDAR, :func:`_pixel_cell` of a depth camera."""
    if isinstance(sensor, DepthCamera):
        return _pixel_cell(sensor, x, y, z)
    return _beam_cell(sensor, x, y, z)


def in_view(sensor: Lidar | DepthCamera, offsets: jax.Array) -> jax.Array:
    """(...,) bool: whether sensor-frame offsets (..., 3) m lie inside ``sensor``'s field of view (the rule of
    :func:`observe`) and within its ``max_range``: where a scan could see, occlusion aside."""
    _, _, distance, in_fov = _cell(sensor, offsets[..., 0], offsets[..., 1], offsets[..., 2])
    return in_fov & (distance <= sensor.max_range)


def _hit_voxels(points: jax.Array, valid: jax.Array, grid_origin: jax.Array, shape: tuple[int, int, int],
                voxel_size: float) -> jax.Array:
    """bool ``shape``: the voxels holding at least one of the valid points (N, 3) m."""
    ijk, inside = voxel_index(points, grid_origin, voxel_size, shape)
    flat = jnp.ravel_multi_index(tuple(ijk.T), shape, mode="clip")
    size = int(np.prod(shape))
    hit = jnp.zeros(size, bool).at[jnp.where(valid & inside, flat, size)].set(True, mode="drop")
    return hit.reshape(shape)


@functools.partial(jax.jit, static_argnames=("lidar", "shape", "voxel_size"))
def observe(lidar: Lidar | DepthCamera, dist: jax.Array, origin: jax.Array, rot: jax.Array, grid_origin: jax.Array,
            shape: tuple[int, int, int], voxel_size: float) -> tuple[jax.Array, jax.Array]:
    """The voxels one scan of ``lidar`` saw through and hit: (free, hit), both bool ``shape``.

    dist (R,) m: the range of each beam of ``lidar.directions()`` (R = n_elevation * n_azimuth, elevation-major),
    not finite where the beam gave no return. origin (3,) m: the sensor (not the robot: ``lidar.offset`` is not
    applied) and rot (3, 3): the sensor's axes (columns), both in the grid's frame. The grid: voxel (i, j, k) covers
    ``grid_origin + [i, i + 1) * voxel_size`` (and so on), grid_origin (3,) m, cubic voxels of ``voxel_size`` m.
    The beams must lie on the regular elevation x azimuth lattice ``lidar.directions()`` makes; ``lidar`` may also
    be a depth camera (R = height * width rays, row-major from the top-left): then only voxels inside its frustum
    can be seen through.
    """
    n_el, n_az = _lattice(lidar)
    centres = [grid_origin[a] + (jnp.arange(shape[a]) + 0.5) * voxel_size - origin[a] for a in range(3)]
    rel = [centres[a].reshape([-1 if b == a else 1 for b in range(3)]) for a in range(3)]
    x, y, z = (rel[0] * rot[0, c] + rel[1] * rot[1, c] + rel[2] * rot[2, c] for c in range(3))  # sensor frame
    row, col, distance, in_fov = _cell(lidar, x, y, z)
    image = jnp.where(jnp.isfinite(dist), dist, 0.0).reshape(n_el, n_az)
    free = in_fov & (distance + 0.5 * voxel_size < image[jnp.clip(row, 0, n_el - 1), col])
    returned = jnp.isfinite(dist)
    dirs = jnp.asarray(lidar.directions(), jnp.float32) @ rot.T
    points = origin + jnp.where(returned, dist, 0.0)[:, None] * dirs
    return free, _hit_voxels(points, returned, grid_origin, shape, voxel_size)


@functools.partial(jax.jit, static_argnames="lidar")
def range_image(lidar: Lidar | DepthCamera, points: jax.Array, valid: jax.Array, origin: jax.Array, rot: jax.Array) -> jax.Array:
    """The range image of a point cloud on ``lidar``'s beam lattice: (R,) float32 m, ``inf`` where no point falls.

    points (N, 3) m with valid (N,) bool, origin (3,) m and rot (3, 3) (the sensor's axes as columns), all in one
    frame. Each point goes to the beam nearest to its line of sight (as :func:`observe` assigns voxels to beams)
    and each beam keeps its nearest point, so a scan whose points lie on the lattice gives back its ranges, and
    a cloud off the lattice (a real sensor, voxel centres) gives the z-buffer that sees nothing through any of
    its points. Points outside the lattice's elevation rows (a depth camera's image) are dropped.
    """
    rel = (jnp.asarray(points, jnp.float32) - origin) @ rot  # sensor frame
    row, col, distance, in_fov = _cell(lidar, rel[:, 0], rel[:, 1], rel[:, 2])
    rows, cols = _lattice(lidar)
    size = rows * cols
    cell = jnp.where(valid & in_fov, row * cols + col, size)
    return jnp.full(size, jnp.inf, jnp.float32).at[cell].min(distance, mode="drop")


@functools.partial(jax.jit, static_argnames=("lidar", "shape", "voxel_size"))
def observe_points(lidar: Lidar | DepthCamera, points: jax.Array, valid: jax.Array, origin: jax.Array, rot: jax.Array,
                   grid_origin: jax.Array, shape: tuple[int, int, int], voxel_size: float) -> tuple[jax.Array, jax.Array]:
    """:func:`observe` for a point cloud off the beam lattice: (free, hit), both bool ``shape``.

    free: the voxels seen through by the rule of :func:`observe` on the cloud's :func:`range_image` (so the
    lattice ``lidar`` sets the z-buffer's resolution: a beam cell without a point sees nothing through). hit:
    the voxels holding a valid point (the exact points, not their beams' lattice directions). points (N, 3) m,
    valid (N,) bool, the sensor and the grid as in :func:`observe`.
    """
    free, _ = observe(lidar, range_image(lidar, points, valid, origin, rot), origin, rot, grid_origin, shape, voxel_size)
    return free, _hit_voxels(jnp.asarray(points, jnp.float32), valid, grid_origin, shape, voxel_size)
