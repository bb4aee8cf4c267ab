"""The collision anatomy's geometry against explicit rotations and a staged trace."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from omega_jax.devtools import collision_anatomy
from omega_jax.loop import state
from omega_jax.sim import robot, worlds


def _quat(yaw):
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def test_heading_and_bearing_against_explicit_rotations():
    rng = np.random.default_rng(0)
    for yaw in rng.uniform(-np.pi, np.pi, 20):
        assert collision_anatomy.heading(_quat(yaw)) == pytest.approx(yaw, abs=1e-9)
        # A point at angle a in the robot's frame, turned into the world by yaw, has bearing a.
        a = rng.uniform(-np.pi, np.pi)
        p = np.array([1.0, -2.0]) + 3.0 * np.array([np.cos(yaw + a), np.sin(yaw + a)])
        assert collision_anatomy.bearing_deg(np.array([1.0, -2.0]), yaw, p) == pytest.approx(np.degrees(a), abs=1e-6)
    assert collision_anatomy.bearing_deg(np.zeros(2), 0.0, np.array([-1.0, 0.0])) == -180.0  # behind: -180, not +180


def test_collision_rows_only_for_collisions_with_the_nearest_mover():
    cfg = worlds.world_config("dynamic")
    layouts = jax.vmap(lambda k: worlds.sample_layout(k, cfg, robot.RobotConfig()))(
        jnp.stack([jax.random.key(1), jax.random.key(2)]))
    dt, ticks, k = 0.1, 30, 24  # world 0 collides at tick k, world 1 succeeds at it
    lay0 = jax.tree.map(lambda a: a[0], layouts)
    xy = np.asarray(worlds.mover_state(cfg, lay0, jnp.asarray((k + 1) * dt))[0])[:, :2]
    xy_before = np.asarray(worlds.mover_state(cfg, lay0, jnp.asarray((k + 1 - 10) * dt))[0])[:, :2]
    pos = np.zeros((ticks, 2, 3))
    quat = np.tile(_quat(0.0), (ticks, 2, 1))
    robot_xy = xy[5] - np.array([0.45, 0.0])  # beside mover 5, heading +x: it lies straight ahead
    pos[:, 0, :2] = robot_xy
    pos[:, 0, 2] = 1.0  # in the air
    quat[k - 10, 0] = _quat(np.pi / 2)  # 1 s before, heading +y
    outcome = np.zeros((ticks, 2), np.int32)
    outcome[k:, 0] = state.COLLISION
    outcome[k:, 1] = state.SUCCESS
    rows = collision_anatomy.collision_geometry(cfg, layouts, pos, quat, outcome, dt, 1.0, 0.3)
    assert len(rows) == 1 and rows[0]["world"] == 0 and rows[0]["t"] == pytest.approx((k + 1) * dt)
    assert rows[0]["bearing_deg"] == pytest.approx(0.0, abs=0.1) and rows[0]["distance"] == pytest.approx(0.45, abs=0.01)
    want = collision_anatomy.bearing_deg(robot_xy, np.pi / 2, xy_before[5])
    assert rows[0]["bearing_before_deg"] == pytest.approx(float(want), abs=0.1)
    assert rows[0]["robot_speed"] == 0.0 and rows[0]["airborne"]
