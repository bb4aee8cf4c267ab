"""Closed loop in the toy world: reaches the goal under jit, worlds of a batch do not interact and follow their
runs alone, a collision is a failure, runs are deterministic, pooled planning follows the vmap, network runs are fused
only on the ground; the tracker from returns follows the movers, planner latency delays plans in simulated time, the
oracle completion fuses the true scene. One compiled loop (2 worlds, no network) serves most."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agreement import LOOP_HORIZON_TICKS
from omega_jax import geometry
from omega_jax.geometry import primitives
from omega_jax.loop import closed_loop, config, perception, state
from omega_jax.mapping import local_map, tracker
from omega_jax.sim import control, simulator, worlds

CFG = config.LoopConfig(time_limit=8.0)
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
    assert m["outcome"][REACH] == state.SUCCESS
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
    assert m["outcome"][CRASH] == state.COLLISION
    assert not m["success"][CRASH] and np.isnan(m["moving_time"][CRASH])
    assert m["min_clearance"][CRASH] < 0
    assert m["collided_with"][CRASH] == worlds.CLASS_NAMES.index("wall") and m["collided_with"][REACH] == 0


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


def _ticks_to_outcome(outcome: np.ndarray) -> int:
    """Ticks of a trace's world (outcome (ticks,)) up to and including the one its trial ended in."""
    running = outcome == state.RUNNING
    return len(running) if running.all() else int(np.argmin(running)) + 1


def test_queue_refills_finished_slots_with_the_same_results(loop):
    """Three layouts through two slots (the fixture's compiled program): the crashing world ends in the first chunk
    and the third layout starts in its slot at its own tick 0; each world's trial metrics and its trace over its
    own ticks equal its run in an all-at-once batch of two, bit for bit, in the layouts' order."""
    lp, layouts, _, trace, m = loop
    other = jax.tree.map(lambda a: a[0], simulator.sample_layouts(lp.sim, jax.random.key(1), 1))
    three = jax.tree.map(lambda a, b: jnp.concatenate([a, b[None]]), layouts, other)
    ws_p, trace_p = lp.run(jax.tree.map(lambda a, b: jnp.stack([b, a[REACH]]), layouts, other))
    m_p = closed_loop.trial_metrics(ws_p)
    seen = []
    ws_q, trace_q = lp.run_queue(three, slots=2, progress=lambda s, w: seen.append(s),
                                 on_chunk=lambda b, a: seen.append(a.outcome.shape))
    m_q = closed_loop.trial_metrics(ws_q)
    for key in m:
        np.testing.assert_array_equal(m_q[key][:2], m[key], err_msg=key)
        np.testing.assert_array_equal(m_q[key][2], m_p[key][0], err_msg=key)
    alone = [(trace, REACH), (trace, CRASH), (trace_p, 0)]
    ticks = [_ticks_to_outcome(tr.outcome[:, w]) for tr, w in alone]
    chunk = CFG.batching.chunk_ticks
    chunks = [-(-n // chunk) for n in ticks]
    assert chunks[CRASH] == 1 and m_q["outcome"][2] != state.RUNNING
    # The third world ran in the crashed world's slot from the second chunk on.
    assert seen == [CFG.batching.chunk_ticks * CFG.tick_dt, (2,)] * max(chunks[REACH], 1 + chunks[2])
    assert trace_q.pos.shape[:2] == (chunk * max(chunks), 3)
    for i, (tr, w) in enumerate(alone):
        n = chunk * chunks[i]
        for key in ("pos", "quat", "airborne", "outcome"):
            mine, ref = getattr(trace_q, key)[:, i], getattr(tr, key)[:, w]
            np.testing.assert_array_equal(mine[:n], ref[:n], err_msg=f"{key} of world {i}")
            np.testing.assert_array_equal(mine[n:], np.repeat(ref[n - 1 : n], len(mine) - n, 0), err_msg=key)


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
    for cfg in (dataclasses.replace(CFG, batching=config.BatchingConfig(plan_batch=0)),
                dataclasses.replace(CFG, batching=config.BatchingConfig(plan_pool=2))):
        lp = closed_loop.ClosedLoop(cfg)
        ws = lp.init(layouts)
        traces = []
        for k0 in (0, cfg.batching.chunk_ticks):
            ws, trace = lp.chunk(ws, k0)
            traces.append(trace)
        runs.append((lp, ws, traces))
    (_, _, tr_v), (lp, ws_p, tr_p) = runs
    assert int(ws_p.stats.replans[reach]) >= 2 and int(ws_p.stats.replans[crash]) == 1
    n = LOOP_HORIZON_TICKS
    np.testing.assert_array_equal(np.asarray(tr_v[0].outcome[:n]), np.asarray(tr_p[0].outcome[:n]))
    np.testing.assert_array_equal(np.asarray(tr_v[0].airborne[:n]), np.asarray(tr_p[0].airborne[:n]))
    np.testing.assert_allclose(np.asarray(tr_v[0].pos[:n]), np.asarray(tr_p[0].pos[:n]), rtol=0, atol=2e-3)
    ws_s, _ = lp.chunk(lp.init(jax.tree.map(lambda a: a[::-1], layouts)), 0)
    ws_1, _ = lp.chunk(lp.init(layouts), 0)
    for key in ("replans", "plan_failures", "statuses", "nan_plans"):
        np.testing.assert_array_equal(np.asarray(getattr(ws_s.stats, key))[::-1], np.asarray(getattr(ws_1.stats, key)),
                                      err_msg=key)
    np.testing.assert_array_equal(np.asarray(ws_s.outcome)[::-1], np.asarray(ws_1.outcome))
    np.testing.assert_array_equal(np.asarray(ws_s.sim.data.qpos)[::-1], np.asarray(ws_1.sim.data.qpos))


def test_network_runs_are_fused_only_on_the_ground():
    """Two worlds scanned and perceived with a random tiny OccMamba: the one on its wheels gets the network's
    grid as completed voxels and a perception count; the one flying 1.5 m up keeps its map untouched, unless
    perceive_airborne asks for airborne runs too."""
    net = perception.random_perception("occmamba")
    for airborne_too in (False, True):
        cfg = dataclasses.replace(CFG, fusion=config.FusionConfig(perceive_airborne=airborne_too))
        s = simulator.make_sim(cfg.sim)
        layouts = simulator.sample_layouts(s, jax.random.key(1), 2)
        ws = jax.vmap(lambda lay: state.init_world(cfg, s, lay))(layouts)
        qpos = ws.sim.data.qpos.at[1, 2].set(1.5)
        ws = ws.replace(sim=ws.sim.replace(data=ws.sim.data.replace(qpos=qpos)))
        ws, cloud = jax.jit(jax.vmap(lambda w: closed_loop._sense(cfg, s, w)))(ws)
        after = jax.jit(lambda w, c: closed_loop._perceive(cfg, s, net, net.state, w, c))(ws, cloud)
        np.testing.assert_array_equal(np.asarray(after.stats.perceptions), [1, int(airborne_too)])
        assert np.asarray(after.map.completed[0]).mean() > 0.3
        flying = jax.tree.map(lambda a: np.asarray(a[1]), (ws.map, after.map))
        if airborne_too:
            assert flying[1].completed.mean() > 0.3
        else:
            jax.tree.map(np.testing.assert_array_equal, *flying)


def test_view_region_fuses_only_inside_the_cameras_field_of_view():
    """``fusion.region`` "view" with the forward camera: the oracle completion's voxels (the true scene in the
    network's grid) enter the map only where their centres lie in the camera's frustum and range at the scan
    (checked in numpy from the robot's pose), and they are exactly the "grid" region's voxels there; "grid"
    also fuses voxels outside the view (the grid reaches 3.2 m to either side, the camera's view about 1 m at 1 m
    ahead)."""
    maps = {}
    for region in ("grid", "view"):
        cfg = dataclasses.replace(CFG, sensing=config.SensingConfig(sensor=config.CAMERA),
                                  fusion=config.FusionConfig(completion="oracle", region=region, self_clear=0.0))
        s = simulator.make_sim(cfg.sim)
        ws = jax.vmap(lambda lay: state.init_world(cfg, s, lay))(simulator.sample_layouts(s, jax.random.key(1), 1))
        ws, cloud = jax.jit(jax.vmap(lambda w: closed_loop._sense(cfg, s, w)))(ws)
        after = jax.jit(lambda w, c: closed_loop._perceive(cfg, s, None, None, w, c))(ws, cloud)
        maps[region] = jax.tree.map(lambda a: np.asarray(a[0]), (ws.map, after.map))
        data = jax.tree.map(lambda a: a[0], ws.sim.data)
    (before, grid), (_, view) = maps["grid"], maps["view"]
    pos, rot, _, _ = (np.asarray(a, np.float64) for a in simulator.robot_pose(data))
    sensor = pos + rot @ np.asarray(config.CAMERA.offset)
    rel = (np.asarray(local_map.voxel_centres(cfg.map, before), np.float64) - sensor) @ rot
    th, tv = (np.tan(np.radians(f) / 2) for f in (config.CAMERA.hfov_deg, config.CAMERA.vfov_deg))
    ahead = np.where(rel[..., 0] > 0, rel[..., 0], 1.0)
    inside = ((rel[..., 0] > 0) & (np.abs(rel[..., 1]) / ahead < th) & (np.abs(rel[..., 2]) / ahead < tv)
              & (np.linalg.norm(rel, axis=-1) <= config.CAMERA.max_range))
    # Centres within 1e-4 of the frustum's faces or range (in tangent, m) may fall either way in float32.
    edge = np.minimum.reduce([np.abs(np.abs(rel[..., 1]) / ahead - th), np.abs(np.abs(rel[..., 2]) / ahead - tv),
                              np.abs(np.linalg.norm(rel, axis=-1) - config.CAMERA.max_range), np.abs(rel[..., 0])])
    clear = edge > 1e-4
    new = lambda m: (m.logodds > 0) & ~before.observed  # noqa: E731 (the fused predictions)
    assert new(grid).sum() > 50 and (new(grid) & ~inside).sum() > 10
    assert (new(view) & inside).sum() > 10 and clear.mean() > 0.99
    np.testing.assert_array_equal(new(view)[clear], (new(grid) & inside)[clear])
    assert not (view.completed & ~inside & clear).any() and view.completed.sum() < grid.completed.sum()


def test_tracker_from_returns_follows_the_movers():
    """``movers.source`` "tracker": the loop tracks the movers from its scans alone (``mapping.tracker``), with
    no simulator state. In two `dynamic` worlds over 4 s, confirmed tracks exist; at least 80 % of them lie on a
    true mover (within 0.35 m of its axis: the tracker's stated accuracy plus the coasting between scans); the
    median velocity error of those is at most 0.3 m/s (single young tracks, and movers bouncing off the world's
    edge, are further off); and the runs stay finite."""
    cfg = config.LoopConfig(sim=simulator.SimConfig(world=worlds.world_config("dynamic")), time_limit=4.0,
                            movers=config.MoverConfig(source="tracker"))
    lp = closed_loop.ClosedLoop(cfg)
    layouts = simulator.sample_layouts(lp.sim, jax.random.key(3), 2)
    ws, trace = lp.run(layouts)
    assert np.all(np.isfinite(trace.pos)) and int(np.asarray(ws.stats.nan_plans).sum()) == 0
    tcfg = cfg.movers.tracker
    gaps, vel_errors = [], []
    for w in range(2):
        tracks = jax.tree.map(lambda a: a[w], ws.tracks)
        t = ws.sim.t[w]
        xy, vel, valid = (np.asarray(a) for a in tracker.predicted(tcfg, tracks, t))
        layout = jax.tree.map(lambda a: a[w], layouts)
        true_xy, true_vel = (np.asarray(a)[:, :2] for a in worlds.mover_state(cfg.sim.world, layout, t))
        for i in np.flatnonzero(valid):
            d = np.linalg.norm(true_xy - xy[i], axis=1)
            j = int(np.argmin(d))
            gaps.append(d[j])
            if d[j] <= 0.35:
                vel_errors.append(np.linalg.norm(true_vel[j] - vel[i]))
    gaps = np.asarray(gaps)
    assert gaps.size >= 2, gaps
    assert np.mean(gaps <= 0.35) >= 0.8, gaps
    assert vel_errors and np.median(vel_errors) <= 0.3, vel_errors


def test_a_pending_plan_takes_effect_at_its_time():
    """Planner latency: an answer pending from t0 is tracked from the physics step at t0 on (kinematic mode puts
    the robot on the reference, so its position after the tick is the new spline's at the tick's end less t0)
    and then becomes the trajectory; one pending after the tick leaves the robot on the old trajectory."""
    cfg = config.LoopConfig(sim=simulator.SimConfig(world=worlds.world_config("toy"), mode="kinematic"),
                            latency=config.LatencyConfig(planner=0.05))
    s = simulator.make_sim(cfg.sim)
    layout = jax.tree.map(lambda a: a[0], simulator.sample_layouts(s, jax.random.key(0), 1))
    ws = state.init_world(cfg, s, layout)
    start, goal = np.asarray(layout.start), np.asarray(layout.goal)
    ahead = (goal - start) * np.array([1.0, 1.0, 0.0])
    ahead /= np.linalg.norm(ahead)
    k = cfg.planner.num_ctrl - 4
    moving = control.spline_through(start + np.outer(np.arange(k) * 0.05, ahead), 0.025, np.ones(k + 1, bool))
    physics = jax.jit(lambda w: closed_loop._physics(cfg, s, w))
    tick = cfg.tick_dt
    for t0, switched in ((0.05, True), (0.5, False)):
        w = ws.replace(pending=state.Pending(moving, jnp.asarray(t0, jnp.float32)))
        after = physics(w)
        pos = np.asarray(after.sim.data.qpos[:3])
        if switched:
            want = np.asarray(control.reference_at(moving, jnp.asarray(tick - t0)).pos)
            step = float(np.linalg.norm(np.asarray(control.reference_at(moving, jnp.asarray(tick - t0)).vel))) * 0.005
            assert np.linalg.norm(pos[:2] - want[:2]) <= step + 1e-4, (pos, want)
            assert np.linalg.norm(pos[:2] - start[:2]) > 0.01  # it moved
            assert float(after.plan_t0) == pytest.approx(t0) and not bool(after.pending.active)
            np.testing.assert_array_equal(np.asarray(after.spline.ctrl), np.asarray(moving.ctrl))
        else:
            np.testing.assert_allclose(pos[:2], start[:2], atol=1e-4)
            assert bool(after.pending.active) and float(after.plan_t0) == 0.0


def test_with_planner_latency_the_robot_still_reaches_the_goal():
    """The whole loop with a 50 ms planner latency (plans start from the trajectory 50 ms ahead and take effect
    then; no second call while one is pending) reaches the toy world's goal without collision."""
    cfg = dataclasses.replace(CFG, latency=config.LatencyConfig(planner=0.05))
    lp = closed_loop.ClosedLoop(cfg)
    layouts = simulator.sample_layouts(lp.sim, jax.random.key(0), 1)
    ws, trace = lp.run(layouts)
    m = closed_loop.trial_metrics(ws)
    assert m["outcome"][0] == state.SUCCESS, m["outcome"]
    assert m["replans"][0] >= 2 and m["nan_plans"][0] == 0


def _fused_on_true_obstacles(cfg, s, ws):
    """How many voxels the worlds' maps hold occupied without observing them; each must lie on a true obstacle
    (within a grid voxel's half diagonal plus a map voxel)."""
    half_diagonal = np.sqrt(3) * 0.1
    added = 0
    for w in range(ws.map.origin.shape[0]):
        m = jax.tree.map(lambda a, w=w: a[w], ws.map)
        predicted = np.asarray(local_map.occupied(m)) & ~np.asarray(m.observed)
        centres = np.asarray(local_map.voxel_centres(cfg.map, m))[predicted]
        scene = simulator.scene(s, jax.tree.map(lambda a, w=w: a[w], ws.sim))
        clear = jax.vmap(lambda p, scene=scene: primitives.clearance(scene, p, 0.0)[0])(jnp.asarray(centres))
        assert np.all(np.asarray(clear) <= half_diagonal + cfg.map.resolution), np.asarray(clear).max()
        added += len(centres)
    return added


def test_oracle_completion_fuses_the_true_scene_without_a_network():
    """``fusion.completion`` "oracle" needs no network: the loop (here with a perception latency, so its pending
    runs go through the jitted tick) fuses the true scene in the network's grid by the same rule as the network's
    predictions (perceptions counted, voxels completed), and every voxel it adds to the map as an obstacle without
    observing it lies on a true obstacle."""
    cfg = dataclasses.replace(CFG, fusion=config.FusionConfig(completion="oracle"),
                              latency=config.LatencyConfig(perception=0.05))
    lp = closed_loop.ClosedLoop(cfg)
    layouts = simulator.sample_layouts(lp.sim, jax.random.key(0), 2)
    ws, trace = lp.chunk(lp.init(layouts), 0, use_perception=True)
    assert np.all(np.isfinite(trace.pos))
    assert np.all(np.asarray(ws.stats.perceptions) >= 1) and np.asarray(ws.map.completed).mean() > 0.2
    assert _fused_on_true_obstacles(cfg, lp.sim, ws) > 0
    with pytest.raises(ValueError, match="oracle completion"):
        closed_loop.ClosedLoop(CFG).chunk(lp.init(layouts), 0, use_perception=True)


def test_the_map_oracle_covers_the_whole_map_with_true_obstacles():
    """``fusion.completion`` "oracle_map": one run completes the whole local map around the robot (but for the
    voxels within the network grid's floor margin) with the true scene."""
    cfg = dataclasses.replace(CFG, fusion=config.FusionConfig(completion="oracle_map"))
    s = simulator.make_sim(cfg.sim)
    layouts = simulator.sample_layouts(s, jax.random.key(0), 2)
    ws = jax.vmap(lambda lay: state.init_world(cfg, s, lay))(layouts)
    ws, cloud = jax.jit(jax.vmap(lambda w: closed_loop._sense(cfg, s, w)))(ws)
    ws = jax.jit(lambda w, c: closed_loop._perceive(cfg, s, None, None, w, c))(ws, cloud)
    assert np.asarray(ws.map.completed).mean() > 0.99
    assert _fused_on_true_obstacles(cfg, s, ws) > 0


def test_the_depth_camera_sees_only_ahead():
    """``sensing.sensor`` CAMERA: one scan from the start observes map voxels only inside the camera's horizontal
    field of view (87 degrees, plus a voxel's width of slack), where the LiDAR observes all around; a jitted chunk
    of the loop with the camera runs and stays finite."""
    cfg = dataclasses.replace(CFG, sensing=config.SensingConfig(sensor=config.CAMERA))
    s = simulator.make_sim(cfg.sim)
    layouts = simulator.sample_layouts(s, jax.random.key(0), 2)
    observed = {}
    for name, c in (("camera", cfg), ("lidar", CFG)):
        ws = jax.vmap(lambda lay, c=c: state.init_world(c, s, lay))(layouts)
        ws, _ = jax.jit(jax.vmap(lambda w, c=c: closed_loop._sense(c, s, w)))(ws)
        observed[name] = ws
    for w in range(2):
        m = jax.tree.map(lambda a: a[w], observed["camera"].map)
        pos, rot, _, _ = simulator.robot_pose(jax.tree.map(lambda a: a[w], observed["camera"].sim.data))
        sensor = np.asarray(pos + rot @ jnp.asarray(config.CAMERA.offset))
        centres = np.asarray(local_map.voxel_centres(cfg.map, m))[np.asarray(m.observed)]
        rel = centres[:, :2] - sensor[:2]
        forward = np.asarray(rot)[:2, 0] / np.linalg.norm(np.asarray(rot)[:2, 0])
        angle = np.degrees(np.arccos(np.clip(rel @ forward / np.linalg.norm(rel, axis=1), -1, 1)))
        slack = np.degrees(np.arctan2(cfg.map.resolution, np.linalg.norm(rel, axis=1)))
        assert len(centres) > 100 and np.all(angle <= 87.0 / 2 + slack + 1e-3), angle.max()
        lidar_map = jax.tree.map(lambda a: a[w], observed["lidar"].map)
        assert np.asarray(lidar_map.observed).sum() > 2 * len(centres)
    lp = closed_loop.ClosedLoop(cfg)
    ws, trace = lp.chunk(lp.init(layouts), 0)
    assert np.all(np.isfinite(trace.pos)) and np.all(np.asarray(ws.stats.replans) >= 1)


def test_sensor_noise_is_drawn_per_layout_and_tick():
    """``sensing.noise``: a layout draws the same noise wherever it sits in a batch (so methods compared on it see
    the same scans), successive ticks draw afresh, lost returns clear nothing; without noise there is no key."""
    cfg = dataclasses.replace(CFG, sensing=config.SensingConfig(sensor=config.CAMERA, noise=geometry.D435I_NOISE))
    s = simulator.make_sim(cfg.sim)
    layouts = simulator.sample_layouts(s, jax.random.key(0), 2)
    swapped = jax.tree.map(lambda a: a[::-1], layouts)
    sense = jax.jit(jax.vmap(lambda w: closed_loop._sense(cfg, s, w)))
    init = jax.jit(jax.vmap(lambda lay: state.init_world(cfg, s, lay)))
    ws, (pts, hit, _) = sense(init(layouts))
    _, (pts_swapped, _, _) = sense(init(swapped))
    np.testing.assert_array_equal(np.asarray(pts), np.asarray(pts_swapped)[::-1])
    _, (pts_next, hit_next, _) = sense(ws)
    both = np.asarray(hit) & np.asarray(hit_next)
    assert both.sum() > 100 and not np.array_equal(np.asarray(pts)[both], np.asarray(pts_next)[both])
    clean = dataclasses.replace(cfg, sensing=config.SensingConfig(sensor=config.CAMERA))
    ws_clean = jax.vmap(lambda lay: state.init_world(clean, s, lay))(layouts)
    assert ws_clean.key is None
    ws_clean, (_, hit_clean, _) = jax.jit(jax.vmap(lambda w: closed_loop._sense(clean, s, w)))(ws_clean)
    assert np.asarray(hit).sum() < np.asarray(hit_clean).sum()  # grazing floor returns and dropouts are lost
    assert np.asarray(ws.map.observed).sum() < np.asarray(ws_clean.map.observed).sum()


def test_perception_latency_fuses_a_run_later_where_the_map_has_moved():
    """``latency.perception``: a completion run leaves the map as it was until its time, then enters it as the
    same run fused at once would have, in the map as it has moved since (reference: the run without latency, and
    that map re-centred); the jitted loop with it runs in the oracle completion's test."""
    oracle = config.FusionConfig(completion="oracle")
    now = dataclasses.replace(CFG, fusion=oracle)
    later = dataclasses.replace(now, latency=config.LatencyConfig(perception=0.05))
    s = simulator.make_sim(now.sim)
    layouts = simulator.sample_layouts(s, jax.random.key(0), 2)
    ws = jax.vmap(lambda lay: state.init_world(later, s, lay))(layouts)
    ws, cloud = jax.vmap(lambda w: closed_loop._sense(later, s, w))(ws)
    assert not np.asarray(ws.pending_prediction.active).any()
    at_once = closed_loop._perceive(now, s, None, None, ws.replace(pending_prediction=None), cloud)
    pending = closed_loop._perceive(later, s, None, None, ws, cloud)
    assert np.asarray(at_once.map.completed).any() and np.asarray(pending.pending_prediction.active).all()
    np.testing.assert_array_equal(np.asarray(pending.map.logodds), np.asarray(ws.map.logodds))
    np.testing.assert_array_equal(np.asarray(pending.stats.perceptions), np.asarray(at_once.stats.perceptions))
    early = closed_loop._fuse_due(later, pending)
    np.testing.assert_array_equal(np.asarray(early.map.logodds), np.asarray(ws.map.logodds))
    assert np.asarray(early.pending_prediction.active).all()
    # Due, after the map moved by (0.3, -0.2) m: the delayed run equals the immediate one's map moved alike.
    t = pending.sim.t + 0.05
    centre = ws.sim.data.qpos[:, :3].at[:, 2].set(0.0) + jnp.array([0.3, -0.2, 0.0])
    moved = jax.vmap(lambda m, c: local_map.recenter(later.map, m, c))(pending.map, centre)
    fused = closed_loop._fuse_due(later, pending.replace(map=moved, sim=pending.sim.replace(t=t)))
    want = jax.vmap(lambda m, c: local_map.recenter(later.map, m, c))(at_once.map, centre)
    assert not np.asarray(fused.pending_prediction.active).any()
    for name in ("logodds", "observed", "completed"):
        np.testing.assert_array_equal(np.asarray(getattr(fused.map, name)), np.asarray(getattr(want, name)))
    assert (np.asarray(fused.map.logodds) != np.asarray(moved.logodds)).any()


def test_the_trajectory_clock_waits_for_a_robot_that_turns():
    """With ``safety.wait_turn``, a robot on its wheels whose trajectory leaves behind it (no reversing: it turns
    on the spot first) is not left behind: the clock runs at the controller's alignment (``plan_t0`` moves on by
    the wait, counted in ``stats.waited``), so the reference stays near while the robot turns and then drives off;
    without it the reference runs away. A robot facing its way leaves the clock alone."""
    base = config.LoopConfig(sim=simulator.SimConfig(world=worlds.world_config("toy"),
                                                     control=control.ControlConfig(reverse=False)))
    s = simulator.make_sim(base.sim)
    layout = jax.tree.map(lambda a: a[0], simulator.sample_layouts(s, jax.random.key(0), 1))
    ws0 = state.init_world(base, s, layout)
    start = np.asarray(ws0.sim.data.qpos[:3])
    ahead = np.asarray(control.body_heading(control.quat_to_rot(ws0.sim.data.qpos[3:7])))
    k = base.planner.num_ctrl - 4

    def line(direction):
        return control.spline_through(start + np.outer(np.arange(k) * 0.1, direction), 0.1, np.ones(k + 1, bool))

    runs = {}
    for name, wait, direction in (("behind_off", False, -ahead), ("behind_on", True, -ahead), ("ahead_on", True, ahead)):
        cfg = dataclasses.replace(base, safety=config.SafetyConfig(wait_turn=wait))
        physics = jax.jit(lambda w, cfg=cfg: closed_loop._physics(cfg, s, w))
        ws = ws0.replace(spline=line(direction))
        worst = 0.0
        for _ in range(20):  # 2 s
            ws = physics(ws)
            ref = control.reference_at(ws.spline, ws.sim.t - ws.plan_t0)
            worst = max(worst, float(np.linalg.norm(np.asarray(ws.sim.data.qpos[:3] - ref.pos))))
        assert float(ws.stats.waited) == pytest.approx(float(ws.plan_t0), abs=1e-5)  # what the clock lost
        moved = float((np.asarray(ws.sim.data.qpos[:3]) - start) @ direction)
        runs[name] = worst, float(ws.plan_t0), moved
    behind_off, behind_on, ahead_on = runs["behind_off"], runs["behind_on"], runs["ahead_on"]
    assert behind_off[1] == 0.0 and behind_off[0] > 0.8, runs
    assert behind_on[1] > 0.3 and behind_on[0] < 0.5 * behind_off[0] and behind_on[2] > 0.3, runs  # it drove off
    assert ahead_on[1] < 0.05 and ahead_on[0] < 0.3, runs
