"""Ray caster against MuJoCo's C mj_ray; camera and LiDAR geometry; culling."""

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from omega_jax.geometry import primitives, raycast
from omega_jax.sim import worlds
from omega_jax.sim.robot import RobotConfig
from scenes import box_room

ROBOT = RobotConfig()
CYLINDER_DYNAMIC = dataclasses.replace(worlds.world_config("dynamic"), n_walls=10, n_movers=20, mover_geom="cylinder")


def c_world(cfg):
    m = mujoco.MjModel.from_xml_string(worlds.world_xml(cfg, ROBOT))
    return m, mujoco.MjData(m), worlds.world_tables(cfg, m)


def c_scene(m, d, tables):
    f = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    return worlds.scene_from_poses(tables, f(d.geom_xpos), f(d.geom_xmat), f(m.geom_size))


_cast = jax.jit(raycast.cast)
_clearance = jax.jit(primitives.clearance, static_argnums=2)


@pytest.mark.parametrize("cfg", [worlds.world_config("toy"), CYLINDER_DYNAMIC], ids=["toy", "cylinder-movers"])
def test_cast_matches_mj_ray(cfg):
    m, d, tables = c_world(cfg)
    assert len(tables.scene_geoms["cylinder"]) > 0 and len(tables.scene_geoms["box"]) > 0
    rng = np.random.default_rng(1)
    hx, hy = cfg.half_extent
    n_hits = {c: 0 for c in range(len(worlds.CLASS_NAMES))}
    for seed in range(3):
        layout = worlds.sample_layout(jax.random.key(seed), cfg, ROBOT)
        worlds.layout_into_mujoco(m, d, tables, cfg, layout, t=2.3 * seed)
        scene = c_scene(m, d, tables)
        while True:  # an origin outside every obstacle
            origin = rng.uniform([-hx, -hy, 0.05], [hx, hy, cfg.size[2] - 0.05])
            if float(_clearance(scene, jnp.asarray(origin, jnp.float32), 0.01)[0]) > 0:
                break
        dirs = rng.normal(size=(600, 3))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        ours = _cast(scene, jnp.asarray(origin, jnp.float32), jnp.asarray(dirs, jnp.float32))
        ref, ref_cls, gid = np.empty(len(dirs)), np.empty(len(dirs), int), np.zeros(1, np.int32)
        for i, v in enumerate(dirs):
            ref[i] = mujoco.mj_ray(m, d, origin, v, None, 1, tables.robot_body, gid)
            ref_cls[i] = tables.geom_class[gid[0]] if gid[0] >= 0 else 0
        ref = np.where(ref < 0, np.inf, ref)
        dist, cls = np.asarray(ours.dist), np.asarray(ours.cls)
        np.testing.assert_array_equal(np.isfinite(dist), np.isfinite(ref))
        hit = np.isfinite(ref)
        np.testing.assert_allclose(dist[hit], ref[hit], atol=1e-3, rtol=0)
        np.testing.assert_array_equal(cls, ref_cls)
        for c in range(len(worlds.CLASS_NAMES)):
            n_hits[c] += int(np.sum(cls == c))
    assert all(n > 0 for n in n_hits.values()), n_hits  # every kind of object was actually hit


def test_depth_camera_sees_a_wall_at_constant_depth():
    cam = raycast.DepthCamera(width=16, height=10, max_range=20.0, cull_k=None)
    scene = box_room(3.0, 4.0)
    pos, rot = jnp.array([0.0, 0.0, 1.5]), jnp.eye(3)
    cloud = raycast.scan(cam, scene, pos, rot)
    depth = np.asarray(raycast.depth_image(cam, cloud))
    assert depth.shape == (10, 16)
    # Pinhole depth to a fronto-parallel wall is the same for every pixel.
    np.testing.assert_allclose(depth, 3.0 - cam.offset[0], atol=1e-4)
    np.testing.assert_allclose(np.asarray(cloud.points)[:, 0], 3.0, atol=1e-4)
    assert np.all(np.asarray(cloud.cls) == 2)
    dirs = cam.directions()
    half_h = np.degrees(np.arctan2(np.abs(dirs[:, 1]), dirs[:, 0]).max())
    half_v = np.degrees(np.arctan2(np.abs(dirs[:, 2]), dirs[:, 0]).max())
    # Outermost pixel centres lie half a pixel inside the field of view.
    np.testing.assert_allclose(half_h, np.degrees(np.arctan(np.tan(np.radians(43.5)) * 15 / 16)), atol=1e-4)
    np.testing.assert_allclose(half_v, np.degrees(np.arctan(np.tan(np.radians(29.0)) * 9 / 10)), atol=1e-4)
    # Top-left pixel looks left (+y) and up (+z).
    assert dirs[0, 1] > 0 and dirs[0, 2] > 0


def test_lidar_ranges_in_a_square_room():
    lidar = raycast.Lidar(n_azimuth=72, n_elevation=1, elevation_deg=(0.0, 0.0), max_range=20.0, offset=(0.0, 0.0, 0.0))
    yaw = 0.3
    rot = jnp.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]], jnp.float32)
    cloud = raycast.scan(lidar, box_room(2.0, 3.0), jnp.array([0.0, 0.0, 1.0]), rot)
    az = np.linspace(-np.pi, np.pi, 72, endpoint=False) + yaw
    expected = 2.0 / np.maximum(np.abs(np.cos(az)), np.abs(np.sin(az)))
    np.testing.assert_allclose(np.asarray(cloud.dist), expected, atol=1e-4)
    # Points are in the robot frame: their norm is the range.
    np.testing.assert_allclose(np.linalg.norm(np.asarray(cloud.points), axis=1), expected, atol=1e-4)


@pytest.mark.parametrize("name", ["static", "dynamic"])
def test_culling_only_drops_unseen_primitives(name):
    cfg = worlds.world_config(name)
    m, d, tables = c_world(cfg)
    rng = np.random.default_rng(4)
    scan = jax.jit(raycast.scan, static_argnums=0)
    same = {"camera": [], "lidar": []}
    for seed in range(3):
        layout = worlds.sample_layout(jax.random.key(seed), cfg, ROBOT)
        worlds.layout_into_mujoco(m, d, tables, cfg, layout, t=float(seed))
        scene = c_scene(m, d, tables)
        pos = jnp.asarray([*rng.uniform(-8, 8, 2), 1.0], jnp.float32)
        a = rng.uniform(0, 2 * np.pi)
        rot = jnp.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]], jnp.float32)
        for kind, sensor in (("camera", raycast.DepthCamera(width=32, height=20)), ("lidar", raycast.Lidar(n_azimuth=90))):
            culled = np.asarray(scan(sensor, scene, pos, rot).dist)
            uncut = {"cull_k": None} | ({"sector_k": None} if kind == "lidar" else {})
            exact = np.asarray(scan(dataclasses.replace(sensor, **uncut), scene, pos, rot).dist)
            # Culling removes primitives, so it can only lengthen rays, never invent hits.
            assert np.all(culled >= exact - 1e-5)
            same[kind].append(np.mean(np.isclose(culled, exact, atol=1e-4) | (np.isinf(culled) & np.isinf(exact))))
    for kind, fractions in same.items():
        assert min(fractions) > 0.99, (kind, fractions)


def _tilted(yaw, roll, pitch):
    cy, sy, cr, sr, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch)
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    return jnp.asarray(rz @ ry @ rx, jnp.float32)


@pytest.mark.parametrize("cfg", [worlds.world_config("static"), worlds.world_config("dynamic"), CYLINDER_DYNAMIC],
                         ids=["static", "dynamic", "cylinder-movers"])
def test_lidar_sectors_change_no_range(cfg):
    """Casting each azimuth sector against the primitives that reach into it gives the ranges and classes of
    every beam against every kept primitive, from tilted poses too, with equal sectors (180 beams in 18) and
    unequal ones (90 in 12)."""
    m, d, tables = c_world(cfg)
    rng = np.random.default_rng(7)
    scan = jax.jit(raycast.scan, static_argnums=0)
    lidars = [raycast.Lidar(), raycast.Lidar(n_azimuth=90, n_elevation=6, sectors=12)]
    for seed in range(3):
        layout = worlds.sample_layout(jax.random.key(seed), cfg, ROBOT)
        worlds.layout_into_mujoco(m, d, tables, cfg, layout, t=float(seed))
        scene = c_scene(m, d, tables)
        for _ in range(2):
            pos = jnp.asarray([*rng.uniform(-8, 8, 2), rng.uniform(0.2, 2.5)], jnp.float32)
            rot = _tilted(rng.uniform(0, 2 * np.pi), *rng.uniform(-0.3, 0.3, 2))
            for lidar in lidars:
                sectored = scan(lidar, scene, pos, rot)
                whole = scan(dataclasses.replace(lidar, sectors=1), scene, pos, rot)
                np.testing.assert_array_equal(np.asarray(sectored.hit), np.asarray(whole.hit))
                np.testing.assert_array_equal(np.asarray(sectored.cls), np.asarray(whole.cls))
                hit = np.asarray(whole.hit)
                np.testing.assert_allclose(np.asarray(sectored.dist)[hit], np.asarray(whole.dist)[hit], atol=1e-4)


def test_lidar_sector_rays_cover_every_beam_once():
    lidar = raycast.Lidar(n_azimuth=90, n_elevation=3, sectors=12)
    rays, where, centres, half = lidar.sector_rays()
    n = 90 * 3
    assert rays.shape[0] == 12 and sorted(set(rays.ravel().tolist())) == list(range(n))
    np.testing.assert_array_equal(rays.ravel()[where], np.arange(n))
    az = lidar.azimuths()[rays % 90]  # every beam of a sector lies within its centre +- half-width
    assert np.all(np.abs(az - centres[:, None]) <= half[:, None] + 1e-9)
    with pytest.raises(ValueError, match="sectors"):
        raycast.Lidar(n_azimuth=90, sectors=91)
