"""Closed loop in the toy world: reaches the goal under jit, worlds of a batch do not interact, a collision is a
failure, runs are deterministic, perception's grid mapping. One compiled loop (2 worlds, no network) serves all."""

import dataclasses
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from omega_jax import closed_loop, local_map, occupancy_map, perception, sim

CFG = closed_loop.LoopConfig(time_limit=8.0)
REACH, CRASH = 0, 1


def _crash_layout(layout):
    """The same world with its first wall moved onto the start: the robot's hull overlaps it from t = 0."""
    return layout.replace(wall_xy=layout.wall_xy.at[0].set(layout.start[:2]))


@pytest.fixture(scope="module")
def loop():
    lp = closed_loop.ClosedLoop(CFG)
    one = sim.sample_layouts(lp.sim, jax.random.key(0), 1)
    reach = jax.tree.map(lambda a: a[0], one)
    layouts = jax.tree.map(lambda *xs: jnp.stack(xs), reach, _crash_layout(reach))
    ws, trace = lp.run(layouts)
    return lp, layouts, ws, trace, closed_loop.trial_metrics(ws)


def test_reaches_goal(loop):
    _, layouts, ws, trace, m = loop
    assert m["outcome"][REACH] == closed_loop.SUCCESS
    assert 2.0 < m["moving_time"][REACH] < CFG.time_limit
    goal = np.asarray(layouts.goal[REACH])
    assert np.linalg.norm(np.asarray(ws.sim.data.qpos[REACH, :3]) - goal) < CFG.goal_radius
    # The path is at least the straight line to the goal circle and the energy at least the avionics' draw over the moving time.
    assert m["path_length"][REACH] >= np.linalg.norm(goal - np.asarray(layouts.start[REACH])) - CFG.goal_radius
    assert m["energy"][REACH] > 10.0 * m["moving_time"][REACH]
    assert m["replans"][REACH] >= 1 and m["nan_plans"][REACH] == 0
    assert np.all(np.isfinite(trace.pos))


def test_collision_is_a_failure(loop):
    _, _, ws, _, m = loop
    assert m["outcome"][CRASH] == closed_loop.COLLISION
    assert not m["success"][CRASH] and np.isnan(m["moving_time"][CRASH])
    assert m["min_clearance"][CRASH] < 0


def test_worlds_do_not_interact_and_runs_repeat(loop):
    """The batch in the other order gives each world bit-identical results (the same compiled program; a world
    never reads its neighbours), and so does a repeat of the first run (determinism)."""
    lp, layouts, ws, _, m = loop
    swapped = jax.tree.map(lambda a: a[::-1], layouts)
    ws2, _ = lp.run(swapped)
    m2 = closed_loop.trial_metrics(ws2)
    ws3, _ = lp.run(layouts)
    m3 = closed_loop.trial_metrics(ws3)
    for key in m:
        np.testing.assert_array_equal(m2[key][::-1], m[key], err_msg=key)
        np.testing.assert_array_equal(m3[key], m[key], err_msg=key)


def test_config_errors():
    with pytest.raises(ValueError, match="planner_kind"):
        closed_loop.LoopConfig(planner_kind="rrt")
    with pytest.raises(ValueError, match="replan_every"):
        closed_loop.LoopConfig(replan_every=0)
    with pytest.raises(ValueError, match="horizon"):
        closed_loop.LoopConfig(horizon=5.0)
    with pytest.raises(ValueError, match="target_clearance"):
        closed_loop.LoopConfig(target_clearance=-0.1)


def test_local_target_keeps_its_clearance():
    """A wall across the way 3 m ahead: the straight-ahead ground target 2.5 m out is free but 0.2 m from the
    inflated wall, so the target moves to the next candidate with room around it (0.75 of the horizon)."""
    cfg = closed_loop.LoopConfig()
    occ = np.zeros(closed_loop.MAP.shape, bool)
    occ[62] = True  # x in [6.2, 6.3] m: inflated from about 5.9 m
    origin = jnp.array([0.0, 0.0, 0.05])
    om = closed_loop._inflated(cfg, jnp.asarray(occ), origin)
    pos, goal = jnp.array([3.2, 3.2, 0.1]), jnp.array([13.2, 3.2, 0.1])
    ahead = closed_loop.local_target(dataclasses.replace(cfg, target_clearance=0.0), om, pos, goal, jnp.asarray(0))
    np.testing.assert_allclose(np.asarray(ahead), [3.2 + cfg.horizon, 3.2, 0.1], atol=1e-5)
    target = closed_loop.local_target(cfg, om, pos, goal, jnp.asarray(0))
    np.testing.assert_allclose(np.asarray(target), [3.2 + 0.75 * cfg.horizon, 3.2, 0.1], atol=1e-5)
    ring = np.asarray(target) + cfg.target_clearance * np.array([[0, 0, 0], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]])
    assert not np.any(np.asarray(occupancy_map.is_occupied(om, jnp.asarray(ring, jnp.float32))))


def test_perception_grid_round_trip():
    """A point cloud voxelised into the network grid and that grid looked up at the local map's voxel centres
    marks the map voxels holding the points (robot turned 90 degrees: the frames are applied both ways)."""
    net_cfg = types.SimpleNamespace(**perception.GRID)  # the grid fields of a network config; no network is built
    pos, yaw, wheel = jnp.array([1.0, 2.0, 0.1]), jnp.asarray(np.pi / 2), 0.1
    pts = jnp.array([[1.05, 4.05, 0.55], [0.55, 3.05, 1.32], [1.0, 0.0, 0.5]])  # the last is behind the robot
    points, mask, occ = perception.network_inputs(net_cfg, pts, jnp.ones(3, bool), jnp.array([2, 3, 2]), pos, yaw, wheel)
    np.testing.assert_array_equal(np.asarray(mask), [True, True, False])
    assert int(occ.sum()) == 2 and np.all(np.asarray(points[2]) == 0)
    mcfg = closed_loop.MAP
    m = local_map.empty_map(mcfg, pos.at[2].set(0.0))
    marked = perception.to_local_map(net_cfg, mcfg, m, occ.astype(bool), pos, yaw, wheel)
    flat, inside = local_map.voxel_index(mcfg, m, pts[:2])
    assert bool(jnp.all(inside)) and bool(jnp.all(marked.ravel()[flat]))
    assert 2 * 8 <= int(marked.sum()) <= 2 * 27  # one 0.2 m voxel covers 8 map voxels (more when straddling)
    obstacle = perception.obstacle_classes(20)
    assert not obstacle[0] and not obstacle[9] and obstacle[13] and obstacle[14] and obstacle[5]
