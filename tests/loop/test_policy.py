"""The replanning policy of one world: local targets, escape starts, evade and hold points, the safety check, what the planner gets."""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from omega_jax.loop import config, policy, tracking
from omega_jax.mapping import local_map
from omega_jax.planning import inflated_map
from omega_jax.sim import control, simulator, worlds


def test_local_target_keeps_its_clearance():
    """A wall across the way 3 m ahead: the straight-ahead ground target 2.5 m out is free but 0.2 m from the
    inflated wall, so the target moves to the next candidate with room around it (0.75 of the horizon)."""
    cfg = config.LoopConfig()
    occ = np.zeros(config.MAP.shape, bool)
    occ[62] = True  # x in [6.2, 6.3] m: inflated from about 5.9 m
    origin = jnp.array([0.0, 0.0, 0.05])
    om = policy.inflated_grid(cfg, jnp.asarray(occ), origin)
    pos, goal = jnp.array([3.2, 3.2, 0.1]), jnp.array([13.2, 3.2, 0.1])
    ahead = policy.local_target(dataclasses.replace(cfg, targets=config.TargetConfig(clearance=0.0)), om, pos, goal, jnp.asarray(0))
    np.testing.assert_allclose(np.asarray(ahead), [3.2 + cfg.targets.horizon, 3.2, 0.1], atol=1e-5)
    target = policy.local_target(cfg, om, pos, goal, jnp.asarray(0))
    np.testing.assert_allclose(np.asarray(target), [3.2 + 0.75 * cfg.targets.horizon, 3.2, 0.1], atol=1e-5)
    ring = np.asarray(target) + cfg.targets.clearance * np.array([[0, 0, 0], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]])
    assert not np.any(np.asarray(inflated_map.is_occupied(om, jnp.asarray(ring, jnp.float32))))


def test_local_target_lands_only_where_known():
    """A robot flying 2.5 m up with nothing below it known (observed or completed) aims at the level-flight
    candidate straight ahead (2.4 m above the floor, within unseen_drop 0.6 m of its height), not at the ground;
    once the ground voxel ahead is known it aims there again. On the ground, with the option off, or at the goal within the
    horizon, unknown targets are taken as before."""
    cfg = config.LoopConfig(targets=config.TargetConfig(unseen_drop=0.6))
    om = policy.inflated_grid(cfg, jnp.zeros(config.MAP.shape, bool), jnp.array([0.0, 0.0, 0.05]))
    floor = float(inflated_map.floor_height(om))
    unseen = jnp.zeros(config.MAP.shape, bool)
    goal = jnp.array([13.2, 3.2, 0.1])
    ground_ahead = np.array([3.2 + cfg.targets.horizon, 3.2, floor])
    target = lambda pos, obs, c=cfg, g=goal: np.asarray(  # noqa: E731
        policy.local_target(c, om, jnp.asarray(pos), g, jnp.asarray(0), None, obs))
    flying = np.array([3.2, 3.2, floor + 2.5])
    np.testing.assert_allclose(target(flying, unseen), [3.2 + cfg.targets.horizon, 3.2, floor + 2.4], atol=1e-5)
    idx = np.floor((ground_ahead - np.asarray(om.origin)) / cfg.map.resolution).astype(int)
    seen = unseen.at[tuple(idx)].set(True)
    np.testing.assert_allclose(target(flying, seen), ground_ahead, atol=1e-5)
    np.testing.assert_allclose(target(np.array([3.2, 3.2, floor]), unseen), ground_ahead, atol=1e-5)
    np.testing.assert_allclose(target(flying, None), ground_ahead, atol=1e-5)
    off = dataclasses.replace(cfg, targets=config.TargetConfig(unseen_drop=float("inf")))
    np.testing.assert_allclose(target(flying, unseen, off), ground_ahead, atol=1e-5)
    near_goal = jnp.array([5.0, 3.2, floor])
    np.testing.assert_allclose(target(flying, unseen, cfg, near_goal), near_goal, atol=1e-5)


def test_local_target_keeps_clear_of_predicted_movers():
    """A mover that crosses the straight-ahead target within target_mover_time moves the target to a candidate
    it leaves clear (numpy check of the gaps over the window); without the movers, or with target_mover_time 0,
    the target stays straight ahead."""
    cfg = config.LoopConfig()
    om = policy.inflated_grid(cfg, jnp.zeros(config.MAP.shape, bool), jnp.array([0.0, 0.0, 0.05]))
    pos, goal = jnp.array([3.2, 3.2, 0.1]), jnp.array([13.2, 3.2, 0.1])
    ahead = np.array([3.2 + cfg.targets.horizon, 3.2, 0.1])
    # 1 m beside the straight-ahead target, heading across it at 0.5 m/s; collision radius 0.65 m.
    movers = np.array([[ahead[0], ahead[1] + 1.0, 0.0, -0.5, 0.65]], np.float32)
    target = np.asarray(policy.local_target(cfg, om, pos, goal, jnp.asarray(0), jnp.asarray(movers)))
    assert np.linalg.norm(target - ahead) > 0.1
    t = np.linspace(0.0, cfg.targets.mover_time, 50)
    at = movers[0, :2] + t[:, None] * movers[0, 2:4]
    assert (np.linalg.norm(target[:2] - at, axis=1) - movers[0, 4]).min() >= cfg.targets.clearance - 0.02
    assert (np.linalg.norm(ahead[:2] - at, axis=1) - movers[0, 4]).min() < 0
    for c, mv in ((cfg, None), (dataclasses.replace(cfg, targets=config.TargetConfig(mover_time=0.0)), jnp.asarray(movers))):
        np.testing.assert_allclose(np.asarray(policy.local_target(c, om, pos, goal, jnp.asarray(0), mv)), ahead, atol=1e-5)


def test_escape_start_leaves_the_inflation_by_the_nearest_way():
    """A robot 0.1 m inside the inflated margin of a wall plans from a free point on its own side of the wall,
    at most one radial step farther than the nearest free point (brute force over a 1 cm disc); a robot
    outside the margin, or with escape_radius 0, or with no free point in reach, keeps its position."""
    cfg = config.LoopConfig()
    occ = np.zeros(config.MAP.shape, bool)
    occ[62] = True
    origin = jnp.array([0.0, 0.0, 0.05])
    om = policy.inflated_grid(cfg, jnp.asarray(occ), origin)
    goal = jnp.array([13.0, 3.2, 0.1])
    xs = np.arange(4.0, 6.2, 0.01)
    free_x = xs[~np.asarray(inflated_map.is_occupied(om, jnp.asarray(np.stack([xs, 3.2 + 0 * xs, 0.1 + 0 * xs], -1))))]
    edge = free_x.max()  # the wall's margin begins just past this x
    pos = jnp.array([edge + 0.1, 3.2, 0.1])
    assert bool(inflated_map.is_occupied(om, pos))
    start = np.asarray(policy.escape_start(cfg, om, pos, goal))
    assert not bool(inflated_map.is_occupied(om, jnp.asarray(start)))
    assert start[0] < float(pos[0]) and start[2] == pytest.approx(0.1)  # away from the wall, at its height
    axis = np.arange(-cfg.safety.escape_radius, cfg.safety.escape_radius + 1e-9, 0.01)
    g = np.stack(np.meshgrid(axis, axis, indexing="ij"), -1).reshape(-1, 2)
    g = g[np.linalg.norm(g, axis=1) <= cfg.safety.escape_radius]
    pts = np.concatenate([np.asarray(pos)[:2] + g, np.full((len(g), 1), 0.1)], 1)
    nearest = np.linalg.norm(g[~np.asarray(inflated_map.is_occupied(om, jnp.asarray(pts, jnp.float32)))], axis=1).min()
    assert np.linalg.norm(start - np.asarray(pos)) <= nearest + cfg.safety.escape_radius / 4 + 1e-6
    outside = jnp.array([edge - 0.5, 3.2, 0.1])
    np.testing.assert_array_equal(np.asarray(policy.escape_start(cfg, om, outside, goal)), np.asarray(outside))
    off = dataclasses.replace(cfg, safety=config.SafetyConfig(escape_radius=0.0))
    np.testing.assert_array_equal(np.asarray(policy.escape_start(off, om, pos, goal)), np.asarray(pos))
    walled = policy.inflated_grid(cfg, jnp.ones(config.MAP.shape, bool), origin)
    np.testing.assert_array_equal(np.asarray(policy.escape_start(cfg, walled, pos, goal)), np.asarray(pos))


def test_target_velocity_cruises_toward_the_goal_where_the_way_is_free():
    """target_speed toward the goal, level, at a ground target with room ahead; at rest at the goal, near it,
    in the air, before a wall just beyond the target, or with target_speed 0."""
    cfg = config.LoopConfig(targets=config.TargetConfig(speed=1.2))
    free = policy.inflated_grid(cfg, jnp.zeros(config.MAP.shape, bool), jnp.array([0.0, 0.0, 0.05]))
    occ = np.zeros(config.MAP.shape, bool)
    occ[62] = True  # x in [6.2, 6.3] m: inflated from about 5.9 m
    walled = policy.inflated_grid(cfg, jnp.asarray(occ), jnp.array([0.0, 0.0, 0.05]))
    floor = float(inflated_map.floor_height(free))
    target, goal = jnp.array([5.5, 3.2, floor]), jnp.array([13.5, 9.2, floor])
    got = policy.target_velocity(cfg, free, target, goal)
    np.testing.assert_allclose(np.asarray(got), [0.96, 0.72, 0.0], atol=1e-5)
    at_rest = [
        (cfg, free, target, target),  # the target is the goal
        (cfg, free, target, target + jnp.array([0.6, 0.0, 0.0])),  # within braking distance + goal radius
        (cfg, free, target.at[2].add(1.2), goal),  # an aerial target
        (cfg, walled, target, goal),  # the wall 0.4 m beyond the target
        (dataclasses.replace(cfg, targets=config.TargetConfig(speed=0.0)), free, target, goal),
    ]
    for c, om, tgt, g in at_rest:
        np.testing.assert_array_equal(np.asarray(policy.target_velocity(c, om, tgt, g)), np.zeros(3))


def test_safety_check_sees_movers_in_time():
    """A robot holding at the origin is unsafe when a seen mover's prediction reaches it within mover_safety_time,
    not when the same mover heads away or was not seen (planner_movers puts it out of reach)."""
    cfg = config.LoopConfig(sim=simulator.SimConfig(world=worlds.world_config("dynamic")))
    om = policy.inflated_grid(cfg, jnp.zeros(cfg.map.shape, bool), jnp.array([-3.2, -3.2, 0.05]))
    pos = jnp.array([0.0, 0.0, 0.1])
    hold = policy.hold_spline(cfg, pos, jnp.asarray(True))
    reach = cfg.sim.world.mover_radius + cfg.planner.robot_radius + cfg.movers.clearance
    start = jnp.array([[reach + 0.5, 0.0]])  # 0.5 m beyond the collision radius
    for vel, seen, unsafe in (((-1.0, 0.0), True, True), ((1.0, 0.0), True, False), ((-1.0, 0.0), False, False),
                              ((-0.2, 0.0), True, False)):  # the slow one closes only 0.4 m in mover_safety_time
        movers = tracking.planner_movers(cfg, tracking.Movers(start, jnp.array([vel]), jnp.array([seen])), pos)
        np.testing.assert_allclose(np.asarray(movers[0, 4]), reach)
        assert bool(policy.trajectory_unsafe(cfg, om, hold, jnp.asarray(0.0), movers)) == unsafe
    assert not bool(policy.trajectory_unsafe(cfg, om, hold, jnp.asarray(0.0)))
    # Of many movers the planner gets the max_movers seen ones nearest to the robot.
    xy = jnp.stack([jnp.arange(12.0), jnp.zeros(12)], -1)[::-1]
    seen = jnp.arange(12) % 3 != 0
    got = tracking.planner_movers(cfg, tracking.Movers(xy, jnp.zeros_like(xy), seen), pos)
    nearest = sorted(float(x) for x, s in zip(xy[:, 0], seen) if s)[: cfg.movers.max_count]
    assert got.shape == (cfg.movers.max_count, 5) and sorted(np.asarray(got[:, 0]).tolist()) == nearest


def test_evade_point_steps_out_of_a_movers_path():
    """Holding where a mover will pass: the hold moves out of its predicted path (brute-force least gap over
    evade_time), never into the inflated map (a wall on one side); with no mover near, it stays where it is."""
    cfg = config.LoopConfig(sim=simulator.SimConfig(world=worlds.world_config("dynamic")))
    origin = jnp.array([-3.2, -3.2, 0.05])
    occ = np.zeros(cfg.map.shape, bool)
    occ[:, 40:, :] = True  # a wall from y = 0.8 m up (its inflation reaches y = 0.45 m): no escape that way
    om = policy.inflated_grid(cfg, jnp.asarray(occ), origin)
    pos = jnp.array([0.0, 0.0, 0.1])
    reach = cfg.sim.world.mover_radius + cfg.planner.robot_radius
    movers = jnp.array([[2.0, 0.0, -1.0, 0.0, reach]])  # reaches the robot in 2 s
    got = np.asarray(policy.evade_point(cfg, om, pos, movers))
    assert not bool(inflated_map.is_occupied(om, jnp.asarray(got)))
    ts = np.linspace(0, cfg.safety.evade_time, 201)
    path = np.asarray(movers[0, :2]) + ts[:, None] * np.asarray(movers[0, 2:4])
    least = np.min(np.linalg.norm(path - got[:2], axis=1)) - reach
    assert least > 0.0
    assert np.linalg.norm(got - np.asarray(pos)) <= cfg.safety.escape_radius + 1e-6
    far = jnp.array([[50.0, 0.0, -1.0, 0.0, reach]])
    np.testing.assert_allclose(np.asarray(policy.evade_point(cfg, om, pos, far)), np.asarray(pos))


def test_hold_spline_goes_to_the_point_at_hold_speed():
    """With ``safety.hold_speed`` and a start, the hold trajectory leaves the start at rest, moves in a straight
    line to the hold point at about that mean speed, and stays there; without either it stands at the point."""
    cfg = config.LoopConfig(safety=config.SafetyConfig(hold_speed=0.8))
    start, hold = jnp.array([1.0, 2.0, 0.1]), jnp.array([1.6, 1.2, 0.1])
    sp = policy.hold_spline(cfg, hold, jnp.asarray(True), start)
    ts = np.linspace(0.0, float(sp.duration) + 1.0, 400)
    refs = [control.reference_at(sp, jnp.asarray(t)) for t in ts]
    pos = np.array([np.asarray(r.pos) for r in refs])
    speed = np.array([np.linalg.norm(np.asarray(r.vel)) for r in refs])
    np.testing.assert_allclose(pos[0], start, atol=1e-6)
    np.testing.assert_allclose(pos[-1], hold, atol=1e-6)
    assert speed[0] < 1e-6 and speed[-1] == 0.0
    line = (pos - np.asarray(start)) @ np.asarray(hold - start) / 1.0**2
    off = pos - np.asarray(start) - np.outer(line, np.asarray(hold - start))
    assert np.abs(off).max() < 1e-5  # on the segment
    assert float(sp.duration) == pytest.approx(1.0 / 0.8, rel=1e-5)  # 1 m at 0.8 m/s
    assert 0.8 <= speed.max() <= 0.8 * 1.15
    assert bool(np.all(np.asarray(sp.ground)))
    for c, st in ((cfg, None), (config.LoopConfig(), start)):
        still = policy.hold_spline(c, hold, jnp.asarray(False), st)
        np.testing.assert_array_equal(np.asarray(still.ctrl), np.broadcast_to(np.asarray(hold), still.ctrl.shape))


def test_evade_point_along_the_way_is_the_best_candidate():
    """With ``safety.hold_speed`` the evade point maximises the least gap (capped at 0.5 m) along the straight way
    to it over evade_time, against a brute-force numpy search of the same candidates on a fine time grid; in the
    case below the point chosen as if the robot stood there at once is worse along the way."""
    base = config.LoopConfig(sim=simulator.SimConfig(world=worlds.world_config("dynamic")))
    cfg = dataclasses.replace(base, safety=config.SafetyConfig(hold_speed=0.5))
    om = policy.inflated_grid(cfg, jnp.zeros(cfg.map.shape, bool), jnp.array([-3.2, -3.2, 0.05]))
    pos = np.array([0.0, 0.0, 0.1])
    reach = cfg.sim.world.mover_radius + cfg.planner.robot_radius
    angles = np.arange(16) * 2 * np.pi / 16
    cands = np.array([[r * np.cos(a), r * np.sin(a)] for r in 0.8 * np.arange(5) / 4 for a in angles])
    ts = np.linspace(0.0, cfg.safety.evade_time, 401)

    def way_gap(p, movers):
        r = np.linalg.norm(p)
        xy = np.minimum(ts * 0.5 / max(r, 1e-6), 1.0)[:, None] * p[None]
        at = movers[:, None, :2] + ts[None, :, None] * movers[:, None, 2:4]
        return min((np.linalg.norm(xy[None] - at, axis=-1) - movers[:, None, 4]).min(), 0.5)

    rng = np.random.default_rng(0)
    for _ in range(40):
        n = rng.integers(1, 4)
        movers = np.concatenate([rng.uniform(-2.5, 2.5, (n, 2)), rng.uniform(-1, 1, (n, 2)), np.full((n, 1), reach)], 1)
        got = np.asarray(policy.evade_point(cfg, om, jnp.asarray(pos), jnp.asarray(movers, jnp.float32)))
        best = max(way_gap(c, movers) for c in cands)
        assert way_gap(got[:2], movers) >= best - 0.02, (movers, got)
    movers = np.array([[0.25, 1.04, 0.29, -0.93, reach]])
    along = np.asarray(policy.evade_point(cfg, om, jnp.asarray(pos), jnp.asarray(movers, jnp.float32)))
    at_once = np.asarray(policy.evade_point(base, om, jnp.asarray(pos), jnp.asarray(movers, jnp.float32)))
    assert way_gap(along[:2], movers) > way_gap(at_once[:2], movers) + 0.1


def test_hold_point_takes_off_only_to_evade():
    """With evade_height, a robot on its wheels whose evade point lies away from it hovers that high above the
    driving height over the point; it stays on its wheels with no mover near, when already airborne, where the
    hover point is inside the inflated map, and with evade_height 0 (the evade point itself)."""
    cfg = config.LoopConfig(sim=simulator.SimConfig(world=worlds.world_config("dynamic")),
                                 safety=config.SafetyConfig(evade_height=0.3))
    origin = jnp.array([-3.2, -3.2, 0.05])
    om = policy.inflated_grid(cfg, jnp.zeros(cfg.map.shape, bool), origin)
    pos = jnp.array([0.0, 0.0, 0.1])
    reach = cfg.sim.world.mover_radius + cfg.planner.robot_radius
    movers = jnp.array([[2.0, 0.0, -1.0, 0.0, reach]])
    evade = np.asarray(policy.evade_point(cfg, om, pos, movers))
    assert np.linalg.norm(evade[:2]) > 0.05
    hold, ground = policy.hold_point(cfg, om, pos, jnp.asarray(True), movers)
    np.testing.assert_allclose(np.asarray(hold), [evade[0], evade[1], 0.1 + 0.3], atol=1e-6)
    assert not bool(ground)
    off = dataclasses.replace(cfg, safety=config.SafetyConfig(evade_height=0.0))
    hold, ground = policy.hold_point(off, om, pos, jnp.asarray(True), movers)
    np.testing.assert_allclose(np.asarray(hold), evade)
    assert bool(ground)
    far = jnp.array([[50.0, 0.0, -1.0, 0.0, reach]])
    hold, ground = policy.hold_point(cfg, om, pos, jnp.asarray(True), far)
    np.testing.assert_allclose(np.asarray(hold), np.asarray(pos))
    assert bool(ground)
    up = pos.at[2].set(1.0)
    hold, ground = policy.hold_point(cfg, om, up, jnp.asarray(False), movers)
    assert not bool(ground) and float(hold[2]) == pytest.approx(1.0)
    occ = np.zeros(cfg.map.shape, bool)
    occ[:, :, 6] = True  # a layer at 0.7 m: its inflation covers the hover height (0.4 m), not the floor
    low = policy.inflated_grid(cfg, jnp.asarray(occ), origin)
    assert bool(inflated_map.is_occupied(low, jnp.array([*evade[:2], 0.4])))
    assert not bool(inflated_map.is_occupied(low, jnp.asarray(evade)))
    hold, ground = policy.hold_point(cfg, low, pos, jnp.asarray(True), movers)
    np.testing.assert_allclose(np.asarray(hold), evade)
    assert bool(ground)
    hold, ground = policy.hold_point(cfg, om, pos, jnp.asarray(True), None)
    np.testing.assert_allclose(np.asarray(hold), np.asarray(pos))


def test_movers_in_map_only_where_nothing_else_represents_them():
    """A tracked mover blocks the planner's map unless it is predicted in time and movers_in_map is off; without
    predictions it stays in the map whatever movers_in_map says."""
    base = config.LoopConfig(sim=simulator.SimConfig(world=worlds.world_config("dynamic")))
    m = local_map.empty_map(base.map, jnp.zeros(3))
    movers = tracking.Movers(jnp.array([[1.0, 0.5]]), jnp.array([[0.5, 0.0]]), jnp.array([True]))
    pos = jnp.zeros(3)
    disc = np.asarray(tracking.mover_sweep(base, policy.planner_grid(base, m)[1], movers))
    assert disc.any()
    for in_map, predict, blocked, predicted in ((True, True, True, True), (False, True, False, True),
                                                (False, False, True, False)):
        cfg = dataclasses.replace(base, movers=config.MoverConfig(in_map=in_map, predict=predict))
        occ, _, pred = policy.planner_inputs(cfg, m, movers, pos)
        np.testing.assert_array_equal(np.asarray(occ), disc if blocked else np.zeros_like(disc))
        assert (pred is not None) == predicted
        if predicted:
            np.testing.assert_allclose(np.asarray(pred[0, :4]), [1.0, 0.5, 0.5, 0.0])
    occ, _, pred = policy.planner_inputs(base, m, None, pos)
    assert pred is None and not np.asarray(occ).any()


def test_unknown_space_is_occupied_to_the_planner_only_with_that_rule():
    """``unknown.rule`` "occupied": a voxel is occupied to the planner when the map holds it occupied, or when it is
    neither observed nor completed and more than ``unknown.near`` m from the robot horizontally (brute force over
    the voxel centres); "free" (the default) leaves the map's occupancy as it is."""
    base = config.LoopConfig()
    pos = jnp.array([0.05, -0.02, 0.3])
    m = local_map.empty_map(base.map, pos)
    shape = base.map.shape
    rng = np.random.default_rng(0)
    observed = rng.random(shape) < 0.3
    completed = rng.random(shape) < 0.2
    logodds = np.where(observed & (rng.random(shape) < 0.2), 1.0, np.where(observed, -0.4, 0.0)).astype(np.float32)
    m = m.replace(logodds=jnp.asarray(logodds), observed=jnp.asarray(observed), completed=jnp.asarray(completed))
    free_occ, _, _ = policy.planner_inputs(base, m, None, pos)
    np.testing.assert_array_equal(np.asarray(free_occ), logodds > 0)
    cfg = dataclasses.replace(base, unknown=config.UnknownConfig(rule="occupied", near=1.0))
    occ, _, _ = policy.planner_inputs(cfg, m, None, pos)
    centres = np.asarray(local_map.voxel_centres(base.map, m))
    far = np.hypot(centres[..., 0] - 0.05, centres[..., 1] + 0.02) > 1.0
    want = (logodds > 0) | (~observed & ~completed & far)
    np.testing.assert_array_equal(np.asarray(occ), want)
    assert (want & ~(logodds > 0)).any() and (~observed & ~completed & ~far).any()
    with pytest.raises(ValueError, match="UnknownConfig.rule"):
        config.UnknownConfig(rule="maybe")
