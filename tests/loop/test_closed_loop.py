"""Closed loop in the toy world: reaches the goal under jit, worlds of a batch do not interact and follow their
runs alone, a collision is a failure, runs are deterministic, perception's grid mapping. One compiled loop (2
worlds, no network) serves most."""

import dataclasses
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agreement import LOOP_HORIZON_TICKS
from omega_jax.loop import closed_loop, perception
from omega_jax.mapping import local_map
from omega_jax.planning import inflated_map
from omega_jax.sim import robot, simulator, worlds

CFG = closed_loop.LoopConfig(time_limit=8.0)
REACH, CRASH = 0, 1


def _crash_layout(layout):
    """The same world with its first wall moved onto the start: the robot's hull overlaps it from t = 0."""
    return layout.replace(wall_xy=layout.wall_xy.at[0].set(layout.start[:2]))


@pytest.fixture(scope="module")
def loop():
    lp = closed_loop.ClosedLoop(CFG)
    one = simulator.sample_layouts(lp.sim, jax.random.key(0), 1)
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


@pytest.mark.cross_program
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


@pytest.mark.cross_program
def test_a_world_run_alone_follows_its_batched_run(loop):
    """The reaching world alone (a batch of one, its own compiled program) against its run in the batch of two:
    the same outcomes and modes, and positions up to rounding, over the first replan period, the horizon over which
    two programs agree (tests/agreement.py)."""
    lp, layouts, _, trace, _ = loop
    alone = jax.tree.map(lambda a: a[REACH : REACH + 1], layouts)
    _, first = lp.chunk(lp.init(alone), 0)
    n = LOOP_HORIZON_TICKS
    np.testing.assert_array_equal(np.asarray(first.outcome[:n, 0]), trace.outcome[:n, REACH])
    np.testing.assert_array_equal(np.asarray(first.airborne[:n, 0]), trace.airborne[:n, REACH])
    np.testing.assert_allclose(np.asarray(first.pos[:n, 0]), trace.pos[:n, REACH], rtol=0, atol=2e-3)
    assert np.linalg.norm(trace.pos[n - 1, REACH] - trace.pos[0, REACH]) > 0.1  # it moved over that horizon


@pytest.mark.cross_program
def test_pooled_planning_equals_the_vmap(loop):
    """Planner calls through lane pools as wide as the worlds (``plan_pool``) against the ``plan_batch`` 0 vmap:
    two programs, so the same outcomes and modes and positions up to rounding over the first replan period
    (tests/agreement.py; later replans may part over a last-bit difference). The crashed world, first here, replans
    at the first tick only (it collides in it); from then on the pools move the other world's plans into their
    first lane and back, and within the pooled program the worlds in the other order give the same runs."""
    _, layouts, _, _, _ = loop
    layouts = jax.tree.map(lambda a: a[::-1], layouts)
    crash, reach = 0, 1
    runs = []
    for cfg in (dataclasses.replace(CFG, plan_batch=0), dataclasses.replace(CFG, plan_pool=2)):
        lp = closed_loop.ClosedLoop(cfg)
        ws = lp.init(layouts)
        traces = []
        for k0 in (0, cfg.chunk_ticks):
            ws, trace = lp.chunk(ws, k0)
            traces.append(trace)
        runs.append((lp, ws, traces))
    (_, _, tr_v), (lp, ws_p, tr_p) = runs
    assert int(ws_p.replans[reach]) >= 2 and int(ws_p.replans[crash]) == 1
    n = LOOP_HORIZON_TICKS
    np.testing.assert_array_equal(np.asarray(tr_v[0].outcome[:n]), np.asarray(tr_p[0].outcome[:n]))
    np.testing.assert_array_equal(np.asarray(tr_v[0].airborne[:n]), np.asarray(tr_p[0].airborne[:n]))
    np.testing.assert_allclose(np.asarray(tr_v[0].pos[:n]), np.asarray(tr_p[0].pos[:n]), rtol=0, atol=2e-3)
    ws_s, _ = lp.chunk(lp.init(jax.tree.map(lambda a: a[::-1], layouts)), 0)
    ws_1, _ = lp.chunk(lp.init(layouts), 0)
    for key in ("replans", "outcome", "plan_failures", "statuses", "nan_plans"):
        np.testing.assert_array_equal(np.asarray(getattr(ws_s, key))[::-1], np.asarray(getattr(ws_1, key)), err_msg=key)
    np.testing.assert_array_equal(np.asarray(ws_s.sim.data.qpos)[::-1], np.asarray(ws_1.sim.data.qpos))


def test_config_errors():
    with pytest.raises(ValueError, match="planner_kind"):
        closed_loop.LoopConfig(planner_kind="rrt")
    with pytest.raises(ValueError, match="replan_every"):
        closed_loop.LoopConfig(replan_every=0)
    with pytest.raises(ValueError, match="plan_pool"):
        closed_loop.LoopConfig(plan_pool=-1)
    with pytest.raises(ValueError, match="horizon"):
        closed_loop.LoopConfig(horizon=5.0)
    with pytest.raises(ValueError, match="target_clearance"):
        closed_loop.LoopConfig(target_clearance=-0.1)
    with pytest.raises(ValueError, match="escape_radius"):
        closed_loop.LoopConfig(escape_radius=-0.1)
    with pytest.raises(ValueError, match="target_mover_time"):
        closed_loop.LoopConfig(target_mover_time=-1.0)
    for name in ("target_speed", "track_memory", "mover_clearance", "unseen_drop"):
        with pytest.raises(ValueError, match=name):
            closed_loop.LoopConfig(**{name: -0.1})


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
    assert not np.any(np.asarray(inflated_map.is_occupied(om, jnp.asarray(ring, jnp.float32))))


def test_local_target_lands_only_where_known():
    """A robot flying 2.5 m up with nothing below it known (observed or completed) aims at the level-flight
    candidate straight ahead (2.4 m above the floor, within unseen_drop 0.6 m of its height), not at the ground;
    once the ground voxel ahead is known it aims there again. On the ground, with the option off, or at the goal within the
    horizon, unknown targets are taken as before."""
    cfg = closed_loop.LoopConfig(unseen_drop=0.6)
    om = closed_loop._inflated(cfg, jnp.zeros(closed_loop.MAP.shape, bool), jnp.array([0.0, 0.0, 0.05]))
    floor = float(inflated_map.floor_height(om))
    unseen = jnp.zeros(closed_loop.MAP.shape, bool)
    goal = jnp.array([13.2, 3.2, 0.1])
    ground_ahead = np.array([3.2 + cfg.horizon, 3.2, floor])
    target = lambda pos, obs, c=cfg, g=goal: np.asarray(  # noqa: E731
        closed_loop.local_target(c, om, jnp.asarray(pos), g, jnp.asarray(0), None, obs))
    flying = np.array([3.2, 3.2, floor + 2.5])
    np.testing.assert_allclose(target(flying, unseen), [3.2 + cfg.horizon, 3.2, floor + 2.4], atol=1e-5)
    idx = np.floor((ground_ahead - np.asarray(om.origin)) / cfg.map.resolution).astype(int)
    seen = unseen.at[tuple(idx)].set(True)
    np.testing.assert_allclose(target(flying, seen), ground_ahead, atol=1e-5)
    np.testing.assert_allclose(target(np.array([3.2, 3.2, floor]), unseen), ground_ahead, atol=1e-5)
    np.testing.assert_allclose(target(flying, None), ground_ahead, atol=1e-5)
    off = dataclasses.replace(cfg, unseen_drop=float("inf"))
    np.testing.assert_allclose(target(flying, unseen, off), ground_ahead, atol=1e-5)
    near_goal = jnp.array([5.0, 3.2, floor])
    np.testing.assert_allclose(target(flying, unseen, cfg, near_goal), near_goal, atol=1e-5)


def test_local_target_keeps_clear_of_predicted_movers():
    """A mover that crosses the straight-ahead target within target_mover_time moves the target to a candidate
    it leaves clear (numpy check of the gaps over the window); without the movers, or with target_mover_time 0,
    the target stays straight ahead."""
    cfg = closed_loop.LoopConfig()
    om = closed_loop._inflated(cfg, jnp.zeros(closed_loop.MAP.shape, bool), jnp.array([0.0, 0.0, 0.05]))
    pos, goal = jnp.array([3.2, 3.2, 0.1]), jnp.array([13.2, 3.2, 0.1])
    ahead = np.array([3.2 + cfg.horizon, 3.2, 0.1])
    # 1 m beside the straight-ahead target, heading across it at 0.5 m/s; collision radius 0.65 m.
    movers = np.array([[ahead[0], ahead[1] + 1.0, 0.0, -0.5, 0.65]], np.float32)
    target = np.asarray(closed_loop.local_target(cfg, om, pos, goal, jnp.asarray(0), jnp.asarray(movers)))
    assert np.linalg.norm(target - ahead) > 0.1
    t = np.linspace(0.0, cfg.target_mover_time, 50)
    at = movers[0, :2] + t[:, None] * movers[0, 2:4]
    assert (np.linalg.norm(target[:2] - at, axis=1) - movers[0, 4]).min() >= cfg.target_clearance - 0.02
    assert (np.linalg.norm(ahead[:2] - at, axis=1) - movers[0, 4]).min() < 0
    for c, mv in ((cfg, None), (dataclasses.replace(cfg, target_mover_time=0.0), jnp.asarray(movers))):
        np.testing.assert_allclose(np.asarray(closed_loop.local_target(c, om, pos, goal, jnp.asarray(0), mv)), ahead, atol=1e-5)


def test_escape_start_leaves_the_inflation_by_the_nearest_way():
    """A robot 0.1 m inside the inflated margin of a wall plans from a free point on its own side of the wall,
    at most one radial step farther than the nearest free point (brute force over a 1 cm disc); a robot
    outside the margin, or with escape_radius 0, or with no free point in reach, keeps its position."""
    cfg = closed_loop.LoopConfig()
    occ = np.zeros(closed_loop.MAP.shape, bool)
    occ[62] = True
    origin = jnp.array([0.0, 0.0, 0.05])
    om = closed_loop._inflated(cfg, jnp.asarray(occ), origin)
    goal = jnp.array([13.0, 3.2, 0.1])
    xs = np.arange(4.0, 6.2, 0.01)
    free_x = xs[~np.asarray(inflated_map.is_occupied(om, jnp.asarray(np.stack([xs, 3.2 + 0 * xs, 0.1 + 0 * xs], -1))))]
    edge = free_x.max()  # the wall's margin begins just past this x
    pos = jnp.array([edge + 0.1, 3.2, 0.1])
    assert bool(inflated_map.is_occupied(om, pos))
    start = np.asarray(closed_loop.escape_start(cfg, om, pos, goal))
    assert not bool(inflated_map.is_occupied(om, jnp.asarray(start)))
    assert start[0] < float(pos[0]) and start[2] == pytest.approx(0.1)  # away from the wall, at its height
    axis = np.arange(-cfg.escape_radius, cfg.escape_radius + 1e-9, 0.01)
    g = np.stack(np.meshgrid(axis, axis, indexing="ij"), -1).reshape(-1, 2)
    g = g[np.linalg.norm(g, axis=1) <= cfg.escape_radius]
    pts = np.concatenate([np.asarray(pos)[:2] + g, np.full((len(g), 1), 0.1)], 1)
    nearest = np.linalg.norm(g[~np.asarray(inflated_map.is_occupied(om, jnp.asarray(pts, jnp.float32)))], axis=1).min()
    assert np.linalg.norm(start - np.asarray(pos)) <= nearest + cfg.escape_radius / 4 + 1e-6
    outside = jnp.array([edge - 0.5, 3.2, 0.1])
    np.testing.assert_array_equal(np.asarray(closed_loop.escape_start(cfg, om, outside, goal)), np.asarray(outside))
    off = dataclasses.replace(cfg, escape_radius=0.0)
    np.testing.assert_array_equal(np.asarray(closed_loop.escape_start(off, om, pos, goal)), np.asarray(pos))
    walled = closed_loop._inflated(cfg, jnp.ones(closed_loop.MAP.shape, bool), origin)
    np.testing.assert_array_equal(np.asarray(closed_loop.escape_start(cfg, walled, pos, goal)), np.asarray(pos))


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
    marked, covered = perception.to_local_map(net_cfg, mcfg, m, occ.astype(bool), pos, yaw, wheel)
    flat, inside = local_map.voxel_index(mcfg, m, pts[:2])
    assert bool(jnp.all(inside)) and bool(jnp.all(marked.ravel()[flat]))
    assert 2 * 8 <= int(marked.sum()) <= 2 * 27  # one 0.2 m voxel covers 8 map voxels (more when straddling)
    # The footprint: map voxels whose centres, in the virtual LiDAR frame (numpy: turned back by -yaw about the
    # sensor), fall in the network's box; here the half of the map ahead of the robot (+y), floor to top.
    c = np.asarray(local_map.voxel_centres(mcfg, m)).reshape(-1, 3)
    sensor = np.array([*(np.asarray(pos[:2]) + np.array([[0.0, -1.0], [1.0, 0.0]]) @ robot.LIDAR_OFFSET[:2]),
                       wheel + robot.LIDAR_OFFSET[2]])
    d = c - sensor
    local = np.stack([d[:, 1], -d[:, 0], d[:, 2]], axis=1)  # rotation by -90 degrees
    lo = np.asarray(net_cfg.origin)
    hi = lo + np.asarray(net_cfg.grid_shape) * net_cfg.voxel_size
    box = np.all((local >= lo) & (local < hi), axis=1)
    clear = np.min(np.abs(np.concatenate([local - lo, local - hi], axis=1)), axis=1) > 1e-4  # centres on a face
    np.testing.assert_array_equal(np.asarray(covered).ravel()[clear], box[clear])  # round either way in float32
    assert clear.mean() > 0.95
    assert 0.4 < box.mean() < 0.6 and not np.asarray(marked).ravel()[~box].any()
    obstacle = perception.obstacle_classes(20)
    assert not obstacle[0] and not obstacle[9] and obstacle[13] and obstacle[14] and obstacle[5]
    static = perception.obstacle_classes(20, movers=False)  # SemanticKITTI's 1-8: vehicles and people
    np.testing.assert_array_equal(static, obstacle & (np.arange(20) > 8))


def test_network_runs_are_fused_only_on_the_ground():
    """Two worlds scanned and perceived with a random tiny OccMamba: the one on its wheels gets the network's
    grid as completed voxels and a perception count; the one flying 1.5 m up keeps its map untouched, unless
    perceive_airborne asks for airborne runs too."""
    net = perception.random_perception("occmamba")
    for airborne_too in (False, True):
        cfg = dataclasses.replace(CFG, perceive_airborne=airborne_too)
        s = simulator.make_sim(cfg.sim)
        layouts = simulator.sample_layouts(s, jax.random.key(1), 2)
        ws = jax.vmap(lambda lay: closed_loop.init_world(cfg, s, lay))(layouts)
        qpos = ws.sim.data.qpos.at[1, 2].set(1.5)
        ws = ws.replace(sim=ws.sim.replace(data=ws.sim.data.replace(qpos=qpos)))
        ws, cloud = jax.jit(jax.vmap(lambda w: closed_loop._sense(cfg, s, w)))(ws)
        after = jax.jit(lambda w, c: closed_loop._perceive(cfg, net, net.state, w, c))(ws, cloud)
        np.testing.assert_array_equal(np.asarray(after.perceptions), [1, int(airborne_too)])
        assert np.asarray(after.map.completed[0]).mean() > 0.3
        flying = jax.tree.map(lambda a: np.asarray(a[1]), (ws.map, after.map))
        if airborne_too:
            assert flying[1].completed.mean() > 0.3
        else:
            jax.tree.map(np.testing.assert_array_equal, *flying)


def test_mover_sweep_is_the_swept_disc():
    """The planner's mover blocking equals a brute-force check of every column centre against the disc a seen
    mover sweeps in mover_horizon (sampled finely along its path); unseen movers block nothing."""
    cfg = dataclasses.replace(closed_loop.LoopConfig(sim=simulator.SimConfig(world=worlds.world_config("dynamic"))),
                              mover_horizon=1.5)
    origin = jnp.array([-3.2, -3.2, 0.05])
    xy = jnp.array([[0.0, 0.0], [1.5, -2.0], [-2.0, 2.0]])
    vel = jnp.array([[0.8, 0.3], [0.0, 0.0], [1.0, 0.0]])
    movers = closed_loop.Movers(xy, vel, jnp.array([True, True, False]))
    got = np.asarray(closed_loop.mover_sweep(cfg, origin, movers))
    assert got.shape == closed_loop.MAP.shape and np.all(got == got[..., :1])
    res, (nx, ny, _) = closed_loop.MAP.resolution, closed_loop.MAP.shape
    ij = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij"), -1)
    centres = np.asarray(origin[:2]) + (ij + 0.5) * res
    path = np.asarray(xy[:2])[:, None] + np.linspace(0, 1, 2001)[None, :, None] * np.asarray(vel[:2])[:, None] * 1.5
    d = np.linalg.norm(centres[:, :, None, None] - path[None, None], axis=-1).min(axis=(2, 3))
    r = cfg.sim.world.mover_radius
    clear_cut = np.abs(d - r) > 1e-3  # away from the rim, where the sampled path's error could flip a cell
    np.testing.assert_array_equal(got[..., 0][clear_cut], (d <= r)[clear_cut])
    near_unseen = np.linalg.norm(centres - np.array([-2.0, 2.0]), axis=-1) < 0.5
    assert got[..., 0].sum() > 0 and not got[..., 0][near_unseen].any()


def test_movers_in_map_only_where_nothing_else_represents_them():
    """A tracked mover blocks the planner's map unless it is predicted in time and movers_in_map is off; without
    predictions it stays in the map whatever movers_in_map says."""
    base = closed_loop.LoopConfig(sim=simulator.SimConfig(world=worlds.world_config("dynamic")))
    m = local_map.empty_map(base.map, jnp.zeros(3))
    movers = closed_loop.Movers(jnp.array([[1.0, 0.5]]), jnp.array([[0.5, 0.0]]), jnp.array([True]))
    pos = jnp.zeros(3)
    disc = np.asarray(closed_loop.mover_sweep(base, closed_loop.planner_grid(base, m)[1], movers))
    assert disc.any()
    for in_map, predict, blocked, predicted in ((True, True, True, True), (False, True, False, True),
                                                (False, False, True, False)):
        cfg = dataclasses.replace(base, movers_in_map=in_map, predict_movers=predict)
        occ, _, pred = closed_loop.planner_inputs(cfg, m, movers, pos)
        np.testing.assert_array_equal(np.asarray(occ), disc if blocked else np.zeros_like(disc))
        assert (pred is not None) == predicted
        if predicted:
            np.testing.assert_allclose(np.asarray(pred[0, :4]), [1.0, 0.5, 0.5, 0.0])
    occ, _, pred = closed_loop.planner_inputs(base, m, None, pos)
    assert pred is None and not np.asarray(occ).any()


def test_seen_movers_needs_a_mover_return_on_it():
    cfg = closed_loop.LoopConfig(sim=simulator.SimConfig(world=worlds.world_config("dynamic")))
    mover, wall = worlds.CLASS_NAMES.index("mover"), worlds.CLASS_NAMES.index("wall")
    xy = jnp.array([[2.0, 0.0], [0.0, 3.0], [-2.0, 0.0]])
    points = jnp.array([[1.7, 0.0, 0.5], [0.0, 2.7, 0.5], [-1.7, 0.0, 0.5], [-1.0, 0.0, 0.5]])
    hit = jnp.array([True, True, False, True])
    cls = jnp.array([mover, wall, mover, mover])  # a wall return, a missed ray, a mover return 1 m off
    got = closed_loop.seen_movers(cfg, xy, jnp.zeros_like(xy), points, hit, cls)
    np.testing.assert_array_equal(np.asarray(got.seen), [True, False, False])


def test_tracks_coast_out_of_sight_for_track_memory():
    """A mover seen at t = 0 and then lost is reported where its last velocity takes it while younger than
    track_memory, and dropped after; a new sighting replaces the track; a never-seen mover is not reported."""
    cfg = closed_loop.LoopConfig(sim=simulator.SimConfig(world=worlds.world_config("dynamic")), track_memory=1.0)
    xy, vel = np.array([[1.0, 2.0], [5.0, 5.0]], np.float32), np.array([[0.5, -0.25], [1.0, 0.0]], np.float32)
    tracks = closed_loop.no_tracks(2)
    tracks = closed_loop.update_tracks(tracks, closed_loop.Movers(xy, vel, jnp.array([True, False])), 0.0)
    unseen = closed_loop.Movers(xy + 9.0, vel, jnp.array([False, False]))  # the truth, which the tracker does not see
    for t, reported in ((0.0, True), (0.6, True), (1.0, True), (1.3, False)):
        tracks_t = closed_loop.update_tracks(tracks, unseen, t)
        got = closed_loop.tracked_movers(cfg, tracks_t, jnp.float32(t))
        np.testing.assert_array_equal(np.asarray(got.seen), [reported, False])
        if reported:
            np.testing.assert_allclose(np.asarray(got.xy[0]), xy[0] + vel[0] * t, atol=1e-6)
        assert np.all(np.isfinite(np.asarray(got.xy)))
    again = closed_loop.update_tracks(tracks, closed_loop.Movers(xy - 1.0, -vel, jnp.array([True, False])), 2.0)
    got = closed_loop.tracked_movers(cfg, again, jnp.float32(2.0))
    np.testing.assert_allclose(np.asarray(got.xy[0]), xy[0] - 1.0)
    assert bool(got.seen[0])
    memoryless = closed_loop.tracked_movers(dataclasses.replace(cfg, track_memory=0.0), tracks, jnp.float32(0.1))
    assert not np.any(np.asarray(memoryless.seen))


def test_target_velocity_cruises_toward_the_goal_where_the_way_is_free():
    """target_speed toward the goal, level, at a ground target with room ahead; at rest at the goal, near it,
    in the air, before a wall just beyond the target, or with target_speed 0."""
    cfg = closed_loop.LoopConfig(target_speed=1.2)
    free = closed_loop._inflated(cfg, jnp.zeros(closed_loop.MAP.shape, bool), jnp.array([0.0, 0.0, 0.05]))
    occ = np.zeros(closed_loop.MAP.shape, bool)
    occ[62] = True  # x in [6.2, 6.3] m: inflated from about 5.9 m
    walled = closed_loop._inflated(cfg, jnp.asarray(occ), jnp.array([0.0, 0.0, 0.05]))
    floor = float(inflated_map.floor_height(free))
    target, goal = jnp.array([5.5, 3.2, floor]), jnp.array([13.5, 9.2, floor])
    got = closed_loop.target_velocity(cfg, free, target, goal)
    np.testing.assert_allclose(np.asarray(got), [0.96, 0.72, 0.0], atol=1e-5)
    at_rest = [
        (cfg, free, target, target),  # the target is the goal
        (cfg, free, target, target + jnp.array([0.6, 0.0, 0.0])),  # within braking distance + goal radius
        (cfg, free, target.at[2].add(1.2), goal),  # an aerial target
        (cfg, walled, target, goal),  # the wall 0.4 m beyond the target
        (dataclasses.replace(cfg, target_speed=0.0), free, target, goal),
    ]
    for c, om, tgt, g in at_rest:
        np.testing.assert_array_equal(np.asarray(closed_loop.target_velocity(c, om, tgt, g)), np.zeros(3))


def test_safety_check_sees_movers_in_time():
    """A robot holding at the origin is unsafe when a seen mover's prediction reaches it within mover_safety_time,
    not when the same mover heads away or was not seen (planner_movers puts it out of reach)."""
    cfg = closed_loop.LoopConfig(sim=simulator.SimConfig(world=worlds.world_config("dynamic")))
    om = closed_loop._inflated(cfg, jnp.zeros(cfg.map.shape, bool), jnp.array([-3.2, -3.2, 0.05]))
    pos = jnp.array([0.0, 0.0, 0.1])
    hold = closed_loop.hold_spline(cfg, pos, jnp.asarray(True))
    reach = cfg.sim.world.mover_radius + cfg.planner.robot_radius + cfg.mover_clearance
    start = jnp.array([[reach + 0.5, 0.0]])  # 0.5 m beyond the collision radius
    for vel, seen, unsafe in (((-1.0, 0.0), True, True), ((1.0, 0.0), True, False), ((-1.0, 0.0), False, False),
                              ((-0.2, 0.0), True, False)):  # the slow one closes only 0.4 m in mover_safety_time
        movers = closed_loop.planner_movers(cfg, closed_loop.Movers(start, jnp.array([vel]), jnp.array([seen])), pos)
        np.testing.assert_allclose(np.asarray(movers[0, 4]), reach)
        assert bool(closed_loop.trajectory_unsafe(cfg, om, hold, jnp.asarray(0.0), movers)) == unsafe
    assert not bool(closed_loop.trajectory_unsafe(cfg, om, hold, jnp.asarray(0.0)))
    # Of many movers the planner gets the max_movers seen ones nearest to the robot.
    xy = jnp.stack([jnp.arange(12.0), jnp.zeros(12)], -1)[::-1]
    seen = jnp.arange(12) % 3 != 0
    got = closed_loop.planner_movers(cfg, closed_loop.Movers(xy, jnp.zeros_like(xy), seen), pos)
    nearest = sorted(float(x) for x, s in zip(xy[:, 0], seen) if s)[: cfg.max_movers]
    assert got.shape == (cfg.max_movers, 5) and sorted(np.asarray(got[:, 0]).tolist()) == nearest


def test_give_way_cuts_the_radius_of_a_mover_the_robot_is_within():
    """With give_way, a mover's radius is at most its distance less 0.05 m and less what it closes in give_way
    seconds, never below the contact distance: cut for near or fast-closing movers, full for far ones."""
    cfg = closed_loop.LoopConfig(sim=simulator.SimConfig(world=worlds.world_config("dynamic")), give_way=0.5)
    full = cfg.sim.world.mover_radius + cfg.planner.robot_radius + cfg.mover_clearance
    contact = cfg.sim.world.mover_radius + cfg.sim.robot.hull_radius
    pos = jnp.array([0.0, 0.0, 0.1])
    xy = np.array([[0.8, 0.0], [0.0, -0.75], [-0.6, 0.0], [3.0, 0.0]])
    vel = np.array([[-0.2, 0.3], [0.0, -1.0], [1.0, 0.0], [-1.0, 0.0]])  # closing 0.2, receding, closing 1.0, far
    got = closed_loop.planner_movers(cfg, closed_loop.Movers(jnp.asarray(xy), jnp.asarray(vel), jnp.ones(4, bool)), pos)
    order = np.argsort(np.linalg.norm(xy, axis=1))
    dist = np.linalg.norm(xy, axis=1)
    closing = np.maximum(-np.sum(vel * xy / dist[:, None], axis=1), 0.0)
    want = np.minimum(full, np.maximum(dist - 0.05 - closing * cfg.give_way, contact))
    np.testing.assert_allclose(np.asarray(got[:4, 4]), want[order], rtol=1e-6)
    np.testing.assert_allclose(want, [0.8 - 0.05 - 0.1, 0.7, contact, full], rtol=1e-6)
    off = closed_loop.planner_movers(dataclasses.replace(cfg, give_way=0.0),
                                     closed_loop.Movers(jnp.asarray(xy), jnp.asarray(vel), jnp.ones(4, bool)), pos)
    np.testing.assert_allclose(np.asarray(off[:4, 4]), full)


def test_evade_point_steps_out_of_a_movers_path():
    """Holding where a mover will pass: the hold moves out of its predicted path (brute-force least gap over
    evade_time), never into the inflated map (a wall on one side); with no mover near, it stays where it is."""
    cfg = closed_loop.LoopConfig(sim=simulator.SimConfig(world=worlds.world_config("dynamic")))
    origin = jnp.array([-3.2, -3.2, 0.05])
    occ = np.zeros(cfg.map.shape, bool)
    occ[:, 40:, :] = True  # a wall from y = 0.8 m up (its inflation reaches y = 0.45 m): no escape that way
    om = closed_loop._inflated(cfg, jnp.asarray(occ), origin)
    pos = jnp.array([0.0, 0.0, 0.1])
    reach = cfg.sim.world.mover_radius + cfg.planner.robot_radius
    movers = jnp.array([[2.0, 0.0, -1.0, 0.0, reach]])  # reaches the robot in 2 s
    got = np.asarray(closed_loop.evade_point(cfg, om, pos, movers))
    assert not bool(inflated_map.is_occupied(om, jnp.asarray(got)))
    ts = np.linspace(0, cfg.evade_time, 201)
    path = np.asarray(movers[0, :2]) + ts[:, None] * np.asarray(movers[0, 2:4])
    least = np.min(np.linalg.norm(path - got[:2], axis=1)) - reach
    assert least > 0.0
    assert np.linalg.norm(got - np.asarray(pos)) <= cfg.escape_radius + 1e-6
    far = jnp.array([[50.0, 0.0, -1.0, 0.0, reach]])
    np.testing.assert_allclose(np.asarray(closed_loop.evade_point(cfg, om, pos, far)), np.asarray(pos))


def test_hold_point_takes_off_only_to_evade():
    """With evade_height, a robot on its wheels whose evade point lies away from it hovers that high above the
    driving height over the point; it stays on its wheels with no mover near, when already airborne, where the
    hover point is inside the inflated map, and with evade_height 0 (the evade point itself)."""
    cfg = closed_loop.LoopConfig(sim=simulator.SimConfig(world=worlds.world_config("dynamic")), evade_height=0.3)
    origin = jnp.array([-3.2, -3.2, 0.05])
    om = closed_loop._inflated(cfg, jnp.zeros(cfg.map.shape, bool), origin)
    pos = jnp.array([0.0, 0.0, 0.1])
    reach = cfg.sim.world.mover_radius + cfg.planner.robot_radius
    movers = jnp.array([[2.0, 0.0, -1.0, 0.0, reach]])
    evade = np.asarray(closed_loop.evade_point(cfg, om, pos, movers))
    assert np.linalg.norm(evade[:2]) > 0.05
    hold, ground = closed_loop.hold_point(cfg, om, pos, jnp.asarray(True), movers)
    np.testing.assert_allclose(np.asarray(hold), [evade[0], evade[1], 0.1 + 0.3], atol=1e-6)
    assert not bool(ground)
    off = dataclasses.replace(cfg, evade_height=0.0)
    hold, ground = closed_loop.hold_point(off, om, pos, jnp.asarray(True), movers)
    np.testing.assert_allclose(np.asarray(hold), evade)
    assert bool(ground)
    far = jnp.array([[50.0, 0.0, -1.0, 0.0, reach]])
    hold, ground = closed_loop.hold_point(cfg, om, pos, jnp.asarray(True), far)
    np.testing.assert_allclose(np.asarray(hold), np.asarray(pos))
    assert bool(ground)
    up = pos.at[2].set(1.0)
    hold, ground = closed_loop.hold_point(cfg, om, up, jnp.asarray(False), movers)
    assert not bool(ground) and float(hold[2]) == pytest.approx(1.0)
    occ = np.zeros(cfg.map.shape, bool)
    occ[:, :, 6] = True  # a layer at 0.7 m: its inflation covers the hover height (0.4 m), not the floor
    low = closed_loop._inflated(cfg, jnp.asarray(occ), origin)
    assert bool(inflated_map.is_occupied(low, jnp.array([*evade[:2], 0.4])))
    assert not bool(inflated_map.is_occupied(low, jnp.asarray(evade)))
    hold, ground = closed_loop.hold_point(cfg, low, pos, jnp.asarray(True), movers)
    np.testing.assert_allclose(np.asarray(hold), evade)
    assert bool(ground)
    hold, ground = closed_loop.hold_point(cfg, om, pos, jnp.asarray(True), None)
    np.testing.assert_allclose(np.asarray(hold), np.asarray(pos))
