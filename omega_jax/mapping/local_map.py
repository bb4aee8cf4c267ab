"""Robot-centred local 3D occupancy map (log-odds), updated from point clouds, with the perception hook.

Per scan, voxels holding a return become more occupied and voxels the rays crossed become more free (one update
per voxel and scan, hits winning, as OctoMap does). :func:`mark_predicted` is AGRNav's query-based update:
voxels the network predicts occupied that no sensor has observed are marked occupied, until a real observation
replaces them or, with ``prediction_life`` runs, until they fade: each run takes 1 / life of ``predicted`` off
every unobserved voxel before adding its own predictions. Only fixed-shape arrays, so everything jits and vmaps.
"""

from __future__ import annotations

import dataclasses

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from omega_jax.geometry import voxels

__all__ = ["MapConfig", "LocalMap", "empty_at", "empty_map", "shift", "recenter", "voxel_index", "integrate",
           "integrate_cloud", "mark_predicted", "known", "occupied", "query", "voxel_centres"]


@dataclasses.dataclass(frozen=True)
class MapConfig:
    """Grid shape (voxels), voxel size (m), log-odds increments and clamp, free-space sampling step (voxels)."""

    shape: tuple[int, int, int] = (80, 80, 40)  # 8 x 8 x 4 m at 0.1 m
    resolution: float = 0.1
    z_min: float = -0.5  # height of the map's floor relative to the robot (m)
    hit: float = 0.85
    miss: float = -0.4
    clamp: tuple[float, float] = (-2.0, 3.5)
    predicted: float = 1.0  # log-odds given to predicted-occupied, unobserved voxels
    free_step: float = 0.5  # free-space samples every free_step voxels along a ray
    max_range: float = 8.0  # longest ray traced (m)
    fill_columns: bool = False  # mark the whole column of a predicted voxel, as AGRNav's ROS node does
    prediction_life: int = 0  # network runs a predicted voxel lasts, counting its own (1: each run replaces the
    # last one's; 0: it lasts until observed)

    def __post_init__(self):
        if self.prediction_life < 0:
            raise ValueError(f"MapConfig.prediction_life must be >= 0, got {self.prediction_life}")

    @property
    def extent(self) -> np.ndarray:
        return np.asarray(self.shape) * self.resolution


@flax.struct.dataclass
class LocalMap:
    """logodds (X, Y, Z) float32 (0 = unknown), observed (X, Y, Z) bool, origin (3,) world position (m) of the
    corner of voxel (0, 0, 0), completed (X, Y, Z) bool: voxels inside the grid of some network run since they
    entered the map (predicted occupied or free there)."""

    logodds: jax.Array
    observed: jax.Array
    origin: jax.Array
    completed: jax.Array


def _snap_origin(cfg: MapConfig, centre: jax.Array) -> jax.Array:
    # Origins on the voxel lattice, so re-centring shifts whole voxels and never resamples.
    corner = centre - jnp.asarray([cfg.extent[0] / 2, cfg.extent[1] / 2, -cfg.z_min])
    return jnp.round(corner / cfg.resolution) * cfg.resolution


def empty_at(cfg: MapConfig, origin) -> LocalMap:
    """An all-unknown map whose voxel (0, 0, 0) has its corner at ``origin`` (3,) m."""
    never = jnp.zeros(cfg.shape, bool)
    return LocalMap(jnp.zeros(cfg.shape, jnp.float32), never, jnp.asarray(origin), never)


def empty_map(cfg: MapConfig, centre: jax.Array) -> LocalMap:
    """An all-unknown map centred (in x, y) on ``centre`` (3,) m, whose floor is ``z_min`` below it."""
    return empty_at(cfg, _snap_origin(cfg, centre))


def shift(cfg: MapConfig, grid: jax.Array, origin: jax.Array, new_origin: jax.Array, fill) -> jax.Array:
    """A grid (X, Y, Z) of the map with corner ``origin`` (3,) m as seen from a map with corner ``new_origin``
    (both on the voxel lattice): cells outside the old grid get ``fill``."""
    step = jnp.round((new_origin - origin) / cfg.resolution).astype(jnp.int32)
    for axis in range(3):
        idx = jnp.arange(grid.shape[axis]) + step[axis]
        keep = (idx >= 0) & (idx < grid.shape[axis])  # explicit: take() would wrap negative indices
        shape = [1, 1, 1]
        shape[axis] = -1
        grid = jnp.where(keep.reshape(shape), jnp.take(grid, jnp.clip(idx, 0, grid.shape[axis] - 1), axis=axis), fill)
    return grid


def recenter(cfg: MapConfig, m: LocalMap, centre: jax.Array) -> LocalMap:
    """The map moved to be centred on ``centre`` (3,) m; cells that enter are unknown, cells that leave are lost."""
    origin = _snap_origin(cfg, centre)
    return LocalMap(shift(cfg, m.logodds, m.origin, origin, 0.0), shift(cfg, m.observed, m.origin, origin, False),
                    origin, shift(cfg, m.completed, m.origin, origin, False))


def voxel_index(cfg: MapConfig, m: LocalMap, points: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Flat voxel indices (...,) of world points (..., 3) and whether they lie inside the map."""
    ijk, inside = voxels.voxel_index(points, m.origin, cfg.resolution, cfg.shape)
    flat = jnp.ravel_multi_index(tuple(jnp.moveaxis(ijk, -1, 0)), cfg.shape, mode="clip")
    return flat, inside


def integrate(cfg: MapConfig, m: LocalMap, origin: jax.Array, dirs: jax.Array, dist: jax.Array,
              mark: jax.Array | None = None, valid: jax.Array | None = None) -> LocalMap:
    """Update the map with one scan: rays from ``origin`` (3,) along unit ``dirs`` (R, 3) (world frame) that
    returned at ``dist`` (R,) m (``inf`` = no return: free up to ``max_range``). ``mark`` (R,) bool: the
    returns that mark their voxel occupied (default all); the others only clear the ray up to them (returns
    on tracked movers, which the planner sees through their predicted paths instead). ``valid`` (R,) bool: the
    rays that measured anything (default all); the others (lost returns, ``geometry.sensor_noise``) change
    nothing."""
    hit = jnp.isfinite(dist)
    reach = jnp.where(hit, jnp.minimum(dist, cfg.max_range), cfg.max_range)
    n = int(np.ceil(cfg.max_range / (cfg.free_step * cfg.resolution)))
    s = (jnp.arange(n) + 0.5) * cfg.free_step * cfg.resolution
    # Free samples stop half a voxel short of the return so they never clear the hit voxel itself.
    along = s[None, :] < (reach - jnp.where(hit, 0.5 * cfg.resolution, 0.0))[:, None]
    free_idx, free_in = voxel_index(cfg, m, origin + s[None, :, None] * dirs[:, None, :])
    hit_idx, hit_in = voxel_index(cfg, m, origin + jnp.where(hit, dist, 0.0)[:, None] * dirs)
    size = int(np.prod(cfg.shape))

    def voxels(idx, keep):
        # A set of True with the unkept indices dropped, not a max of bools: XLA's CPU scatter with a max
        # combiner is slower.
        return jnp.zeros(size, bool).at[jnp.where(keep, idx, size).ravel()].set(True, mode="drop")

    if valid is not None:
        along, hit = along & valid[:, None], hit & valid
    free = voxels(free_idx, along & free_in)
    marks = hit & hit_in & (dist <= cfg.max_range)
    occ = voxels(hit_idx, marks if mark is None else marks & mark)
    free, occ = free.reshape(cfg.shape), occ.reshape(cfg.shape)
    delta = jnp.where(occ, cfg.hit, jnp.where(free, cfg.miss, 0.0))
    seen = occ | free
    # A first observation replaces whatever prediction the voxel held.
    prior = jnp.where(m.observed, m.logodds, 0.0)
    logodds = jnp.where(seen, jnp.clip(prior + delta, *cfg.clamp), m.logodds)
    return m.replace(logodds=logodds, observed=m.observed | seen)


def integrate_cloud(cfg: MapConfig, m: LocalMap, pos: jax.Array, rot: jax.Array, sensor_offset, dirs_body, dist,
                    mark: jax.Array | None = None, valid: jax.Array | None = None):
    """:func:`integrate` for a sensor on the robot at ``pos`` (3,) / ``rot`` (3, 3) with body-frame ``dirs_body``
    (R, 3) mounted at ``sensor_offset`` (3,) m, e.g. the fields of a :class:`omega_jax.geometry.raycast.PointCloud`."""
    return integrate(cfg, m, pos + rot @ jnp.asarray(sensor_offset), jnp.asarray(dirs_body) @ rot.T, dist, mark,
                     valid)


def mark_predicted(cfg: MapConfig, m: LocalMap, predicted: jax.Array, covered: jax.Array | None = None) -> LocalMap:
    """Query-based update: voxels ``predicted`` occupied (X, Y, Z) bool that were never observed get log-odds
    ``cfg.predicted`` (whole columns if ``cfg.fill_columns``); observed voxels keep their evidence; earlier
    predictions fade by ``cfg.predicted / cfg.prediction_life`` (a voxel last predicted ``prediction_life`` runs ago
    is unknown again). ``covered`` (X, Y, Z) bool, the voxels inside the network's grid, are added to
    ``completed``."""
    if cfg.fill_columns:
        predicted = jnp.broadcast_to(jnp.any(predicted, axis=2, keepdims=True), cfg.shape)
    mark = predicted & ~m.observed
    logodds = m.logodds
    if cfg.prediction_life > 0:
        step = cfg.predicted / cfg.prediction_life
        # Half a step of slack: life steps of predicted / life take predicted to 0 up to rounding.
        faded = jnp.where(logodds - step > 0.5 * step, logodds - step, 0.0)
        logodds = jnp.where(m.observed, logodds, faded)
    completed = m.completed if covered is None else m.completed | covered
    return m.replace(logodds=jnp.where(mark, jnp.maximum(logodds, cfg.predicted), logodds), completed=completed)


def known(m: LocalMap) -> jax.Array:
    """(X, Y, Z) bool: voxels the LiDAR has observed or a network run has completed."""
    return m.observed | m.completed


def occupied(m: LocalMap) -> jax.Array:
    """(X, Y, Z) bool: voxels more likely occupied than free."""
    return m.logodds > 0


def query(cfg: MapConfig, m: LocalMap, points: jax.Array) -> jax.Array:
    """Occupancy (...,) bool of world points (..., 3); points outside the map are not occupied."""
    flat, inside = voxel_index(cfg, m, points)
    return inside & (m.logodds.ravel()[flat] > 0)


def voxel_centres(cfg: MapConfig, m: LocalMap) -> jax.Array:
    """(X, Y, Z, 3) world coordinates (m) of the voxel centres."""
    axes = [jnp.arange(n) for n in cfg.shape]
    ijk = jnp.stack(jnp.meshgrid(*axes, indexing="ij"), -1)
    return m.origin + (ijk + 0.5) * cfg.resolution
