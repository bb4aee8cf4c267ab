"""The loop's mover tracking: sightings, coasting tracks, the planner's movers and their map sweep."""

import dataclasses

import jax.numpy as jnp
import numpy as np

from omega_jax.loop import config, tracking
from omega_jax.sim import simulator, worlds


def test_mover_sweep_is_the_swept_disc():
    """The planner's mover blocking equals a brute-force check of every column centre against the disc a seen
    mover sweeps in mover_horizon (sampled finely along its path); unseen movers block nothing."""
    cfg = config.LoopConfig(sim=simulator.SimConfig(world=worlds.world_config("dynamic")),
                              movers=config.MoverConfig(horizon=1.5))
    origin = jnp.array([-3.2, -3.2, 0.05])
    xy = jnp.array([[0.0, 0.0], [1.5, -2.0], [-2.0, 2.0]])
    vel = jnp.array([[0.8, 0.3], [0.0, 0.0], [1.0, 0.0]])
    movers = tracking.Movers(xy, vel, jnp.array([True, True, False]))
    got = np.asarray(tracking.mover_sweep(cfg, origin, movers))
    assert got.shape == config.MAP.shape and np.all(got == got[..., :1])
    res, (nx, ny, _) = config.MAP.resolution, config.MAP.shape
    ij = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij"), -1)
    centres = np.asarray(origin[:2]) + (ij + 0.5) * res
    path = np.asarray(xy[:2])[:, None] + np.linspace(0, 1, 2001)[None, :, None] * np.asarray(vel[:2])[:, None] * 1.5
    d = np.linalg.norm(centres[:, :, None, None] - path[None, None], axis=-1).min(axis=(2, 3))
    r = cfg.sim.world.mover_radius
    clear_cut = np.abs(d - r) > 1e-3  # away from the rim, where the sampled path's error could flip a cell
    np.testing.assert_array_equal(got[..., 0][clear_cut], (d <= r)[clear_cut])
    near_unseen = np.linalg.norm(centres - np.array([-2.0, 2.0]), axis=-1) < 0.5
    assert got[..., 0].sum() > 0 and not got[..., 0][near_unseen].any()


def test_seen_movers_needs_a_mover_return_on_it():
    cfg = config.LoopConfig(sim=simulator.SimConfig(world=worlds.world_config("dynamic")))
    mover, wall = worlds.CLASS_NAMES.index("mover"), worlds.CLASS_NAMES.index("wall")
    xy = jnp.array([[2.0, 0.0], [0.0, 3.0], [-2.0, 0.0]])
    points = jnp.array([[1.7, 0.0, 0.5], [0.0, 2.7, 0.5], [-1.7, 0.0, 0.5], [-1.0, 0.0, 0.5]])
    hit = jnp.array([True, True, False, True])
    cls = jnp.array([mover, wall, mover, mover])  # a wall return, a missed ray, a mover return 1 m off
    got = tracking.seen_movers(cfg, xy, jnp.zeros_like(xy), points, hit, cls)
    np.testing.assert_array_equal(np.asarray(got.seen), [True, False, False])
    # The all-seeing oracle sees every mover, with or without a return on it, and keeps their states.
    everything = dataclasses.replace(cfg, movers=config.MoverConfig(source="oracle_all"))
    vel = jnp.array([[0.5, 0.0], [0.0, -0.2], [0.1, 0.1]])
    got = tracking.seen_movers(everything, xy, vel, points, jnp.zeros_like(hit), cls)
    np.testing.assert_array_equal(np.asarray(got.seen), [True, True, True])
    np.testing.assert_array_equal(np.asarray(got.vel), np.asarray(vel))


def test_tracks_coast_out_of_sight_for_track_memory():
    """A mover seen at t = 0 and then lost is reported where its last velocity takes it while younger than
    track_memory, and dropped after; a new sighting replaces the track; a never-seen mover is not reported."""
    cfg = config.LoopConfig(sim=simulator.SimConfig(world=worlds.world_config("dynamic")),
                                 movers=config.MoverConfig(memory=1.0))
    xy, vel = np.array([[1.0, 2.0], [5.0, 5.0]], np.float32), np.array([[0.5, -0.25], [1.0, 0.0]], np.float32)
    tracks = tracking.no_tracks(2)
    tracks = tracking.update_tracks(tracks, tracking.Movers(xy, vel, jnp.array([True, False])), 0.0)
    unseen = tracking.Movers(xy + 9.0, vel, jnp.array([False, False]))  # the truth, which the tracker does not see
    for t, reported in ((0.0, True), (0.6, True), (1.0, True), (1.3, False)):
        tracks_t = tracking.update_tracks(tracks, unseen, t)
        got = tracking.tracked_movers(cfg, tracks_t, jnp.float32(t))
        np.testing.assert_array_equal(np.asarray(got.seen), [reported, False])
        if reported:
            np.testing.assert_allclose(np.asarray(got.xy[0]), xy[0] + vel[0] * t, atol=1e-6)
        assert np.all(np.isfinite(np.asarray(got.xy)))
    again = tracking.update_tracks(tracks, tracking.Movers(xy - 1.0, -vel, jnp.array([True, False])), 2.0)
    got = tracking.tracked_movers(cfg, again, jnp.float32(2.0))
    np.testing.assert_allclose(np.asarray(got.xy[0]), xy[0] - 1.0)
    assert bool(got.seen[0])
    memoryless = tracking.tracked_movers(dataclasses.replace(cfg, movers=config.MoverConfig(memory=0.0)), tracks, jnp.float32(0.1))
    assert not np.any(np.asarray(memoryless.seen))


def test_give_way_cuts_the_radius_of_a_mover_the_robot_is_within():
    """With give_way, a mover's radius is at most its distance less 0.05 m and less what it closes in give_way
    seconds, never below the contact distance: cut for near or fast-closing movers, full for far ones."""
    cfg = config.LoopConfig(sim=simulator.SimConfig(world=worlds.world_config("dynamic")),
                                 movers=config.MoverConfig(give_way=0.5))
    full = cfg.sim.world.mover_radius + cfg.planner.robot_radius + cfg.movers.clearance
    contact = cfg.sim.world.mover_radius + cfg.sim.robot.hull_radius
    pos = jnp.array([0.0, 0.0, 0.1])
    xy = np.array([[0.8, 0.0], [0.0, -0.75], [-0.6, 0.0], [3.0, 0.0]])
    vel = np.array([[-0.2, 0.3], [0.0, -1.0], [1.0, 0.0], [-1.0, 0.0]])  # closing 0.2, receding, closing 1.0, far
    got = tracking.planner_movers(cfg, tracking.Movers(jnp.asarray(xy), jnp.asarray(vel), jnp.ones(4, bool)), pos)
    order = np.argsort(np.linalg.norm(xy, axis=1))
    dist = np.linalg.norm(xy, axis=1)
    closing = np.maximum(-np.sum(vel * xy / dist[:, None], axis=1), 0.0)
    want = np.minimum(full, np.maximum(dist - 0.05 - closing * cfg.movers.give_way, contact))
    np.testing.assert_allclose(np.asarray(got[:4, 4]), want[order], rtol=1e-6)
    np.testing.assert_allclose(want, [0.8 - 0.05 - 0.1, 0.7, contact, full], rtol=1e-6)
    off = tracking.planner_movers(dataclasses.replace(cfg, movers=config.MoverConfig(give_way=0.0)),
                                     tracking.Movers(jnp.asarray(xy), jnp.asarray(vel), jnp.ones(4, bool)), pos)
    np.testing.assert_allclose(np.asarray(off[:4, 4]), full)
