"""Our signed-distance collision check against MuJoCo's own contact detection (C mj_collision / mj_geomDistance)."""

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from omega_jax.geometry import primitives
from omega_jax.sim import worlds
from omega_jax.sim.robot import RobotConfig

ROBOT = RobotConfig()
CYLINDER_WORLD = dataclasses.replace(worlds.world_config("toy"), n_walls=4, n_rings=2, n_movers=4, mover_geom="cylinder")
CAPSULE_WORLD = dataclasses.replace(CYLINDER_WORLD, mover_geom="capsule")

_clearance = jax.jit(primitives.clearance, static_argnums=2)
_distances = jax.jit(primitives.signed_distances, static_argnums=0)


def _contact_world(cfg):
    """The C model with the hull sphere made collidable with obstacles (contype 2 against conaffinity 2)."""
    m = mujoco.MjModel.from_xml_string(worlds.world_xml(cfg, ROBOT))
    m.opt.disableflags &= ~int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
    hull = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "agr_hull")
    m.geom_contype[hull] = 2
    m.body_contype[m.geom_bodyid[hull]] = 2  # the C broadphase prunes bodies by the OR of their geoms' bits
    return m, mujoco.MjData(m), worlds.world_tables(cfg, m), hull


def _near_surface_points(rng, scene, n):
    """Random points within ~0.4 m of random obstacle centres' surfaces: both colliding and free poses."""
    kinds = [(k, p) for k, p in scene.groups(primitives.SOLIDS)]
    pts = []
    for _ in range(n):
        kind, prims = kinds[rng.integers(len(kinds))]
        i = rng.integers(prims.count)
        c = np.asarray(prims.pos[i])
        reach = float(primitives.bounding_radius(kind, prims.size[i : i + 1])[0])
        pts.append(c + rng.normal(size=3) * reach * 0.6)
    return np.array(pts)


@pytest.mark.parametrize("cfg", [CYLINDER_WORLD, CAPSULE_WORLD], ids=["cylinder", "capsule"])
def test_collision_flags_and_distances_match_mujoco(cfg):
    m, d, tables, hull = _contact_world(cfg)
    rng = np.random.default_rng(0)
    agree, collided = 0, 0
    for seed in range(2):
        layout = worlds.sample_layout(jax.random.key(seed), cfg, ROBOT)
        worlds.layout_into_mujoco(m, d, tables, cfg, layout, t=1.3 * seed)
        f = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
        scene = worlds.scene_from_poses(tables, f(d.geom_xpos), f(d.geom_xmat), f(m.geom_size))
        for p in _near_surface_points(rng, scene, 120):
            d.qpos[:3] = p
            mujoco.mj_forward(m, d)  # runs mj_collision
            hull_contacts = [c for c in d.contact[: d.ncon] if hull in (c.geom1, c.geom2) and c.dist < 0]
            ours, _ = _clearance(scene, jnp.asarray(p, jnp.float32), ROBOT.hull_radius)
            assert (float(ours) < 0) == bool(hull_contacts), (p, float(ours))
            agree += 1
            collided += bool(hull_contacts)
            # Distance of the sphere to every obstacle geom: MuJoCo's narrow phase vs our exact SDF.
            for kind, prims in scene.groups(primitives.SOLIDS):
                ids = tables.scene_geoms[kind]
                sd = np.asarray(_distances(kind, prims, jnp.asarray(p, jnp.float32))) - ROBOT.hull_radius
                near = np.flatnonzero(sd < 0.3)
                for j in near:
                    ref = mujoco.mj_geomDistance(m, d, hull, int(ids[j]), 0.5, None)
                    assert abs(ref - sd[j]) < 2e-3, (kind, p, ref, sd[j])
    assert 0.2 * agree < collided < 0.8 * agree  # the poses exercised both outcomes


def test_signed_distance_is_negative_inside_and_exact_outside():
    f = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    box = primitives.Prims(f([[1.0, 0, 0]]), f(np.eye(3)[None]), f([[0.5, 0.5, 0.5]]), jnp.array([2]), jnp.array([True]))
    sd = lambda p: float(primitives.signed_distances("box", box, f(p))[0])  # noqa: E731
    assert sd([1.0, 0, 0]) == pytest.approx(-0.5)
    assert sd([3.0, 0, 0]) == pytest.approx(1.5)
    assert sd([2.5, 1.5, 0]) == pytest.approx(np.sqrt(2) * 1.0, abs=1e-6)  # to the edge
    invalid = box.replace(valid=jnp.array([False]))
    assert np.isinf(float(primitives.signed_distances("box", invalid, f([1.0, 0, 0]))[0]))


@pytest.mark.parametrize("kind", primitives.SOLIDS)
def test_signed_distance_gradients_are_unit_normals_everywhere(kind):
    f = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    yaw = 0.6
    rot = f([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])[None]
    size = {"box": [[0.3, 0.2, 0.5]], "capsule": [[0.2, 0.5, 0]], "cylinder": [[0.2, 0.5, 0]]}[kind]
    prims = primitives.Prims(f([[0.5, -0.2, 1.0]]), rot, f(size), jnp.array([2]), jnp.array([True]))
    sd = lambda p: primitives.signed_distances(kind, prims, p)[0]  # noqa: E731
    grad = jax.jit(jax.vmap(jax.grad(sd)))
    # Outside, inside, on the surface and on the axis/centre: the normal exists (used for voxel labels).
    pts = np.random.default_rng(0).normal(size=(64, 3)) * 0.4 + [0.5, -0.2, 1.0]
    pts = np.concatenate([pts, [[0.5, -0.2, 1.0]], [[0.5, -0.2, 1.5 + (kind == "capsule") * 0.2]]])
    g = np.asarray(grad(f(pts)))
    assert np.all(np.isfinite(g))
    generic = np.linalg.norm(g, axis=1) > 0.5  # away from the medial axis the gradient is a unit normal
    np.testing.assert_allclose(np.linalg.norm(g[generic], axis=1), 1.0, atol=1e-4)
    eps = 1e-3
    fd = np.stack([(np.asarray(jax.vmap(sd)(f(pts + eps * e))) - np.asarray(jax.vmap(sd)(f(pts - eps * e)))) / (2 * eps)
                   for e in np.eye(3)], 1)
    close = np.linalg.norm(fd - g, axis=1) < 1e-2
    assert close.mean() > 0.9  # finite differences disagree only across medial-axis creases


def test_voxel_class_is_the_cube_face_overlap():
    """``voxel_class`` against a brute-force test: a cube beside a box's face (turned about z by a random angle)
    meets the box iff one of its 9 x 9 x 9 sample points lies in it; cubes within 5 mm of touching are skipped
    (sampling cannot settle them). Away from every box it is 0, inside one its class."""
    rng = np.random.default_rng(0)
    f = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    size = np.array([1.0, 0.1, 0.75])
    empty = primitives.Prims(f(np.zeros((0, 3))), f(np.zeros((0, 3, 3))), f(np.zeros((0, 3))), jnp.zeros(0, jnp.int32),
                             jnp.zeros(0, bool))
    scene = primitives.Scene(plane=empty, box=primitives.Prims(f([[0, 0, 0.75]]), f(np.eye(3)[None]), f([size]),
                                                                jnp.array([7]), jnp.array([True])),
                             capsule=empty, cylinder=empty)
    h = 0.1
    u = np.linspace(-1, 1, 9)
    offsets = h * np.stack(np.meshgrid(u, u, u, indexing="ij"), -1).reshape(-1, 3)
    fn = jax.jit(lambda p, axes: primitives.voxel_class(scene, p, h, axes))
    checked = 0
    for _ in range(200):
        yaw = rng.uniform(-np.pi, np.pi)
        axes = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1.0]])
        centre = np.array([rng.uniform(-0.8, 0.8), rng.choice([-1, 1]) * rng.uniform(0.0, 0.35), rng.uniform(0.2, 1.3)])
        samples = centre + offsets @ axes.T
        inside = np.all(np.abs(samples - [0, 0, 0.75]) <= size, axis=1)
        reach = h * (abs(axes[1, 0]) + abs(axes[1, 1]))  # the cube's half extent along the face normal (y)
        if abs(abs(centre[1]) - size[1] - reach) < 5e-3:
            continue
        checked += 1
        assert (int(fn(f(centre), f(axes))) == 7) == bool(inside.any()), (centre, yaw)
    assert checked > 150
    assert int(fn(f([0.0, 2.0, 0.5]), f(np.eye(3)))) == 0 and int(fn(f([0.0, 0.0, 0.5]), f(np.eye(3)))) == 7
