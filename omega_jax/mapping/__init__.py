"""The robot's local occupancy map with the query-based update of the network's predictions."""

from omega_jax.mapping.local_map import (
    LocalMap,
    MapConfig,
    empty_at,
    empty_map,
    integrate,
    integrate_cloud,
    known,
    mark_predicted,
    occupied,
    query,
    recenter,
    voxel_centres,
    voxel_index,
)

__all__ = [
    "local_map", "LocalMap", "MapConfig", "empty_at", "empty_map", "integrate", "integrate_cloud", "known",
    "mark_predicted", "occupied", "query", "recenter", "voxel_centres", "voxel_index",
]
