"""Geometry shared by every part: obstacle primitives with exact signed distances, the batched ray caster with the
robot's depth camera and LiDAR models and their range noise, which voxels a LiDAR scan observed, uniform cubic B-splines and voxel indexing.
"""

from omega_jax.geometry.bspline import (
    BASIS,
    boundary_control_points,
    derivative_control_points,
    duration,
    evaluate_bspline,
    fit_bspline,
    num_valid,
    retime_bspline,
)
from omega_jax.geometry.primitives import (
    KINDS,
    SOLIDS,
    Prims,
    Scene,
    bounding_radius,
    clearance,
    signed_distances,
    voxel_class,
)
from omega_jax.geometry.raycast import (
    DepthCamera,
    Lidar,
    PointCloud,
    RayHits,
    cast,
    cull,
    cull_sectors,
    depth_image,
    scan,
)
from omega_jax.geometry.sensor_noise import D435I_NOISE, LIDAR_NOISE, NoiseConfig, add_noise, incidence_cosines
from omega_jax.geometry.visibility import in_view, observe
from omega_jax.geometry.voxels import voxel_index

__all__ = [
    "bspline", "primitives", "raycast", "sensor_noise", "visibility", "voxels", "BASIS", "D435I_NOISE", "DepthCamera",
    "KINDS", "LIDAR_NOISE", "Lidar", "NoiseConfig", "PointCloud", "Prims", "add_noise", "incidence_cosines",
    "RayHits", "SOLIDS", "Scene", "boundary_control_points", "bounding_radius", "cast", "clearance", "cull",
    "cull_sectors", "depth_image", "derivative_control_points", "duration", "evaluate_bspline", "fit_bspline",
    "in_view", "num_valid", "observe", "retime_bspline", "scan", "signed_distances", "voxel_index", "voxel_class",
]
