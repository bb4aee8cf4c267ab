"""Batched analytic ray caster (planes, boxes, capsules, cylinders) and the robot's depth camera and LiDAR.

Our own caster because ``mjx.ray`` (3.17) has no cylinder intersection. Cost is
O(rays x primitives), so sensors first keep the k nearest primitives inside their view cone
(:func:`cull`); the result is exact whenever at most k primitives of a kind are in view. The LiDAR then splits
its beams into azimuth sectors and casts each sector against the primitives that reach into it
(:func:`cull_sectors`), which is exact whenever at most ``sector_k`` of the kept ones of a kind do.
"""

from __future__ import annotations

import dataclasses

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from omega_jax.geometry.primitives import KINDS, Prims, Scene, bounding_radius

__all__ = ["DepthCamera", "Lidar", "PointCloud", "RayHits", "cast", "cull", "cull_sectors", "depth_image", "scan"]

_EPS = 1e-9


@flax.struct.dataclass
class RayHits:
    """Per ray: dist (R,) m (``inf`` where nothing is hit within range), cls (R,) int32 class (0 = none)."""

    dist: jax.Array
    cls: jax.Array

    @property
    def hit(self) -> jax.Array:
        return jnp.isfinite(self.dist)


def _safe(x):
    return jnp.where(jnp.abs(x) < _EPS, jnp.where(x < 0, -_EPS, _EPS), x)


def _first_root(b, c):
    """Smallest non-negative t of t^2 + 2 b t + c = 0 (unit direction), else inf; (R, n) arrays."""
    disc = b * b - c
    t = -b - jnp.sqrt(jnp.maximum(disc, 0.0))
    return jnp.where((disc >= 0) & (t >= 0), t, jnp.inf)


def _hit_plane(o, d, size):
    t = -o[..., 2] / jnp.minimum(d[..., 2], -_EPS)
    p = o + t[..., None] * d
    inside = ((size[:, 0] <= 0) | (jnp.abs(p[..., 0]) <= size[:, 0])) & (
        (size[:, 1] <= 0) | (jnp.abs(p[..., 1]) <= size[:, 1]))
    # Planes are one-sided: only rays travelling against the normal hit (as in mj_ray).
    return jnp.where((d[..., 2] < -_EPS) & (t >= 0) & inside, t, jnp.inf)


def _hit_box(o, d, size):
    inv = 1.0 / _safe(d)
    t1, t2 = (-size - o) * inv, (size - o) * inv
    t_near = jnp.max(jnp.minimum(t1, t2), axis=-1)
    t_far = jnp.min(jnp.maximum(t1, t2), axis=-1)
    return jnp.where((t_far >= t_near) & (t_near >= 0), t_near, jnp.inf)


def _hit_side(o, d, r, half):
    """Lateral surface of the z-axis cylinder of radius r between z = +-half."""
    a = jnp.maximum(d[..., 0] ** 2 + d[..., 1] ** 2, _EPS)
    b = (o[..., 0] * d[..., 0] + o[..., 1] * d[..., 1]) / a
    c = (o[..., 0] ** 2 + o[..., 1] ** 2 - r**2) / a
    t = _first_root(b, c)
    return jnp.where(jnp.abs(o[..., 2] + t * d[..., 2]) <= half, t, jnp.inf)


def _hit_sphere(o, d, centre_z, r):
    oc = o - jnp.stack([jnp.zeros_like(centre_z), jnp.zeros_like(centre_z), centre_z], -1)
    return _first_root(jnp.sum(oc * d, -1), jnp.sum(oc * oc, -1) - r**2)


def _hit_capsule(o, d, size):
    r, half = size[:, 0], size[:, 1]
    return jnp.minimum(_hit_side(o, d, r, half), jnp.minimum(_hit_sphere(o, d, half, r), _hit_sphere(o, d, -half, r)))


def _hit_cylinder(o, d, size):
    r, half = size[:, 0], size[:, 1]
    caps = []
    for sign in (1.0, -1.0):
        t = (sign * half - o[..., 2]) / _safe(d[..., 2])
        p = o + t[..., None] * d
        caps.append(jnp.where((t >= 0) & (p[..., 0] ** 2 + p[..., 1] ** 2 <= r**2), t, jnp.inf))
    return jnp.minimum(_hit_side(o, d, r, half), jnp.minimum(*caps))


_HIT = {"plane": _hit_plane, "box": _hit_box, "capsule": _hit_capsule, "cylinder": _hit_cylinder}


def cast(scene: Scene, origin: jax.Array, dirs: jax.Array, max_range: float = jnp.inf) -> RayHits:
    """Nearest hit of rays from ``origin`` (3,) along unit ``dirs`` (R, 3), world frame, within ``max_range`` m."""
    best = jnp.full(dirs.shape[:1], jnp.inf)
    cls = jnp.zeros(dirs.shape[:1], jnp.int32)
    for kind, prims in scene.groups():
        # Rays in every primitive's local frame: (R, n, 3).
        o = jnp.einsum("nji,nj->ni", prims.rot, origin - prims.pos)[None]
        d = jnp.einsum("nji,rj->rni", prims.rot, dirs)
        t = jnp.where(prims.valid, _HIT[kind](o, d, prims.size), jnp.inf)
        i = jnp.argmin(t, axis=1)
        t = jnp.take_along_axis(t, i[:, None], 1)[:, 0]
        closer = t < best
        best = jnp.where(closer, t, best)
        cls = jnp.where(closer, prims.cls[i], cls)
    in_range = best <= max_range
    return RayHits(jnp.where(in_range, best, jnp.inf), jnp.where(in_range, cls, 0))


def cull(scene: Scene, origin, axis, half_angle: float, max_range: float, k: tuple[tuple[str, int], ...]) -> Scene:
    """Keep, per kind in ``k`` ((kind, count) pairs), the ``count`` nearest primitives whose bounding sphere
    meets the view cone (apex ``origin`` (3,), unit ``axis`` (3,), ``half_angle`` rad) within ``max_range`` m.

    Kinds not named in ``k`` (and planes) are kept whole; culled slots are marked invalid.
    """
    groups = {}
    for kind, count in k:
        prims: Prims = getattr(scene, kind)
        if prims.count <= count:
            continue
        rel = prims.pos - origin
        dist = jnp.linalg.norm(rel, axis=-1)
        rb = bounding_radius(kind, prims.size)
        cos = jnp.sum(rel * axis, -1) / jnp.maximum(dist, _EPS)
        spread = jnp.arcsin(jnp.clip(rb / jnp.maximum(dist, _EPS), 0.0, 1.0))
        in_cone = (dist <= rb) | (jnp.arccos(jnp.clip(cos, -1.0, 1.0)) <= half_angle + spread)
        score = jnp.where(prims.valid & in_cone & (dist - rb < max_range), dist - rb, jnp.inf)
        neg, idx = jax.lax.top_k(-score, count)
        groups[kind] = prims.take(idx, jnp.isfinite(neg))
    return scene.replace(**groups)


def _horizontal_radius(kind: str, prims: Prims, rot: jax.Array) -> jax.Array:
    """(n,) radius of a disc about each primitive's centre that contains its projection on the x-y plane of the
    frame whose axes are the columns of ``rot`` (3, 3), world frame."""
    axes = jnp.einsum("ji,njk->nik", rot, prims.rot)  # primitive axes (columns) in that frame
    spread_xy = jnp.linalg.norm(axes[:, :2, :], axis=1)  # (n, 3): x-y length of each unit axis
    if kind == "box":
        return jnp.sum(prims.size * spread_xy, -1)
    # Capsule and cylinder: a disc of radius r (any orientation) plus the half-length along the axis.
    return prims.size[:, 0] + prims.size[:, 1] * spread_xy[:, 2]


def cull_sectors(scene: Scene, origin, rot, centres: np.ndarray, half_width: np.ndarray, max_range: float,
                 k: tuple[tuple[str, int], ...]) -> Scene:
    """One scene per azimuth sector (leading axis S): per kind in ``k``, the ``count`` nearest primitives within
    ``max_range`` m of ``origin`` (3,) whose x-y projection (in the sensor frame ``rot`` (3, 3)) reaches into the
    sector of azimuths ``centres`` (S,) +- ``half_width`` (S,) rad. Other kinds are kept whole in every sector."""
    n_sectors = len(centres)
    groups = {}
    for kind in KINDS:
        prims, count = getattr(scene, kind), dict(k).get(kind)
        if count is None or prims.count <= count:
            groups[kind] = jax.tree.map(lambda a: jnp.broadcast_to(a, (n_sectors, *a.shape)), prims)
            continue
        rel = (prims.pos - origin) @ rot  # sensor frame
        dist, rb = jnp.linalg.norm(rel, axis=-1), bounding_radius(kind, prims.size)
        r_xy, d_xy = _horizontal_radius(kind, prims, rot), jnp.linalg.norm(rel[:, :2], axis=-1)
        spread = jnp.where(d_xy > r_xy, jnp.arcsin(jnp.clip(r_xy / jnp.maximum(d_xy, _EPS), 0.0, 1.0)), jnp.pi)
        gap = jnp.abs(jnp.remainder(jnp.arctan2(rel[:, 1], rel[:, 0])[None] - centres[:, None] + jnp.pi, 2 * jnp.pi) - jnp.pi)
        reaches = gap <= half_width[:, None] + spread[None] + 1e-4
        score = jnp.where(prims.valid & reaches & (dist - rb < max_range), dist - rb, jnp.inf)  # (S, n)
        neg, idx = jax.lax.top_k(-score, count)
        groups[kind] = prims.take(idx, jnp.isfinite(neg))
    return scene.replace(**groups)


@dataclasses.dataclass(frozen=True)
class DepthCamera:
    """Pinhole depth camera like the D435i: looks along body x, pixels row-major from the top-left (deg, m)."""

    width: int = 64
    height: int = 40
    hfov_deg: float = 87.0
    vfov_deg: float = 58.0
    max_range: float = 8.0
    offset: tuple[float, float, float] = (0.1, 0.0, 0.05)
    cull_k: tuple[tuple[str, int], ...] | None = (("box", 24), ("capsule", 48), ("cylinder", 16))

    def directions(self) -> np.ndarray:
        """(height * width, 3) unit ray directions in the body frame (x forward, y left, z up)."""
        tx = np.tan(np.radians(self.hfov_deg) / 2) * ((np.arange(self.width) + 0.5) / self.width * 2 - 1)
        ty = np.tan(np.radians(self.vfov_deg) / 2) * ((np.arange(self.height) + 0.5) / self.height * 2 - 1)
        u, v = np.meshgrid(-tx, -ty)  # image right = -y, image down = -z
        d = np.stack([np.ones_like(u), u, v], -1).reshape(-1, 3)
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def half_angle(self) -> float:
        """Half opening angle (rad) of the cone containing the frustum."""
        return float(np.arctan(np.hypot(np.tan(np.radians(self.hfov_deg) / 2), np.tan(np.radians(self.vfov_deg) / 2))))


@dataclasses.dataclass(frozen=True)
class Lidar:
    """Spinning 360-degree LiDAR: ``n_azimuth`` x ``n_elevation`` beams (deg, m). After ``cull_k``, each of
    ``sectors`` azimuth sectors is cast against the ``sector_k`` nearest primitives per kind that reach into it
    (:func:`cull_sectors`; ``sector_k`` None: every beam against every kept primitive, sector after sector, so that
    memory grows with one sector's beams; 1 sector: every beam at once). ``elevation_deg`` (first, last) may
    descend (beam rows from the top)."""

    n_azimuth: int = 180
    n_elevation: int = 16
    elevation_deg: tuple[float, float] = (-15.0, 15.0)
    max_range: float = 10.0
    offset: tuple[float, float, float] = (0.0, 0.0, 0.1)
    cull_k: tuple[tuple[str, int], ...] | None = (("box", 48), ("capsule", 128), ("cylinder", 48))
    # 18 sectors of 20 degrees, 16 / 48 / 16 primitives each: the scan is exact while no more of a kind reach
    # into one sector (see cull_sectors), and cheaper than every beam against every kept primitive.
    # Counts that are multiples of 16 keep XLA's float rounding that of the full scan.
    sectors: int = 18
    sector_k: tuple[tuple[str, int], ...] | None = (("box", 16), ("capsule", 48), ("cylinder", 16))

    def __post_init__(self):
        if not 1 <= self.sectors <= self.n_azimuth:
            raise ValueError(f"sectors must be in [1, n_azimuth={self.n_azimuth}], got {self.sectors}")

    def azimuths(self) -> np.ndarray:
        """(n_azimuth,) beam azimuths (rad) in the body frame."""
        return np.linspace(-np.pi, np.pi, self.n_azimuth, endpoint=False)

    def directions(self) -> np.ndarray:
        """(n_elevation * n_azimuth, 3) unit beam directions in the body frame, elevation-major."""
        el = np.radians(np.linspace(*self.elevation_deg, self.n_elevation))
        e, a = np.meshgrid(el, self.azimuths(), indexing="ij")
        return np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], -1).reshape(-1, 3)

    def sector_rays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The beams by azimuth sector: rays (S, G) indices into ``directions()`` (a sector's last ray repeated
        where it has fewer than G), where (n_rays,) each ray's flat index in rays, and per sector the centre and
        half-width (rad) of its beams' azimuths."""
        j = np.arange(self.n_azimuth)
        sector = j * self.sectors // self.n_azimuth
        size = np.bincount(sector, minlength=self.sectors).max()
        rays = np.zeros((self.sectors, size * self.n_elevation), np.int64)
        where = np.zeros(self.n_elevation * self.n_azimuth, np.int64)
        az = self.azimuths()
        centres, half = np.zeros(self.sectors), np.zeros(self.sectors)
        for s in range(self.sectors):
            cols = j[sector == s]
            centres[s], half[s] = (az[cols[0]] + az[cols[-1]]) / 2, (az[cols[-1]] - az[cols[0]]) / 2
            members = (np.arange(self.n_elevation)[:, None] * self.n_azimuth + cols).ravel()
            rays[s] = np.concatenate([members, np.full(rays.shape[1] - len(members), members[-1])])
            where[members] = s * rays.shape[1] + np.arange(len(members))
        return rays, where, centres, half

    def half_angle(self) -> float:
        return float(np.pi)


@flax.struct.dataclass
class PointCloud:
    """A sensor scan: points (R, 3) in the robot (body) frame, m, zero where ``hit`` is False; hit (R,) bool;
    cls (R,) int32 semantic class of the hit object; dist (R,) m along the ray (inf = no return)."""

    points: jax.Array
    hit: jax.Array
    cls: jax.Array
    dist: jax.Array


def scan(sensor: DepthCamera | Lidar, scene: Scene, pos: jax.Array, rot: jax.Array) -> PointCloud:
    """Cast ``sensor``'s rays from the robot at ``pos`` (3,) with body-to-world ``rot`` (3, 3) into ``scene``."""
    dirs_body = jnp.asarray(sensor.directions(), jnp.float32)
    offset = jnp.asarray(sensor.offset, jnp.float32)
    origin = pos + rot @ offset
    if sensor.cull_k is not None:
        scene = cull(scene, origin, rot[:, 0], sensor.half_angle(), sensor.max_range, sensor.cull_k)
    dirs = dirs_body @ rot.T
    if isinstance(sensor, Lidar) and sensor.sectors > 1:
        rays, where, centres, half = sensor.sector_rays()
        if sensor.sector_k is not None:
            scenes = cull_sectors(scene, origin, rot, centres, half, sensor.max_range, sensor.sector_k)
            by_sector = jax.vmap(lambda sc, d: cast(sc, origin, d, sensor.max_range))(scenes, dirs[rays])
        else:  # every kept primitive, one sector after the other (memory of one sector's rays x primitives)
            by_sector = jax.lax.map(lambda d: cast(scene, origin, d, sensor.max_range), dirs[rays])
        hits = jax.tree.map(lambda a: a.reshape(-1)[where], by_sector)
    else:
        hits = cast(scene, origin, dirs, sensor.max_range)
    points = jnp.where(hits.hit[:, None], offset + jnp.where(hits.hit, hits.dist, 0.0)[:, None] * dirs_body, 0.0)
    return PointCloud(points, hits.hit, hits.cls, hits.dist)


def depth_image(camera: DepthCamera, cloud: PointCloud) -> jax.Array:
    """(height, width) depth along the optical axis (m), 0 where there is no return."""
    return jnp.where(cloud.hit, cloud.points[:, 0] - camera.offset[0], 0.0).reshape(camera.height, camera.width)
