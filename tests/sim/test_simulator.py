"""Closed-loop physics in the toy world: hover, ground driving, take-off/flight/landing, energy, movers, NaN isolation,
per-world layouts, and the kinematic mode. One compiled rollout per mode serves all tests of this module."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from omega_jax.sim import control, simulator, worlds
from omega_jax.sim.robot import GRAVITY

DT_KNOT = 1.2
STEPS = 2400  # 12 s at 5 ms: 8 spline segments (9.6 s) and 2.4 s of holding the end point
CFG = simulator.SimConfig(world=worlds.world_config("toy"))
HOVER, GROUND, HYBRID, BRAKE, TURN = 0, 1, 2, 3, 4
BRAKE_SPEED = 1.2  # m/s: the BRAKE world starts rolling forward at this speed and is told to stop where it is


def _spline(points):
    """Spline through ``points`` (7, 3); a segment flies iff any of its control points is above the wheels."""
    ctrl = np.concatenate([points[:1], points[:1], points, points[-1:], points[-1:]])
    air = np.array([np.any(ctrl[i : i + 4, 2] > CFG.robot.wheel_radius + 1e-3) for i in range(len(ctrl) - 3)])
    return control.spline_through(points, DT_KNOT, ~air)


def _tasks(starts, headings):
    """Hover at 1 m, an S-curve on the ground, drive / take off / fly / land / drive, hold still, and drive at
    right angles to the initial heading (3, unit, per world), from each start."""
    h, g, y = np.array([0, 0, 0.9]), np.array([1.0, 0, 0]), np.array([0, 1.0, 0])
    hover = [starts[0] + [0, 0, 0.9]] * 7
    ground = [starts[1] + k * g + s * 0.4 * y for k, s in zip(range(7), [0, 1, -1, 1, 0, 0, 0])]
    hybrid = [starts[2] + k * 0.85 * g + f * h for k, f in zip(range(7), [0, 0, 1, 1, 1, 0, 0])]
    hold = [starts[3]] * 7
    left = np.array([-headings[TURN][1], headings[TURN][0], 0.0])
    turn = [starts[TURN] + min(k, 4) * 1.5 * left for k in range(7)]
    splines = [_spline(np.array(p, np.float32)) for p in (hover, ground, hybrid, hold, turn)]
    return jax.tree.map(lambda *xs: jnp.stack(xs), *splines)


@pytest.fixture(scope="module")
def world():
    s = simulator.make_sim(CFG)
    layouts = simulator.sample_layouts(s, jax.random.key(0), 5)
    states = jax.vmap(lambda lay: simulator.reset(s, lay))(layouts)
    # Every world starts facing its goal. The hover world starts in the air, at its reference; the brake world
    # rolls along its heading.
    headings = np.array(layouts.goal - layouts.start)
    headings[:, 2] = 0.0
    headings /= np.linalg.norm(headings, axis=1, keepdims=True)
    qvel = states.data.qvel.at[BRAKE, :3].set(BRAKE_SPEED * headings[BRAKE])
    states = states.replace(data=states.data.replace(qpos=states.data.qpos.at[HOVER, 2].add(0.9), qvel=qvel))
    splines = _tasks(np.asarray(layouts.start), headings)
    run = jax.jit(jax.vmap(lambda st, sp: simulator.rollout(s, st, sp, STEPS)))
    final, trace = run(states, splines)
    return s, layouts, states, splines, run, final, jax.tree.map(np.asarray, trace)


def _err(trace, w):
    return np.linalg.norm(trace.pos[w] - trace.ref_pos[w], axis=-1)


def test_hover_thrust_balances_weight(world):
    s, _, _, _, _, final, trace = world
    last = slice(STEPS - 400, STEPS)
    total = trace.thrust[HOVER, last].sum(-1)
    np.testing.assert_allclose(total.mean(), CFG.robot.mass * GRAVITY, rtol=1e-3)
    assert _err(trace, HOVER).max() < 0.02
    assert np.abs(np.asarray(final.data.qvel[HOVER])).max() < 1e-2


def test_ground_path_is_driven_with_bounded_error(world):
    _, _, _, _, _, _, trace = world
    err = _err(trace, GROUND)
    z = trace.pos[GROUND, :, 2]
    assert np.all(np.abs(z - CFG.robot.wheel_radius) < 0.01)  # stays on its wheels
    assert err.mean() < 0.1 and err.max() < 0.25, (err.mean(), err.max())
    assert err[-1] < 0.1


def test_ground_stop_brakes_and_returns_without_turning_around(world):
    """Told to hold while rolling, the robot brakes by leaning its thrust back (the wheels roll both ways) and
    returns to the point: its heading stays put and it never runs away (a U-turn demand used to flip the
    geometric controller's tilt error and accelerate the robot away from the hold point)."""
    _, layouts, states, _, _, final, trace = world
    err = _err(trace, BRAKE)
    assert err.max() < 0.6, err.max()
    assert err[-1] < 0.1 and np.linalg.norm(np.asarray(final.data.qvel[BRAKE, :3])) < 0.05
    assert np.all(np.abs(trace.pos[BRAKE, :, 2] - CFG.robot.wheel_radius) < 0.01)
    yaw = lambda q: np.arctan2(2 * (q[0] * q[3] + q[1] * q[2]), 1 - 2 * (q[2] ** 2 + q[3] ** 2))  # noqa: E731
    turn = np.mod(yaw(np.asarray(final.data.qpos[BRAKE, 3:7])) - yaw(np.asarray(states.data.qpos[BRAKE, 3:7])) + np.pi, 2 * np.pi) - np.pi
    assert abs(turn) < 0.2, turn


def test_ground_turn_from_rest_keeps_to_the_path(world):
    """From rest, a path at right angles to the heading: the wheels roll only along the heading, so the robot
    turns on the spot before it pushes (pushing while it turned, it left the path sideways by 0.26 m)."""
    _, layouts, _, splines, _, _, trace = world
    left = np.array(splines.ctrl[TURN, -1] - layouts.start[TURN])
    left /= np.linalg.norm(left)
    rel = trace.pos[TURN, :, :2] - np.asarray(layouts.start[TURN, :2])
    sideways = rel @ np.array([left[1], -left[0]])
    assert np.abs(sideways).max() < 0.08, np.abs(sideways).max()
    assert np.all(rel @ left[:2] > -0.05)  # never backs away from the path's direction either
    assert _err(trace, TURN)[-1] < 0.1


def test_take_off_flight_and_landing(world):
    _, _, _, splines, _, _, trace = world
    z = trace.pos[HYBRID, :, 2]
    err = _err(trace, HYBRID)
    t = np.arange(1, STEPS + 1) * CFG.dt
    modes = jax.vmap(lambda tt: control.reference_at(jax.tree.map(lambda a: a[HYBRID], splines), tt).ground)(jnp.asarray(t))
    flying = ~np.asarray(modes)
    assert flying.any() and (~flying).any()
    assert z.max() > 0.8  # took off and climbed
    assert err[flying].max() < 0.3 and err[flying].mean() < 0.15
    end = t > 9.6 + 1.0
    assert np.all(np.abs(z[end] - CFG.robot.wheel_radius) < 0.01)  # landed on its wheels
    assert err[-1] < 0.1


def test_driving_costs_about_a_fifth_of_hovering(world):
    _, _, _, _, _, _, trace = world
    hover = trace.power[HOVER].mean()
    drive = trace.power[GROUND, 400:1900].mean()  # while moving, after the start-up transient
    assert 240 < hover < 270
    assert 0.12 < drive / hover < 0.3, (drive, hover)


def test_energy_is_the_integral_of_power(world):
    _, _, _, _, _, final, trace = world
    np.testing.assert_allclose(np.asarray(final.energy), trace.power.sum(1) * CFG.dt, rtol=1e-4)


def test_movers_follow_their_trajectories(world):
    s, layouts, _, _, _, final, _ = world
    t = float(final.t[0])
    for w in range(layouts.start.shape[0]):
        lay = jax.tree.map(lambda a: a[w], layouts)
        expected = np.asarray(worlds.mover_state(CFG.world, lay, jnp.asarray(t))[0])
        np.testing.assert_allclose(final.data.mocap_pos[w], expected, atol=1e-5)
        np.testing.assert_allclose(final.data.geom_xpos[w][s.tables.mover_geoms], expected, atol=1e-5)
    # They moved, each at its own constant speed.
    assert np.all(np.abs(final.data.mocap_pos[:, :, :2] - layouts.mover_xy0).max(-1) > 0.1)


def test_mover_velocity_is_the_derivative_of_position():
    lay = worlds.sample_layout(jax.random.key(5), CFG.world, CFG.robot)
    ts = jnp.linspace(0.0, 30.0, 3001)
    pos, vel = jax.jit(jax.vmap(lambda t: worlds.mover_state(CFG.world, lay, t)))(ts)
    fd = np.diff(np.asarray(pos), axis=0) / float(ts[1] - ts[0])
    smooth = np.all(np.sign(np.asarray(vel[1:])) == np.sign(np.asarray(vel[:-1])), axis=-1)  # no bounce in between
    np.testing.assert_allclose(fd[smooth], np.asarray(vel[1:])[smooth], atol=1e-3)
    half = np.asarray(CFG.world.half_extent) - CFG.world.mover_radius
    assert np.all(np.abs(np.asarray(pos)[..., :2]) <= half + 1e-5)
    speed = np.broadcast_to(np.linalg.norm(lay.mover_vel, axis=-1), (len(ts), lay.mover_vel.shape[0]))
    np.testing.assert_allclose(np.linalg.norm(vel[..., :2], axis=-1), speed, rtol=1e-5)


def test_per_world_layouts_differ_in_the_batched_model(world):
    s, layouts, states, _, _, _, _ = world
    walls = np.asarray(states.data.geom_xpos)[:, s.tables.wall_geoms, :2]
    np.testing.assert_allclose(walls, layouts.wall_xy, atol=1e-5)
    assert np.abs(walls[0] - walls[1]).min() > 1e-3 and np.abs(walls[1] - walls[2]).min() > 1e-3
    ring_body = s.tables.ring_bodies[0]
    rings = np.asarray(states.data.xpos)[:, ring_body]
    np.testing.assert_allclose(rings, layouts.ring_pos[:, 0], atol=1e-5)
    again = simulator.sample_layouts(s, jax.random.key(0), layouts.start.shape[0])
    assert jax.tree.all(jax.tree.map(lambda a, b: bool(jnp.all(a == b)), layouts, again))  # deterministic per seed


def test_nan_in_one_world_is_flagged_and_does_not_spread(world):
    _, _, states, splines, run, final, trace = world
    poisoned = states.replace(data=states.data.replace(qvel=states.data.qvel.at[HYBRID, 0].set(jnp.nan)))
    final_p, trace_p = run(poisoned, splines)
    assert list(np.asarray(final_p.nan)) == [w == HYBRID for w in range(final_p.nan.shape[0])]
    assert not np.asarray(final.nan).any()
    for w in (HOVER, GROUND, BRAKE, TURN):
        np.testing.assert_array_equal(np.asarray(trace_p.pos[w]), trace.pos[w])
    assert np.all(np.isfinite(np.asarray(final_p.data.qpos)))  # the bad world is frozen at finite state
    np.testing.assert_array_equal(np.asarray(final_p.data.qpos[HYBRID]), np.asarray(poisoned.data.qpos[HYBRID]))
    assert float(final_p.energy[HYBRID]) == 0.0


@pytest.fixture(scope="module")
def kinematic():
    s = simulator.make_sim(dataclasses.replace(CFG, mode="kinematic"))
    layouts = simulator.sample_layouts(s, jax.random.key(1), 3)
    lay0 = jax.tree.map(lambda a: a[0], layouts)
    start = np.asarray(layouts.start)
    wall = np.asarray(lay0.wall_xy[0])
    # World 0 drives into its first wall; world 1 stays at its start; world 2 hovers at 1 m.
    into_wall = np.linspace(start[0], [wall[0], wall[1], start[0, 2]], 7)
    stay = np.repeat(start[1:2], 7, 0)
    hover = np.repeat(start[2:3] + [0, 0, 0.9], 7, 0)
    splines = jax.tree.map(lambda *xs: jnp.stack(xs), *[_spline(p.astype(np.float32)) for p in (into_wall, stay, hover)])
    states = jax.vmap(lambda lay: simulator.reset(s, lay))(layouts)
    run = jax.jit(jax.vmap(lambda st, sp: simulator.rollout(s, st, sp, 2000)))
    final, trace = run(states, splines)
    return s, final, jax.tree.map(np.asarray, trace)


def test_kinematic_mode_follows_the_reference_exactly(kinematic):
    _, _, trace = kinematic
    np.testing.assert_allclose(trace.pos, trace.ref_pos, atol=1e-5)


def test_collision_ends_in_failure_flag(kinematic):
    _, final, trace = kinematic
    assert bool(final.collided[0]) and float(final.min_clearance[0]) < 0
    assert not bool(final.collided[1]) and float(final.min_clearance[1]) > 0
    assert trace.clearance[0].min() < 0 < trace.clearance[0, 0]
    # The first collision's obstacle class: world 0's wall; none for world 1.
    assert int(final.collided_with[0]) == worlds.CLASS_NAMES.index("wall") and int(final.collided_with[1]) == 0


def test_kinematic_energy_uses_the_same_power_model(kinematic):
    s, final, trace = kinematic
    from omega_jax.sim import rotor_power

    hover = float(rotor_power.power(CFG.energy, jnp.full(4, CFG.robot.mass * GRAVITY / 4)))
    np.testing.assert_allclose(trace.power[2], hover, rtol=1e-5)
    idle = float(rotor_power.power(CFG.energy, jnp.full(4, CFG.control.min_lift * CFG.robot.mass * GRAVITY / 4)))
    np.testing.assert_allclose(trace.power[1], idle, rtol=1e-5)


def test_mjx_world_poses_match_c_mujoco(world):
    import copy

    import mujoco

    s, layouts, states, _, _, _, _ = world
    m = copy.copy(s.mj_model)  # layout_into_mujoco writes into the model
    d = mujoco.MjData(m)
    ids = np.concatenate(list(s.tables.scene_geoms.values()))
    for w in range(3):
        worlds.layout_into_mujoco(m, d, s.tables, CFG.world, jax.tree.map(lambda a: a[w], layouts), t=0.0)
        np.testing.assert_allclose(np.asarray(states.data.geom_xpos[w])[ids], d.geom_xpos[ids], atol=1e-5)
        np.testing.assert_allclose(np.asarray(states.data.geom_xmat[w]).reshape(-1, 9)[ids], d.geom_xmat[ids], atol=1e-5)
