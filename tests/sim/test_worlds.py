"""World models and layouts: obstacle counts, free start/goal, determinism, C-side layout application."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from omega_jax.geometry import primitives
from omega_jax.sim import worlds
from omega_jax.sim.robot import RobotConfig

ROBOT = RobotConfig()


@pytest.mark.parametrize("name", ["static", "dynamic", "toy"])
def test_world_models_hold_the_configured_obstacles(name):
    cfg = worlds.world_config(name)
    m = mujoco.MjModel.from_xml_string(worlds.world_xml(cfg, ROBOT))
    tables = worlds.world_tables(cfg, m)
    cls = tables.geom_class
    assert np.sum(cls == worlds.WALL) == cfg.n_walls
    assert np.sum(cls == worlds.RING) == cfg.n_rings * cfg.ring_segments
    assert np.sum(cls == worlds.MOVER) == cfg.n_movers == m.nmocap
    assert np.sum(cls == worlds.FLOOR) == 1
    assert np.all(m.geom_contype == 0)  # MJX builds no contact pair
    if name != "toy":
        assert cfg.size == (20.0, 20.0, 5.0)
    # Movers span floor to ceiling.
    for g in tables.mover_geoms:
        assert m.geom_size[g, 1] * 2 == pytest.approx(cfg.size[2])


@pytest.mark.parametrize("name", ["static", "dynamic"])
def test_start_and_goal_are_free_and_on_opposite_sides(name):
    cfg = worlds.world_config(name)
    m = mujoco.MjModel.from_xml_string(worlds.world_xml(cfg, ROBOT))
    d = mujoco.MjData(m)
    tables = worlds.world_tables(cfg, m)
    clearance = jax.jit(primitives.clearance, static_argnums=2)
    for seed in range(6):
        layout = worlds.sample_layout(jax.random.key(seed), cfg, ROBOT)
        worlds.layout_into_mujoco(m, d, tables, cfg, layout)
        f = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
        scene = worlds.scene_from_poses(tables, f(d.geom_xpos), f(d.geom_xmat), f(m.geom_size))
        for p in (layout.start, layout.goal):
            assert float(clearance(scene, p, ROBOT.hull_radius)[0]) > 0.5
        assert float(layout.start[0]) < -cfg.size[0] / 2 + 1.5 and float(layout.goal[0]) > cfg.size[0] / 2 - 1.5
        # Walls and rings inside the world.
        assert np.all(np.abs(np.asarray(layout.wall_xy)) <= cfg.size[0] / 2)
        assert np.all(np.abs(np.asarray(layout.ring_pos[:, :2])) <= cfg.size[0] / 2)


def test_layouts_are_deterministic_per_seed_and_differ_between_seeds():
    cfg = worlds.world_config("static")
    a, b = (worlds.sample_layout(jax.random.key(7), cfg, ROBOT) for _ in range(2))
    c = worlds.sample_layout(jax.random.key(8), cfg, ROBOT)
    for x, y, z in zip(jax.tree.leaves(a), jax.tree.leaves(b), jax.tree.leaves(c)):
        np.testing.assert_array_equal(x, y)
    assert np.abs(np.asarray(a.wall_xy) - np.asarray(c.wall_xy)).min() > 0
    with pytest.raises(ValueError, match="unknown world"):
        worlds.world_config("moon")


def test_layout_into_mujoco_places_walls_rings_and_movers():
    cfg = worlds.world_config("toy")
    m = mujoco.MjModel.from_xml_string(worlds.world_xml(cfg, ROBOT))
    d = mujoco.MjData(m)
    tables = worlds.world_tables(cfg, m)
    layout = worlds.sample_layout(jax.random.key(2), cfg, ROBOT)
    worlds.layout_into_mujoco(m, d, tables, cfg, layout, t=3.0)
    np.testing.assert_allclose(d.geom_xpos[tables.wall_geoms, :2], layout.wall_xy, atol=1e-6)
    yaw = np.arctan2(d.geom_xmat[tables.wall_geoms, 3], d.geom_xmat[tables.wall_geoms, 0])
    np.testing.assert_allclose(np.cos(yaw - np.asarray(layout.wall_yaw)), 1.0, atol=1e-6)
    np.testing.assert_allclose(d.xpos[tables.ring_bodies], layout.ring_pos, atol=1e-6)
    # Ring segments lie on a circle of the ring radius about the ring centre.
    ring0 = np.flatnonzero(m.geom_bodyid == tables.ring_bodies[0])
    r = np.linalg.norm(d.geom_xpos[ring0] - d.xpos[tables.ring_bodies[0]], axis=1)
    np.testing.assert_allclose(r, cfg.ring_radius * np.cos(np.pi / cfg.ring_segments), atol=1e-6)
    np.testing.assert_allclose(d.geom_xpos[tables.mover_geoms], worlds.mover_state(cfg, layout, jnp.asarray(3.0))[0], atol=1e-5)
