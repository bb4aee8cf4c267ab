"""Range noise and dropouts of a scan: depth error that grows with range, and no return where a ray meets the
surface at a grazing angle or at random.

A stereo depth camera (the D435i) triangulates, so its depth error grows with the square of range,
sigma(d) = ``sigma_quadratic`` * d^2 (sigma = d^2 * subpixel / (focal length * baseline)); a time-of-flight LiDAR's
error is roughly constant, ``sigma_constant``. Both lose returns off surfaces seen edge-on. The surface's angle is
estimated from the noise-free scan's neighbouring returns on the sensor's pixel grid (camera rows x columns, LiDAR
elevations x azimuths), taking on each axis the neighbour nearer in range so that a single depth edge does not
count as a slanted surface. Noise moves a return along its ray; its class stays.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from omega_jax.geometry.raycast import DepthCamera, Lidar, PointCloud

__all__ = ["NoiseConfig", "D435I_NOISE", "LIDAR_NOISE", "pixel_grid", "incidence_cosines", "sigma", "add_noise"]


@dataclasses.dataclass(frozen=True)
class NoiseConfig:
    """Range noise and dropouts of one sensor: sigma(d) = sigma_constant + sigma_quadratic * d^2 (m; the standard
    deviation of the error along the ray at range d m); returns whose ray is more than ``grazing_deg`` degrees from
    the surface normal drop out; every other return drops with probability ``dropout``."""

    sigma_constant: float = 0.0  # m
    sigma_quadratic: float = 0.0  # 1/m: m of error per m^2 of range
    grazing_deg: float = 90.0  # degrees from the surface normal beyond which a return is lost (90: never)
    dropout: float = 0.0  # probability that any return is lost

    def __post_init__(self):
        for name in ("sigma_constant", "sigma_quadratic"):
            if getattr(self, name) < 0:
                raise ValueError(f"NoiseConfig.{name} must be >= 0, got {getattr(self, name)}")
        if not 0.0 < self.grazing_deg <= 90.0:
            raise ValueError(f"NoiseConfig.grazing_deg must be in (0, 90], got {self.grazing_deg}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"NoiseConfig.dropout must be in [0, 1), got {self.dropout}")

    @property
    def active(self) -> bool:
        """Whether the noise changes a scan at all (the default config does not)."""
        return self != NoiseConfig()


# A D435i-like stereo camera: 848 px across 87 degrees (focal length 447 px), 50 mm baseline, 0.08 px subpixel
# accuracy: 0.08 / (447 * 0.05) = 0.0036 m per m^2 (1.4 cm at 2 m, 23 cm at 8 m); no depth off surfaces more than
# 75 degrees from facing the camera; 1 % of pixels lost at random.
D435I_NOISE = NoiseConfig(sigma_constant=0.0, sigma_quadratic=0.0036, grazing_deg=75.0, dropout=0.01)
# A 16-beam spinning LiDAR (VLP-16-like): 3 cm range error at any range, returns lost beyond 85 degrees.
LIDAR_NOISE = NoiseConfig(sigma_constant=0.03, sigma_quadratic=0.0, grazing_deg=85.0, dropout=0.0)


def pixel_grid(sensor: DepthCamera | Lidar) -> tuple[int, int, bool]:
    """(rows, columns, wraps) of the sensor's rays: the camera's image (height, width), the LiDAR's (elevations,
    azimuths), whose columns wrap around (the ray order of ``sensor.directions()``)."""
    if isinstance(sensor, Lidar):
        return sensor.n_elevation, sensor.n_azimuth, True
    return sensor.height, sensor.width, False


def _nearer_neighbour_step(p: jax.Array, dist: jax.Array, hit: jax.Array, axis: int, wraps: bool):
    """Per ray, the difference (rows, cols, 3) m to its neighbour along ``axis`` (the one on either side nearer in
    range, both among returns), and whether there is one."""
    n = p.shape[axis]

    def shifted(a, step, fill):
        rolled = jnp.roll(a, step, axis=axis)
        if wraps:
            return rolled
        edge = jnp.arange(n) == (0 if step > 0 else n - 1)  # the rolled-in row or column has no neighbour
        shape = [1, 1] + [1] * (a.ndim - 2)
        shape[axis] = n
        return jnp.where(edge.reshape(shape), fill, rolled)

    steps = []
    for step in (1, -1):
        q, dq, hq = shifted(p, step, 0.0), shifted(dist, step, jnp.inf), shifted(hit, step, False)
        ok = hq & hit
        gap = jnp.where(ok, jnp.abs(dq - dist), jnp.inf)
        steps.append((jnp.where(ok[..., None], (q - p) * step, 0.0), gap, ok))
    (a, gap_a, ok_a), (b, gap_b, ok_b) = steps
    first = gap_a <= gap_b
    return jnp.where(first[..., None], a, b), ok_a | ok_b


def incidence_cosines(sensor: DepthCamera | Lidar, cloud: PointCloud) -> jax.Array:
    """(R,) |cos| of the angle between each return's ray and the surface normal estimated from its neighbouring
    returns (1: facing the sensor, 0: edge-on); 1 where a return has no neighbour on an axis (nothing to judge)
    and 0 where there is no return."""
    rows, cols, wraps = pixel_grid(sensor)
    offset = jnp.asarray(sensor.offset, cloud.points.dtype)
    p = cloud.points.reshape(rows, cols, 3)
    dist = jnp.where(cloud.hit, cloud.dist, jnp.inf).reshape(rows, cols)
    hit = cloud.hit.reshape(rows, cols)
    du, ok_u = _nearer_neighbour_step(p, dist, hit, 1, wraps)
    dv, ok_v = _nearer_neighbour_step(p, dist, hit, 0, False)
    normal = jnp.cross(du, dv)
    ray = p - offset
    norm = jnp.linalg.norm(normal, axis=-1) * jnp.linalg.norm(ray, axis=-1)
    cos = jnp.abs(jnp.sum(normal * ray, axis=-1)) / jnp.where(norm > 0, norm, 1.0)
    cos = jnp.where(ok_u & ok_v & (norm > 0), cos, 1.0)
    return jnp.where(hit, cos, 0.0).reshape(-1)


def sigma(cfg: NoiseConfig, dist: jax.Array) -> jax.Array:
    """Standard deviation (m) of the range error at range ``dist`` (m)."""
    return cfg.sigma_constant + cfg.sigma_quadratic * dist**2


def add_noise(cfg: NoiseConfig, sensor: DepthCamera | Lidar, key: jax.Array, cloud: PointCloud
              ) -> tuple[PointCloud, jax.Array]:
    """The noisy scan of a noise-free one and which rays still measure anything, valid (R,) bool: lost returns
    (grazing, random, or pushed beyond the sensor's range or behind it) have no return and are not valid (they
    say nothing about free space, unlike a ray that hit nothing); rays without a return stay valid."""
    k_range, k_drop = jax.random.split(key)
    cos = incidence_cosines(sensor, cloud)
    lost = cos < np.cos(np.radians(cfg.grazing_deg)) if cfg.grazing_deg < 90.0 else jnp.zeros_like(cloud.hit)
    if cfg.dropout > 0:
        lost = lost | jax.random.bernoulli(k_drop, cfg.dropout, cloud.hit.shape)
    d = jnp.where(cloud.hit, cloud.dist, 0.0)
    noisy = d + sigma(cfg, d) * jax.random.normal(k_range, d.shape, d.dtype)
    lost = cloud.hit & (lost | (noisy <= 0) | (noisy > sensor.max_range))
    hit = cloud.hit & ~lost
    offset = jnp.asarray(sensor.offset, cloud.points.dtype)
    dirs = jnp.asarray(sensor.directions(), cloud.points.dtype)
    points = jnp.where(hit[:, None], offset + jnp.where(hit, noisy, 0.0)[:, None] * dirs, 0.0)
    out = PointCloud(points, hit, jnp.where(hit, cloud.cls, 0), jnp.where(hit, noisy, jnp.inf))
    return out, ~lost
