"""Observed voxels of a LiDAR scan against brute-force numpy references: the rule itself, and line of sight."""

import jax.numpy as jnp
import numpy as np
import pytest

from omega_jax.geometry import primitives, raycast, visibility

LIDAR = raycast.Lidar(n_azimuth=96, n_elevation=12, elevation_deg=(8.0, -20.0), max_range=12.0, offset=(0.0, 0.0, 0.0),
                      cull_k=None, sector_k=None)  # fmt: skip
FINE = raycast.Lidar(n_azimuth=360, n_elevation=29, elevation_deg=(8.0, -20.0), max_range=12.0, offset=(0.0, 0.0, 0.0),
                     cull_k=None, sector_k=None)  # fmt: skip
GRID_ORIGIN, SHAPE, VS = np.array([-6.0, -5.0, -1.6]), (60, 50, 16), 0.2


def _rot(yaw, pitch):
    cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    return np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]]) @ np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])


def _observe(dist, origin, rot, lidar=LIDAR):
    free, hit = visibility.observe(lidar, jnp.asarray(dist, jnp.float32), jnp.asarray(origin, jnp.float32),
                                   jnp.asarray(rot, jnp.float32), jnp.asarray(GRID_ORIGIN, jnp.float32), SHAPE, VS)
    return np.asarray(free), np.asarray(hit)


def _centres():
    axes = [GRID_ORIGIN[a] + (np.arange(SHAPE[a]) + 0.5) * VS for a in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1)


def test_observe_matches_brute_force_nearest_beam():
    """The rule, evaluated voxel by voxel in float64 with the nearest beam found by searching every beam."""
    rng = np.random.default_rng(0)
    origin, rot = np.array([0.13, -0.21, 0.07]), _rot(0.4, 0.1)
    dist = rng.uniform(0.5, 9.0, LIDAR.n_elevation * LIDAR.n_azimuth)
    dist[rng.random(dist.shape) < 0.1] = np.inf  # no return: no information
    free, hit = _observe(dist, origin, rot)

    v = (_centres() - origin) @ rot  # sensor frame
    el = np.degrees(np.arctan2(v[..., 2], np.hypot(v[..., 0], v[..., 1])))
    az = np.arctan2(v[..., 1], v[..., 0])
    beam_el = np.linspace(*LIDAR.elevation_deg, LIDAR.n_elevation)
    row = np.argmin(np.abs(el[..., None] - beam_el), -1)
    gap = np.abs(np.angle(np.exp(1j * (az[..., None] - LIDAR.azimuths()))))
    col = np.argmin(gap, -1)
    step = abs(beam_el[1] - beam_el[0])
    in_fov = (el <= beam_el.max() + step / 2) & (el >= beam_el.min() - step / 2)
    depth = np.where(np.isfinite(dist), dist, 0.0).reshape(LIDAR.n_elevation, LIDAR.n_azimuth)[row, col]
    ref_free = in_fov & (np.linalg.norm(v, axis=-1) + VS / 2 < depth)
    points = origin + dist[np.isfinite(dist), None] * (LIDAR.directions()[np.isfinite(dist)] @ rot.T)
    idx = np.floor((points - GRID_ORIGIN) / VS).astype(int)
    idx = idx[((idx >= 0) & (idx < SHAPE)).all(1)]
    ref_hit = np.zeros(SHAPE, bool)
    ref_hit[tuple(idx.T)] = True

    assert ref_free.sum() > 5000 and ref_hit.sum() > 300
    assert (free != ref_free).mean() < 1e-4  # float32 against float64 at beam and range boundaries only
    np.testing.assert_array_equal(hit, ref_hit)


def _room():
    """Walls of a 10 x 8 m room, a pillar box and a cylinder inside, on a floor slab (world frame, m)."""
    boxes = np.array([[-5, -4, -1.6, 5, 4, -1.4], [4.8, -4, -1.4, 5, 4, 1.5], [-5, -4, -1.4, -4.8, 4, 1.5],
                      [-5, 3.8, -1.4, 5, 4, 1.5], [-5, -4, -1.4, 5, -3.8, 1.5], [1.5, 0.5, -1.4, 2.3, 1.5, 0.8]])
    cyl = np.array([[-2.0, -1.5, 0.4, -1.4, 1.0]])  # cx, cy, r, z0, z1

    def prims(pos, size, n):
        return primitives.Prims(jnp.asarray(pos, jnp.float32), jnp.asarray(np.broadcast_to(np.eye(3), (n, 3, 3)), jnp.float32),
                                jnp.asarray(size, jnp.float32), jnp.ones(n, jnp.int32), jnp.ones(n, bool))  # fmt: skip

    empty = prims(np.zeros((0, 3)), np.zeros((0, 3)), 0)
    box = prims((boxes[:, :3] + boxes[:, 3:]) / 2, (boxes[:, 3:] - boxes[:, :3]) / 2, len(boxes))
    cylinder = prims([[cyl[0, 0], cyl[0, 1], (cyl[0, 3] + cyl[0, 4]) / 2]], [[cyl[0, 2], (cyl[0, 4] - cyl[0, 3]) / 2, 0]], 1)
    return primitives.Scene(plane=empty, box=box, capsule=empty, cylinder=cylinder), boxes, cyl


def _inside(p, boxes, cyl):
    inside = np.zeros(p.shape[:-1], bool)
    for b in boxes:
        inside |= ((p >= b[:3]) & (p <= b[3:])).all(-1)
    for cx, cy, r, z0, z1 in cyl:
        inside |= ((p[..., 0] - cx) ** 2 + (p[..., 1] - cy) ** 2 <= r * r) & (p[..., 2] >= z0) & (p[..., 2] <= z1)
    return inside


@pytest.mark.parametrize("yaw,pitch", [(0.0, 0.0), (0.7, 0.15)])
def test_seen_through_voxels_have_a_clear_line_of_sight(yaw, pitch):
    """Ray-march from every voxel centre to the sensor through the true geometry (SemanticKITTI's visibility test):
    the voxels seen through are those with a clear line of sight, up to the beams' discretisation near edges."""
    scene, boxes, cyl = _room()
    origin, rot = np.array([0.1, 0.2, 0.0]), _rot(yaw, pitch)
    cloud = raycast.scan(FINE, scene, jnp.asarray(origin, jnp.float32), jnp.asarray(rot, jnp.float32))
    assert np.isfinite(np.asarray(cloud.dist)).mean() > 0.9
    free, hit = _observe(np.asarray(cloud.dist), origin, rot, FINE)

    centres = _centres()
    # The line from the sensor to half a voxel beyond the centre (the rule's margin), sampled every 2.5 cm or less.
    end = centres + (centres - origin) * (VS / 2 / np.linalg.norm(centres - origin, axis=-1, keepdims=True))
    s = np.linspace(0.0, 1.0, 400)[:, None, None, None, None]
    clear = ~_inside(origin + s[1:] * (end - origin), boxes, cyl).any(0)
    v = (centres - origin) @ rot
    el = np.degrees(np.arctan2(v[..., 2], np.hypot(v[..., 0], v[..., 1])))
    in_fov = (el < max(FINE.elevation_deg) - 1.0) & (el > min(FINE.elevation_deg) + 1.0)
    considered = in_fov & (np.linalg.norm(v, axis=-1) < FINE.max_range - 0.5)
    assert considered.sum() > 10000 and clear[considered].mean() > 0.2
    assert (free & ~clear).sum() <= 0.005 * free.sum()  # nothing behind a surface is seen through
    assert free[considered & clear].mean() > 0.95
    # Every hit voxel meets a surface: of samples over the voxel (grown by 1 cm), some lie inside a primitive and
    # some outside.
    lattice = np.stack(np.meshgrid(*[np.linspace(-0.11, 0.11, 5)] * 3, indexing="ij"), -1).reshape(-1, 3)
    inside = _inside(centres[hit][:, None] + lattice, boxes, cyl)
    assert hit.sum() > 300 and (inside.any(1) & ~inside.all(1)).mean() > 0.99


def test_free_space_stops_at_a_wall_and_no_return_sees_nothing():
    lidar = raycast.Lidar(n_azimuth=360, n_elevation=16, elevation_deg=(10.0, -10.0), offset=(0.0, 0.0, 0.0))
    dirs = lidar.directions()
    forward = dirs[:, 0] > 0.3
    dist = np.where(forward, 10.0 / np.maximum(dirs[:, 0], 1e-6), np.inf)  # a wall at x = 10 m, nothing elsewhere
    free, hit = visibility.observe(lidar, jnp.asarray(dist, jnp.float32), jnp.zeros(3), jnp.eye(3),
                                   jnp.asarray([-20.0, -1.0, -0.2]), (200, 10, 2), 0.2)  # fmt: skip
    free, hit = np.asarray(free), np.asarray(hit)
    x_centre = -20.0 + (np.arange(200) + 0.5) * 0.2
    assert free[(x_centre > 1.0) & (x_centre < 9.7)].all()
    assert not free[x_centre > 9.95].any()
    assert not free[x_centre < -0.5].any()  # no return behind: no free-space information
    assert hit.any() and (np.abs(x_centre[np.nonzero(hit)[0]] - 10.0) <= 0.1 + 1e-6).all()


def test_range_image_gives_back_a_lattice_scan_and_observe_points_matches_observe():
    rng = np.random.default_rng(3)
    origin, rot = np.array([0.13, -0.21, 0.07]), _rot(0.4, 0.1)
    dist = rng.uniform(0.5, 9.0, LIDAR.n_elevation * LIDAR.n_azimuth).astype(np.float32)
    dist[rng.random(dist.shape) < 0.1] = np.inf
    returned = np.isfinite(dist)
    points = origin + np.where(returned, dist, 0.0)[:, None] * (LIDAR.directions() @ rot.T)
    args = (jnp.asarray(origin, jnp.float32), jnp.asarray(rot, jnp.float32))
    image = np.asarray(visibility.range_image(LIDAR, jnp.asarray(points, jnp.float32), jnp.asarray(returned), *args))
    np.testing.assert_array_equal(np.isfinite(image), returned)
    np.testing.assert_allclose(image[returned], dist[returned], rtol=1e-5)
    free, hit = visibility.observe_points(LIDAR, jnp.asarray(points, jnp.float32), jnp.asarray(returned), *args,
                                          jnp.asarray(GRID_ORIGIN, jnp.float32), SHAPE, VS)  # fmt: skip
    ref_free, ref_hit = _observe(dist, origin, rot)
    assert ref_free.sum() > 5000
    assert (np.asarray(free) != ref_free).mean() < 1e-4  # ranges given back to float32 rounding
    assert (np.asarray(hit) != ref_hit).sum() <= 2  # the same points, up to rounding at voxel faces


def test_range_image_keeps_the_nearest_point_of_each_beam_cell():
    """Random points off the lattice, each given to the beam nearest in elevation and azimuth by searching every
    beam (float64), each beam keeping its smallest range."""
    rng = np.random.default_rng(4)
    origin, rot = np.array([0.3, 0.1, -0.2]), _rot(-0.8, 0.05)
    n = 20000
    points = origin + rng.uniform(-8.0, 8.0, (n, 3)) * [1.0, 1.0, 0.3]
    valid = rng.random(n) < 0.9
    image = np.asarray(visibility.range_image(LIDAR, jnp.asarray(points, jnp.float32), jnp.asarray(valid),
                                              jnp.asarray(origin, jnp.float32), jnp.asarray(rot, jnp.float32)))  # fmt: skip
    v = (points - origin) @ rot
    el = np.degrees(np.arctan2(v[:, 2], np.hypot(v[:, 0], v[:, 1])))
    az = np.arctan2(v[:, 1], v[:, 0])
    beam_el = np.linspace(*LIDAR.elevation_deg, LIDAR.n_elevation)
    step = abs(beam_el[1] - beam_el[0])
    row = np.argmin(np.abs(el[:, None] - beam_el), -1)
    col = np.argmin(np.abs(np.angle(np.exp(1j * (az[:, None] - LIDAR.azimuths())))), -1)
    keep = valid & (el <= beam_el.max() + step / 2) & (el >= beam_el.min() - step / 2)
    ref = np.full(LIDAR.n_elevation * LIDAR.n_azimuth, np.inf)
    np.minimum.at(ref, row[keep] * LIDAR.n_azimuth + col[keep], np.linalg.norm(v[keep], axis=1))
    assert np.isfinite(ref).mean() > 0.5 and (~keep & valid).any()
    both = np.isfinite(ref) & np.isfinite(image)
    assert (np.isfinite(ref) != np.isfinite(image)).sum() <= 3  # points at a cell boundary in float32
    assert (np.abs(image[both] - ref[both]) > 1e-4).mean() < 1e-3


CAMERA = raycast.DepthCamera(width=40, height=24, hfov_deg=87.0, vfov_deg=58.0, max_range=8.0, offset=(0.0, 0.0, 0.0),
                             cull_k=None)


def test_camera_observes_only_its_frustum_by_its_nearest_pixel():
    """A depth camera's range image as the z-buffer: a voxel is seen through only when its centre projects into the
    image and lies before the range of the pixel it projects into (brute force: the nearest pixel centre on the
    image plane x = 1, searched over every pixel of ``directions()``)."""
    rng = np.random.default_rng(1)
    origin, rot = np.array([0.07, 0.11, -0.05]), _rot(-0.3, 0.15)
    dist = rng.uniform(0.5, 7.5, CAMERA.height * CAMERA.width)
    dist[rng.random(dist.shape) < 0.1] = np.inf
    free, hit = _observe(dist, origin, rot, CAMERA)

    v = (_centres() - origin) @ rot  # camera frame, x forward
    tan_h, tan_v = np.tan(np.radians(CAMERA.hfov_deg) / 2), np.tan(np.radians(CAMERA.vfov_deg) / 2)
    ahead = v[..., 0] > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        in_fov = ahead & (np.abs(v[..., 1] / v[..., 0]) < tan_h) & (np.abs(v[..., 2] / v[..., 0]) < tan_v)
    dirs = CAMERA.directions()
    plane = v[in_fov][:, 1:] / v[in_fov][:, :1]
    nearest = np.argmin(np.sum((plane[:, None] - dirs[None, :, 1:] / dirs[None, :, :1]) ** 2, -1), -1)
    depth = np.where(np.isfinite(dist), dist, 0.0)[nearest]
    ref_free = np.zeros(SHAPE, bool)
    ref_free[in_fov] = np.linalg.norm(v[in_fov], axis=-1) + VS / 2 < depth

    assert ref_free.sum() > 2000 and (~in_fov).sum() > 10000
    assert not free[~in_fov].any()  # nothing outside the frustum is seen
    assert (free != ref_free).mean() < 1e-4  # float32 against float64 at pixel and range boundaries only
    finite = np.isfinite(dist)
    points = origin + dist[finite, None] * (CAMERA.directions()[finite] @ rot.T)
    idx = np.floor((points - GRID_ORIGIN) / VS).astype(int)
    idx = idx[((idx >= 0) & (idx < SHAPE)).all(1)]
    ref_hit = np.zeros(SHAPE, bool)
    ref_hit[tuple(idx.T)] = True
    np.testing.assert_array_equal(hit, ref_hit)


def test_camera_range_image_gives_back_its_scan():
    """range_image on a camera's own returns gives back its ranges (the pixel of each ray is the ray's pixel)."""
    rng = np.random.default_rng(2)
    origin, rot = np.array([0.0, 0.2, 0.1]), _rot(0.5, -0.1)
    dist = rng.uniform(0.5, 7.5, CAMERA.height * CAMERA.width).astype(np.float32)
    points = origin + dist[:, None] * (CAMERA.directions() @ rot.T)
    image = visibility.range_image(CAMERA, jnp.asarray(points, jnp.float32), jnp.ones(len(dist), bool),
                                   jnp.asarray(origin, jnp.float32), jnp.asarray(rot, jnp.float32))
    np.testing.assert_allclose(np.asarray(image), dist, rtol=1e-5)


@pytest.mark.parametrize("sensor", [raycast.DepthCamera(width=16, height=10, hfov_deg=87.0, vfov_deg=58.0, max_range=5.0),
                                    raycast.Lidar(n_azimuth=36, n_elevation=4, elevation_deg=(-15.0, 15.0),
                                                  max_range=5.0)], ids=["camera", "lidar"])
def test_in_view_is_the_field_of_view_and_range_by_angles(sensor):
    """``in_view`` against angles computed in numpy float64: a camera's offsets with |azimuth| and |elevation
    tangents| inside its half fields of view, ahead of it; a LiDAR's within half a beam step of its elevation span;
    both within max_range. Offsets near a boundary (1e-3 rad) are left out (rounding decides them)."""
    rng = np.random.default_rng(0)
    offsets = rng.uniform([-1.0, -6.0, -4.0], [6.0, 6.0, 4.0], (4000, 3))
    x, y, z = offsets.T
    r = np.linalg.norm(offsets, axis=1)
    if isinstance(sensor, raycast.DepthCamera):
        th, tv = np.tan(np.radians(sensor.hfov_deg) / 2), np.tan(np.radians(sensor.vfov_deg) / 2)
        safe = np.where(x > 0, x, 1.0)
        margin = np.minimum(np.abs(np.arctan(np.abs(y) / safe) - np.arctan(th)),
                            np.abs(np.arctan(np.abs(z) / safe) - np.arctan(tv)))
        want = (x > 0) & (np.abs(y) / safe < th) & (np.abs(z) / safe < tv)
    else:
        lo, hi = sensor.elevation_deg
        half_step = (hi - lo) / (sensor.n_elevation - 1) / 2
        el = np.degrees(np.arctan2(z, np.hypot(x, y)))
        margin = np.radians(np.minimum(np.abs(el - (lo - half_step)), np.abs(el - (hi + half_step))))
        want = (el > lo - half_step) & (el < hi + half_step)
    want &= r <= sensor.max_range
    clear = (margin > 1e-3) & (np.abs(r - sensor.max_range) > 1e-3)
    got = np.asarray(visibility.in_view(sensor, jnp.asarray(offsets, jnp.float32)))
    assert clear.sum() > 3000 and 0.05 < want[clear].mean() < 0.95
    np.testing.assert_array_equal(got[clear], want[clear])
