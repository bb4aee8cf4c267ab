"""Range noise and dropouts: surface angles against the analytic normals of planes, the noise's statistics, grazing
and random dropouts."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from omega_jax.geometry import primitives, raycast, sensor_noise

CAMERA = raycast.DepthCamera(width=40, height=24, max_range=8.0, offset=(0.0, 0.0, 0.0), cull_k=None)
LIDAR = raycast.Lidar(n_azimuth=90, n_elevation=8, max_range=10.0, offset=(0.0, 0.0, 0.0), cull_k=None, sectors=1)
f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731


def _rz(theta):
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _scene(boxes=(), floor=False):
    """Boxes given as (centre (3,), half size (3,), yaw rad); an optional floor plane at z = 0."""
    def prims(pos, rot, size, cls):
        n = len(pos)
        return primitives.Prims(f32(np.reshape(pos, (n, 3))), f32(np.reshape(rot, (n, 3, 3))),
                                f32(np.reshape(size, (n, 3))), jnp.full(n, cls, jnp.int32), jnp.ones(n, bool))

    empty = prims([], [], [], 0)
    box = prims([b[0] for b in boxes], [_rz(b[2]) for b in boxes], [b[1] for b in boxes], 2)
    plane = prims([[0, 0, 0]], [np.eye(3)], [[0, 0, 0.1]], 1) if floor else empty
    return primitives.Scene(plane=plane, box=box, capsule=empty, cylinder=empty)


def _scan(sensor, scene, pos=(0.0, 0.0, 1.0), rot=np.eye(3)):
    return raycast.scan(sensor, scene, f32(pos), f32(rot))


@pytest.mark.parametrize("yaw_deg", [0.0, 30.0, 60.0])
def test_incidence_of_a_slanted_wall_is_the_analytic_angle(yaw_deg):
    yaw = np.radians(yaw_deg)
    normal = _rz(yaw) @ np.array([1.0, 0, 0])
    scene = _scene([((4.0, 0.0, 1.0), (0.05, 20.0, 20.0), yaw)])
    cloud = _scan(CAMERA, scene)
    cos = np.asarray(sensor_noise.incidence_cosines(CAMERA, cloud))
    hit = np.asarray(cloud.hit)
    assert hit.mean() > 0.5  # at 60 degrees the wall's far side is out of range
    want = np.abs(CAMERA.directions() @ normal)
    np.testing.assert_allclose(cos[hit], want[hit], atol=2e-3)
    assert (cos[~hit] == 0).all()


def test_a_depth_edge_is_not_a_grazing_surface():
    # A box 2 m ahead in front of a wall 5 m ahead, both facing the camera: every return keeps its face's angle.
    scene = _scene([((5.0, 0.0, 1.0), (0.05, 20.0, 20.0), 0.0), ((2.0, 0.3, 1.0), (0.05, 0.4, 0.4), 0.0)])
    cloud = _scan(CAMERA, scene)
    dist = np.asarray(cloud.dist)
    assert (dist < 2.5).sum() > 20 and (dist > 4.0).sum() > 20  # both faces in view
    cos = np.asarray(sensor_noise.incidence_cosines(CAMERA, cloud))
    np.testing.assert_allclose(cos, np.abs(CAMERA.directions()[:, 0]), atol=2e-3)


def test_lidar_columns_wrap_around():
    # Inside a square room every beam meets a wall; the azimuth seam (first and last columns) is judged like the rest.
    walls = [((6, 0, 1), (0.05, 8, 8), 0.0), ((-6, 0, 1), (0.05, 8, 8), 0.0),
             ((0, 6, 1), (8, 0.05, 8), 0.0), ((0, -6, 1), (8, 0.05, 8), 0.0)]
    cloud = _scan(LIDAR, _scene(walls))
    assert np.asarray(cloud.hit).all()
    cos = np.asarray(sensor_noise.incidence_cosines(LIDAR, cloud))
    d = LIDAR.directions()
    want = np.where(np.abs(d[:, 0]) >= np.abs(d[:, 1]), np.abs(d[:, 0]), np.abs(d[:, 1]))  # the wall a beam meets
    corner = np.abs(np.abs(d[:, 0]) - np.abs(d[:, 1])) < 0.1  # beams whose neighbour lies on the other wall
    np.testing.assert_allclose(cos[~corner], want[~corner], atol=2e-3)


def test_range_noise_has_the_stated_standard_deviation():
    cfg = sensor_noise.NoiseConfig(sigma_constant=0.01, sigma_quadratic=0.01)
    scene = _scene([((3.0, 0.0, 1.0), (0.05, 20.0, 20.0), 0.3)])
    clean = _scan(CAMERA, scene)
    noisy_of = jax.jit(lambda k: sensor_noise.add_noise(cfg, CAMERA, k, clean))
    z = []
    for seed in range(6):
        noisy, valid = noisy_of(jax.random.key(seed))
        hit = np.asarray(clean.hit)
        assert np.asarray(valid).all() and hit.mean() > 0.9
        np.testing.assert_array_equal(np.asarray(noisy.hit), hit)
        d, true = np.asarray(noisy.dist)[hit], np.asarray(clean.dist)[hit]
        z.append((d - true) / (0.01 + 0.01 * true**2))
        # Points move along their rays, to the noisy range; classes stay.
        np.testing.assert_allclose(np.linalg.norm(np.asarray(noisy.points)[hit], axis=1), d, rtol=1e-5)
        np.testing.assert_array_equal(np.asarray(noisy.cls), np.asarray(clean.cls))
    z = np.concatenate(z)
    assert abs(z.mean()) < 0.05 and abs(z.std() - 1.0) < 0.05, (z.mean(), z.std())
    same, _ = noisy_of(jax.random.key(0))
    again, _ = noisy_of(jax.random.key(0))
    np.testing.assert_array_equal(np.asarray(same.dist), np.asarray(again.dist))  # deterministic for a key


def test_grazing_returns_drop_and_rays_without_return_stay_valid():
    cfg = sensor_noise.NoiseConfig(grazing_deg=75.0)
    cam = dataclasses.replace(CAMERA, vfov_deg=70.0)
    pitch = np.radians(20.0)  # looking 20 degrees down at the floor from 1 m up
    rot = np.array([[np.cos(pitch), 0, np.sin(pitch)], [0, 1, 0], [-np.sin(pitch), 0, np.cos(pitch)]])
    clean = _scan(cam, _scene(floor=True), rot=rot)
    noisy, valid = sensor_noise.add_noise(cfg, cam, jax.random.key(0), clean)
    hit, valid = np.asarray(clean.hit), np.asarray(valid)
    dz = np.abs((cam.directions() @ rot.T)[:, 2])  # |cos| of the angle to the floor's normal
    assert hit.sum() > 100 and (~hit).sum() > 100  # rays above the horizon hit nothing
    threshold = np.cos(np.radians(75.0))
    clear = np.abs(dz - threshold) > 0.01
    np.testing.assert_array_equal(valid[clear & hit], dz[clear & hit] >= threshold)
    assert valid[~hit].all()
    assert not np.asarray(noisy.hit)[~valid].any()
    assert np.isinf(np.asarray(noisy.dist)[~valid]).all()
    assert (~valid[hit]).sum() > 20  # the far floor is lost


def test_random_dropout_rate():
    cfg = sensor_noise.NoiseConfig(dropout=0.2)
    clean = _scan(CAMERA, _scene([((4.0, 0.0, 1.0), (0.05, 20.0, 20.0), 0.0)]))
    lost = np.concatenate([~np.asarray(sensor_noise.add_noise(cfg, CAMERA, jax.random.key(s), clean)[1])
                           for s in range(5)])
    n = lost.size
    assert abs(lost.mean() - 0.2) < 4 * np.sqrt(0.2 * 0.8 / n)


def test_returns_pushed_out_of_range_are_lost():
    cfg = sensor_noise.NoiseConfig(sigma_constant=0.5)
    clean = _scan(CAMERA, _scene([((7.9, 0.0, 1.0), (0.05, 20.0, 20.0), 0.0)]))
    noisy, valid = sensor_noise.add_noise(cfg, CAMERA, jax.random.key(3), clean)
    d = np.asarray(noisy.dist)
    assert (~np.asarray(valid)).sum() > 10
    assert (d[np.asarray(noisy.hit)] <= CAMERA.max_range).all()


@pytest.mark.parametrize("field,value", [("sigma_constant", -0.1), ("sigma_quadratic", -1.0), ("grazing_deg", 0.0),
                                         ("grazing_deg", 91.0), ("dropout", 1.0), ("dropout", -0.1)])
def test_bad_config_names_the_field(field, value):
    with pytest.raises(ValueError, match=f"NoiseConfig.{field}"):
        sensor_noise.NoiseConfig(**{field: value})
