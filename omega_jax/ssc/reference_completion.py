"""Network-free completions of a voxelized scan: reference rows for the hidden-voxel metrics (issue #40).

A network's hidden IoU (:func:`omega_jax.ssc.metrics.hidden_confusion`) reads as a gain over these:

* :func:`observed_only`: occupied exactly where the input is, empty elsewhere. Every voxel it fills is observed,
  so its hidden IoU is 0 by construction: the floor.
* :func:`geometric_completion`: the input grown into the space it hides, by two rules of thumb: surfaces have
  thickness (each occupied voxel fills ``depth`` m behind itself along the sensor's ray), and structure stands
  on the ground (each occupied column is extruded down to the ground level). Neither rule fills a voxel the scan
  saw through.

The input has no classes. :func:`height_classes` gives occupied voxels a class by height alone: within one
voxel of the ground level road (9), above it vegetation (15), the most frequent ground and non-ground classes of
the SemanticKITTI training set (``losses.SC_CLASS_FREQ``). Grids are (X, Y, Z) numpy arrays, z up, in the
SemanticKITTI layout (:mod:`omega_jax.ssc.kitti`); the sensor sits at the LiDAR frame's origin, ``-origin /
voxel_size`` in voxel units.
"""

from __future__ import annotations

import numpy as np

from omega_jax.ssc.data import KITTI_ORIGIN, VOXEL_SIZE

__all__ = ["ABOVE_CLASS", "GROUND_CLASS", "geometric_completion", "ground_level", "height_classes", "observed_only"]

GROUND_CLASS = 9  # road
ABOVE_CLASS = 15  # vegetation


def ground_level(occupancy: np.ndarray) -> int:
    """The ground's z index: the most common lowest occupied voxel of the occupied (x, y) columns (0 if none)."""
    occupancy = np.asarray(occupancy, bool)
    any_occupied = occupancy.any(axis=2)
    if not any_occupied.any():
        return 0
    lowest = np.argmax(occupancy, axis=2)[any_occupied]
    return int(np.bincount(lowest).argmax())


def height_classes(occupancy: np.ndarray, ground: int | None = None) -> np.ndarray:
    """uint8 classes of an occupancy grid (bool (X, Y, Z)): 0 empty, :data:`GROUND_CLASS` at z <= ground + 1,
    :data:`ABOVE_CLASS` above; ``ground`` defaults to :func:`ground_level`."""
    occupancy = np.asarray(occupancy, bool)
    ground = ground_level(occupancy) if ground is None else ground
    low = (np.arange(occupancy.shape[2]) <= ground + 1)[None, None, :]
    return np.where(occupancy, np.where(low, GROUND_CLASS, ABOVE_CLASS), 0).astype(np.uint8)


def observed_only(occupancy: np.ndarray, ground: int | None = None) -> np.ndarray:
    """uint8 (X, Y, Z) prediction: the input's occupied voxels with :func:`height_classes`, empty elsewhere."""
    return height_classes(occupancy, ground)


def geometric_completion(occupancy: np.ndarray, free: np.ndarray | None = None, depth: float = 0.6,
                         extrude: bool = True, ground: int | None = None,
                         origin: tuple[float, float, float] = KITTI_ORIGIN,
                         voxel_size: float = VOXEL_SIZE) -> np.ndarray:
    """uint8 (X, Y, Z) prediction: the input grown behind its surfaces and down to the ground, with classes.

    occupancy (bool (X, Y, Z)): the voxelized input; free (bool, same shape, optional): voxels the scan saw
    through (``metrics.input_observation``), never filled. depth m >= 0: each occupied voxel fills the voxels its
    ray from the sensor passes beyond its centre, up to ``depth`` m (sampled every half voxel). extrude: then every
    voxel below a filled one, down to the ``ground`` z index (default :func:`ground_level` of the input), is
    filled. Classes by :func:`height_classes` of the filled grid (the same ground). origin m: the grid's lower
    corner in the LiDAR frame, cubic voxels of ``voxel_size`` m. Contains the input's occupancy.
    """
    occupancy = np.asarray(occupancy, bool)
    shape = np.asarray(occupancy.shape)
    blocked = np.zeros(occupancy.shape, bool) if free is None else np.asarray(free, bool) & ~occupancy
    ground = ground_level(occupancy) if ground is None else ground
    filled = occupancy.copy()
    steps = int(np.floor(depth / (0.5 * voxel_size) + 1e-9))
    if steps > 0:
        sensor = -np.asarray(origin, np.float64) / voxel_size  # voxel units
        centres = np.argwhere(occupancy) + 0.5
        ray = centres - sensor
        ray /= np.maximum(np.linalg.norm(ray, axis=1, keepdims=True), 1e-9)
        t = 0.5 * np.arange(1, steps + 1)  # voxels beyond the centre
        idx = np.floor(centres[:, None, :] + t[None, :, None] * ray[:, None, :]).astype(np.int64).reshape(-1, 3)
        idx = idx[((idx >= 0) & (idx < shape)).all(axis=1)]
        filled[tuple(idx.T)] = True
        filled &= ~blocked
    if extrude:
        # At or below a filled voxel of its column: a cumulative or from the top down.
        below = np.flip(np.logical_or.accumulate(np.flip(filled, axis=2), axis=2), axis=2)
        filled |= below & (np.arange(occupancy.shape[2]) >= ground)[None, None, :]
        filled &= ~blocked
    return height_classes(filled, ground)
