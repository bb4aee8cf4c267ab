"""Closed-loop OMEGA: sensor -> local map (+ predicted occupancy) -> replanning -> control + MJX physics, scored.

One jitted ``lax.scan`` over sensor ticks advances a batch of worlds (one :class:`~omega_jax.loop.state.WorldState`
per world, leading axis W). Each tick (``sensing.sensor_steps`` physics steps, 0.1 s by default, the LiDAR's 10 Hz):

1. sense: a scan, with the sensor's range noise and dropouts (``sensing.noise``); returns below
   ``sensing.ground_cut`` are the floor (height-based ground removal) and only clear free space; the robot-centred
   local map is re-centred and integrated;
2. perceive, every ``fusion.perception_every`` ticks when enabled: the whole cloud in the network's grid
   (:mod:`omega_jax.loop.perception`), predicted obstacles (with ``fusion.region`` "view" only those inside the
   sensor's field of view) fused by ``local_map.mark_predicted`` at once or, with
   ``latency.perception``, at the first tick after the network's latency (the map moved on meanwhile, and what
   the sensor observed meanwhile wins);
3. track the movers the scan saw (:mod:`omega_jax.loop.tracking`);
4. replan (:mod:`omega_jax.loop.replan`), every ``replan_every`` ticks and whenever the current trajectory is
   unsafe (:func:`omega_jax.loop.policy.trajectory_unsafe`): AGR-Planner or the ESDF baseline from the robot's state
   to a local target (:mod:`omega_jax.loop.policy`); a failed plan keeps the old trajectory, or holds the robot
   if the old one is unsafe;
5. ``sensing.sensor_steps`` steps of control and physics (:func:`omega_jax.sim.simulator.step`) tracking the
   trajectory;
6. scoring: success (within ``goal_radius`` of the goal), collision, numerical failure (non-finite physics) or
   timeout; a world with an outcome is frozen, so its energy, path length and air time stop there.

The per-world phases are vmapped, except the planner (see :mod:`omega_jax.loop.replan`). Schedules (perception,
periodic replanning) depend only on the batch's tick counter, so they are real branches; the time limit is per world
(each world's own tick, from the tick it started at), so :meth:`ClosedLoop.run_queue` can start worlds in
mid-run in the slots of finished ones, at ticks where the schedules' phase is every world's own.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import PartitionSpec

from omega_jax.geometry import raycast, sensor_noise, visibility
from omega_jax.loop import perception, replan, tracking
from omega_jax.loop.config import ORACLE_COMPLETIONS, LoopConfig
from omega_jax.loop.state import (COLLISION, NUMERICAL, RUNNING, SUCCESS, TIMEOUT, PendingPrediction, Trace,
                                  WorldState, init_world)
from omega_jax.mapping import local_map, tracker
from omega_jax.runtime import parallel
from omega_jax.sim import control, simulator, worlds

__all__ = ["airborne_height", "ClosedLoop", "schedule_period", "trial_metrics"]


def _sense(cfg: LoopConfig, s: simulator.Sim, ws: WorldState):
    """Scan (the LiDAR or the depth camera, with its noise) and map update of one world; returns the world and the
    cloud (world points (R, 3), hit (R,), classes (R,)) for perception and tracking."""
    pos, rot, _, _ = simulator.robot_pose(ws.sim.data)
    cloud = raycast.scan(cfg.sensing.sensor, simulator.scene(s, ws.sim), pos, rot)
    valid = None
    if cfg.sensing.noise.active:
        key, draw = jax.random.split(jax.random.wrap_key_data(ws.key))
        cloud, valid = sensor_noise.add_noise(cfg.sensing.noise, cfg.sensing.sensor, draw, cloud)
        ws = ws.replace(key=jax.random.key_data(key))
    world_pts = pos + cloud.points @ rot.T
    obstacle = cloud.hit & (world_pts[:, 2] >= cfg.sensing.ground_cut)
    dist = jnp.where(obstacle, cloud.dist, jnp.inf)
    m = local_map.recenter(cfg.map, ws.map, pos.at[2].set(0.0))
    # Tracked movers stay out of the map: mapped, a mover leaves a trail of occupied voxels that only rays
    # through them clear, and the planner sees its predicted path instead. The oracle knows which returns are
    # movers' from their class; the tracker claims the returns near its tracks (``mapping.tracker``).
    mark, tracks = None, ws.tracks
    if cfg.tracks_movers and cfg.movers.source == "tracker":
        sensor = pos + rot @ jnp.asarray(cfg.sensing.sensor.offset, pos.dtype)
        tracks, _, mark = tracker.track_scan(cfg.movers.tracker, cfg.map, ws.tracks, m, world_pts, cloud.hit, sensor,
                                             ws.sim.t)
    elif cfg.tracks_movers:
        mark = cloud.cls != worlds.CLASS_NAMES.index("mover")
    dirs = jnp.asarray(cfg.sensing.sensor.directions(), jnp.float32)
    m = local_map.integrate_cloud(cfg.map, m, pos, rot, cfg.sensing.sensor.offset, dirs, dist, mark, valid)
    return ws.replace(map=m, tracks=tracks), (world_pts, cloud.hit, cloud.cls)


def _yaw(data) -> jax.Array:
    _, rot, _, _ = simulator.robot_pose(data)
    return jnp.arctan2(rot[1, 0], rot[0, 0])


def airborne_height(cfg: LoopConfig) -> float:
    """Height (m) of the robot's centre above which it counts as airborne (the planner's ground judge)."""
    return cfg.sim.robot.wheel_radius + cfg.planner.ground_judge


def _perceive(cfg: LoopConfig, s: simulator.Sim, net: perception.Perception | None, net_state, ws: WorldState,
              cloud) -> WorldState:
    """The network on every world's cloud (one batch), or the oracle's true scene in the same grid
    (``fusion.completion`` "oracle"), or in the whole map around the robot ("oracle_map"), its obstacles fused into the maps of the worlds on the ground (of all of them with
    ``fusion.perceive_airborne``)."""
    wheel = cfg.sim.robot.wheel_radius
    pos = ws.sim.data.qpos[:, :3]
    yaw = jax.vmap(_yaw)(ws.sim.data)
    if cfg.fusion.completion in ORACLE_COMPLETIONS:
        grid = perception.ORACLE_GRID if cfg.fusion.completion == "oracle" else perception.MAP_ORACLE_GRID
        # Tracked movers stay out of the map (see _sense); otherwise the oracle's grid shows them where they are.
        mover = worlds.CLASS_NAMES.index("mover") if cfg.tracks_movers else None
        obstacle = jax.vmap(lambda st, x, y: perception.oracle_obstacles(grid, simulator.scene(s, st), x, y, wheel,
                                                                         mover))(ws.sim, pos, yaw)
        finite = jnp.ones(pos.shape[0], bool)
    else:
        grid = net.config
        inputs = jax.vmap(lambda p, h, c, x, y: perception.network_inputs(grid, p, h, c, x, y, wheel))(
            *cloud, pos, yaw)
        # Tracked movers stay out of the map (see _sense), so the voxels the network gives a moving class do too.
        obstacle, finite = perception.predict_obstacles(net, net_state, *inputs,
                                                        threshold=cfg.fusion.obstacle_threshold,
                                                        movers=not cfg.tracks_movers)
    pred, covered = jax.vmap(lambda m, o, x, y: perception.to_local_map(grid, cfg.map, m, o, x, y, wheel))(
        ws.map, obstacle, pos, yaw)
    if cfg.fusion.region == "view":
        view = jax.vmap(functools.partial(_in_view, cfg))(ws.map, ws.sim.data)
        pred, covered = pred & view, covered & view
    pred = _away_from_robot(cfg, ws.map, pred, pos)
    fuse = jnp.full(pos.shape[0], cfg.fusion.perceive_airborne) | (pos[:, 2] <= airborne_height(cfg))
    i32 = lambda x: x.astype(jnp.int32)  # noqa: E731
    if cfg.latency.perception > 0:  # the run enters the map later (_fuse_due); one run at a time per world
        busy = ws.pending_prediction.active
        fuse = fuse & ~busy
        run = PendingPrediction(pred, covered, ws.map.origin, fuse,
                                jnp.where(fuse, ws.sim.t + cfg.latency.perception, jnp.inf))
        pending = jax.tree.map(lambda old, new: jnp.where(busy.reshape((-1,) + (1,) * (new.ndim - 1)), old, new),
                               ws.pending_prediction, run)
        ws = ws.replace(pending_prediction=pending)
    else:
        ws = ws.replace(map=_fuse(cfg, ws.map, pred, covered, fuse))
    stats = ws.stats.replace(perceptions=ws.stats.perceptions + i32(fuse),
                             nan_perceptions=ws.stats.nan_perceptions + i32(fuse & ~finite))
    return ws.replace(stats=stats)


def _in_view(cfg: LoopConfig, m: local_map.LocalMap, data) -> jax.Array:
    """(X, Y, Z) bool: the voxels of one world's map whose centres lie inside its sensor's field of view and range
    (``geometry.visibility.in_view``) at the robot's pose in ``data``."""
    pos, rot, _, _ = simulator.robot_pose(data)
    sensor = pos + rot @ jnp.asarray(cfg.sensing.sensor.offset, pos.dtype)
    return visibility.in_view(cfg.sensing.sensor, (local_map.voxel_centres(cfg.map, m) - sensor) @ rot)


def _away_from_robot(cfg: LoopConfig, maps: local_map.LocalMap, pred: jax.Array, pos: jax.Array) -> jax.Array:
    """Predicted obstacles (W, X, Y, Z) of the maps without those within ``fusion.self_clear`` of the robots at
    ``pos`` (W, 3) m (it stands there)."""
    centres = jax.vmap(functools.partial(local_map.voxel_centres, cfg.map))(maps)
    return pred & (jnp.linalg.norm(centres - pos[:, None, None, None], axis=-1) > cfg.fusion.self_clear)


def _fuse(cfg: LoopConfig, maps: local_map.LocalMap, pred: jax.Array, covered: jax.Array,
          fuse: jax.Array) -> local_map.LocalMap:
    """The maps (leading axis W) with a completion's obstacles and coverage (W, X, Y, Z) fused where ``fuse`` (W,)."""
    new = jax.vmap(functools.partial(local_map.mark_predicted, cfg.map))(maps, pred, covered)
    return jax.tree.map(lambda a, b: jnp.where(fuse.reshape((-1,) + (1,) * (a.ndim - 1)), a, b), new, maps)


def _fuse_due(cfg: LoopConfig, ws: WorldState) -> WorldState:
    """Fuse the pending completion runs (``latency.perception``) whose time has come into the worlds' maps, moved
    to where the maps are now (the clock is float32, hence 0.1 ms of slack)."""
    p = ws.pending_prediction
    due = p.active & (p.due <= ws.sim.t + 1e-4)
    move = jax.vmap(lambda g, o, new: local_map.shift(cfg.map, g, o, new, False))
    pred = _away_from_robot(cfg, ws.map, move(p.obstacle, p.origin, ws.map.origin), ws.sim.data.qpos[:, :3])
    maps = _fuse(cfg, ws.map, pred, move(p.covered, p.origin, ws.map.origin), due & p.fuse)
    return ws.replace(map=maps, pending_prediction=p.replace(due=jnp.where(due, jnp.inf, p.due)))


def _physics(cfg: LoopConfig, s: simulator.Sim, ws: WorldState) -> WorldState:
    """``sensing.sensor_steps`` steps of control and physics of one world; accumulates its time in the air. A
    pending planner answer is tracked from the physics step at its t0 on, and then becomes the trajectory. With
    ``safety.wait_turn`` the trajectory's clock runs, on the ground, at the rate the ground controller lets its
    push through (``control.ground_heading``; ``plan_t0`` moves on by what the clock lost): the reference waits
    for a robot turning to face its way, and the plan checks (``trajectory_unsafe``, the next plan's start) read
    the waited clock."""
    airborne_z = airborne_height(cfg)

    def switch(spline, t0, pending_t0, t):
        """The trajectory in effect at t: the pending answer from its t0 on."""
        if ws.pending is None:
            return spline, t0, pending_t0
        due = t >= pending_t0
        spline = jax.tree.map(lambda a, b: jnp.where(due, a, b), ws.pending.spline, spline)
        return spline, jnp.where(due, pending_t0, t0), jnp.where(due, jnp.inf, pending_t0)

    def body(carry, _):
        state, air, waited, spline, t0, pending_t0 = carry
        spline, t0, pending_t0 = switch(spline, t0, pending_t0, state.t)
        ref = control.reference_at(spline, state.t - t0)
        if cfg.safety.wait_turn:
            heading = control.body_heading(control.quat_to_rot(state.data.qpos[3:7]))
            _, align = control.ground_heading(cfg.sim.control, ref, state.data.qpos[:3], heading)
            lost = jnp.where(ref.ground, 1.0 - align, 0.0) * cfg.sim.dt
            t0, waited = t0 + lost, waited + lost
        state = simulator.step(s, state, ref)
        air = air + jnp.where(state.data.qpos[2] > airborne_z, cfg.sim.dt, 0.0)
        return (state, air, waited, spline, t0, pending_t0), None

    pending_t0 = jnp.inf if ws.pending is None else ws.pending.t0
    carry = (ws.sim, ws.stats.air_time, ws.stats.waited, ws.spline, ws.plan_t0, pending_t0)
    (state, air, waited, spline, t0, pending_t0), _ = jax.lax.scan(body, carry, None,
                                                                  length=cfg.sensing.sensor_steps)
    # An answer due by the tick's end becomes the trajectory now, as the next tick's first step would take it.
    spline, t0, pending_t0 = switch(spline, t0, pending_t0, state.t)
    ws = ws.replace(sim=state, stats=ws.stats.replace(air_time=air, waited=waited), spline=spline, plan_t0=t0)
    if ws.pending is None:
        return ws
    return ws.replace(pending=ws.pending.replace(t0=pending_t0))


def _score(cfg: LoopConfig, before: WorldState, ws: WorldState, last: jax.Array) -> WorldState:
    """Path length and the outcome of one world after a tick (``last``: the time limit's tick); a world decided
    before the tick stays as it was."""
    pos, prev = ws.sim.data.qpos[:3], before.sim.data.qpos[:3]
    st = ws.sim
    reached = jnp.linalg.norm(pos - st.layout.goal) < cfg.goal_radius
    outcome = jnp.where(st.nan, NUMERICAL, jnp.where(st.collided, COLLISION, jnp.where(
        reached, SUCCESS, jnp.where(last, TIMEOUT, RUNNING))))
    path_length = ws.stats.path_length + jnp.linalg.norm(pos - prev)
    ws = ws.replace(stats=ws.stats.replace(path_length=path_length), outcome=outcome.astype(jnp.int32),
                    t_end=jnp.where(outcome != RUNNING, st.t, ws.t_end))
    decided = before.outcome != RUNNING
    return jax.tree.map(lambda old, new: jnp.where(decided, old, new), before, ws)


def _tick(cfg: LoopConfig, s: simulator.Sim, net, net_state, use_net, start: jax.Array, ws: WorldState,
          k: jax.Array):
    """One sensor tick of all worlds (leading axis W) at the batch's tick index k () int32; ``start`` (W,) int32:
    the tick each world started at (its own tick is ``k - start``, which the time limit counts; the schedules read
    k, the same phase for a world that started at a multiple of :func:`schedule_period`)."""
    before = ws
    ws, cloud = jax.vmap(lambda w: _sense(cfg, s, w))(ws)
    if net is not None or cfg.fusion.completion in ORACLE_COMPLETIONS:
        if ws.pending_prediction is not None:
            ws = jax.lax.cond(jnp.any(ws.pending_prediction.active), functools.partial(_fuse_due, cfg),
                              lambda w: w, ws)
        run = use_net & (k % cfg.fusion.perception_every == 0)
        ws = jax.lax.cond(run, lambda w: _perceive(cfg, s, net, net_state, w, cloud), lambda w: w, ws)
    periodic = k % cfg.replan_every == 0
    movers = None
    if cfg.tracks_movers and cfg.movers.source == "tracker":
        movers = jax.vmap(lambda tr, t: tracking.Movers(*tracker.predicted(cfg.movers.tracker, tr, t)))(
            ws.tracks, ws.sim.t)
    elif cfg.tracks_movers:
        state = jax.vmap(lambda lay, t: worlds.mover_state(cfg.sim.world, lay, t))(ws.sim.layout, ws.sim.t)
        sighting = jax.vmap(lambda p, v, *c: tracking.seen_movers(cfg, p[:, :2], v[:, :2], *c))(*state, *cloud)
        ws = ws.replace(tracks=jax.vmap(tracking.update_tracks)(ws.tracks, sighting, ws.sim.t))
        movers = jax.vmap(functools.partial(tracking.tracked_movers, cfg))(ws.tracks, ws.sim.t)
    motion = replan.Motion(ws.sim.data.qpos, ws.sim.data.qvel, ws.sim.t, ws.sim.layout.goal, movers)
    ws = replan.replan_worlds(cfg, ws.replace(sim=None), motion, periodic).replace(sim=ws.sim)
    ws = jax.vmap(lambda w: _physics(cfg, s, w))(ws)
    last = k - start + 1 >= cfg.num_ticks  # by the world's own tick: the float32 clock drifts over thousands of steps
    ws = jax.vmap(lambda b, w, la: _score(cfg, b, w, la))(before, ws, last)
    airborne = ws.sim.data.qpos[:, 2] > airborne_height(cfg)
    return ws, Trace(ws.sim.data.qpos[:, :3], ws.sim.data.qpos[:, 3:7], airborne, ws.outcome)


def schedule_period(cfg: LoopConfig) -> int:
    """Ticks after which the loop's schedules (periodic replanning, perception runs) repeat: a world started at a
    multiple of it in a running batch meets them at its own ticks, as if it had started with the batch."""
    return math.lcm(cfg.replan_every, cfg.fusion.perception_every)


class ClosedLoop:
    """The compiled loop of a :class:`LoopConfig` and an optional network (``perception.Perception``; ``None``
    builds a loop without perception, which compiles faster).

    mesh: split the worlds over these devices (:func:`omega_jax.runtime.parallel.make_mesh`); each device runs the
    per-world program on its worlds (``jax.shard_map``; worlds never read each other), so results are the
    one-device run's up to float32 rounding.
    """

    def __init__(self, config: LoopConfig, net: perception.Perception | None = None,
                 mesh: jax.sharding.Mesh | None = None):
        self.config = config
        self.net = net
        self.mesh = mesh
        self.sim = simulator.make_sim(config.sim)
        chunk = self._run_chunk
        # What the chunk reads besides the worlds: the shared model and the network's weights. The initial worlds
        # are committed where the chunk's outputs will be, so the second chunk reuses the first one's program.
        self._shared = ((self.sim.model, self.sim.data0), None if net is None else net.state)
        worlds_sharding = jax.sharding.SingleDeviceSharding(jax.devices()[0])
        if mesh is not None:
            self._shared = parallel.replicate(self._shared, mesh)
            worlds_sharding, worlds_axis, whole = parallel.leading(mesh), PartitionSpec(parallel.AXIS), PartitionSpec()
            # Traces have leading axes (ticks, W).
            chunk = parallel.shard_map(chunk, mesh, in_specs=(whole, worlds_axis, whole, whole, whole, worlds_axis),
                                       out_specs=(worlds_axis, PartitionSpec(None, parallel.AXIS)))
        self._worlds_sharding = worlds_sharding
        self._init = jax.jit(jax.vmap(lambda layout: init_world(config, self.sim, layout)),
                             out_shardings=worlds_sharding)
        # Slots where ``fresh`` (W,) holds take the new worlds' states (run_queue's refill).
        self._refill = jax.jit(lambda fresh, new, old: jax.tree.map(
            lambda a, b: jnp.where(fresh.reshape((-1,) + (1,) * (a.ndim - 1)), a, b), new, old),
            out_shardings=worlds_sharding)
        self._chunk = jax.jit(chunk)

    def _run_chunk(self, sim_arrays, ws: WorldState, k0: jax.Array, net_state, use_net: jax.Array,
                   start: jax.Array):
        cfg = self.config
        s = dataclasses.replace(self.sim, model=sim_arrays[0], data0=sim_arrays[1])
        body = functools.partial(_tick, cfg, s, self.net, net_state, use_net, start)
        return jax.lax.scan(body, ws, k0 + jnp.arange(cfg.batching.chunk_ticks, dtype=jnp.int32))

    def init(self, layouts: worlds.Layout) -> WorldState:
        """Initial states (leading axis W) of the worlds of ``layouts``."""
        return self._init(layouts)

    def chunk(self, ws: WorldState, k0: int, use_perception: bool = False,
              start=None) -> tuple[WorldState, Trace]:
        """``batching.chunk_ticks`` ticks from the batch's tick ``k0`` (jitted; the same program with and without
        perception). start: (W,) int the tick each world started at (default 0: all with the batch); a world
        times out at its own tick ``k - start`` = ``num_ticks - 1``."""
        if use_perception and self.net is None and self.config.fusion.completion not in ORACLE_COMPLETIONS:
            raise ValueError("use_perception=True needs a ClosedLoop built with a network (or the oracle completion)")
        if start is None:
            start = np.zeros(ws.outcome.shape[0], np.int32)
        start = jax.device_put(np.asarray(start, np.int32), self._worlds_sharding)
        sim_arrays, net_state = self._shared
        return self._chunk(sim_arrays, ws, jnp.asarray(k0, jnp.int32), net_state, jnp.asarray(use_perception),
                           start)

    def run(self, layouts: worlds.Layout, use_perception: bool = False, progress=None,
            on_chunk=None) -> tuple[WorldState, Trace]:
        """All worlds until every one has an outcome (at most the time limit), chunk by chunk.

        progress: optional callable(sim_seconds, wall_seconds) called after each chunk with the simulated time
        it advanced every world by and the wall time it took (the first chunk includes compilation). on_chunk:
        optional callable(before, after) of the world states (the first W worlds) around each chunk, e.g. to
        record planning problems. Returns the final states and the trace of every tick (numpy, leading axes
        ticks, W).
        """
        cfg = self.config
        num_worlds = layouts.start.shape[0]
        if self.mesh is not None:  # repeat the last world so the worlds split over the devices
            layouts = parallel.pad_leading(layouts, self.mesh.size)
        ws = self.init(layouts)
        traces = []
        for k0 in range(0, cfg.num_ticks, cfg.batching.chunk_ticks):
            start = time.perf_counter()
            before = ws
            ws, trace = self.chunk(ws, k0, use_perception)
            traces.append(jax.tree.map(np.asarray, trace))
            if progress is not None:
                progress(cfg.batching.chunk_ticks * cfg.tick_dt, time.perf_counter() - start)
            if on_chunk is not None:
                on_chunk(*(jax.tree.map(lambda a: a[:num_worlds], w) for w in (before, ws)))
            if not np.any(np.asarray(ws.outcome) == RUNNING):
                break
        ws = jax.tree.map(lambda a: a[:num_worlds], ws)
        return ws, jax.tree.map(lambda *xs: np.concatenate(xs)[:, :num_worlds], *traces)

    def run_queue(self, layouts: worlds.Layout, slots: int, use_perception: bool = False, progress=None,
                  on_chunk=None) -> tuple[WorldState, Trace]:
        """The N worlds of ``layouts`` through a batch of ``slots`` worlds: between chunks, the worlds with an
        outcome leave the batch and the next layouts (in order) start in their slots, so wall time follows the
        total work rather than the longest trial. Each world runs as in :meth:`run` (its own tick 0 at its start,
        its own time limit; worlds never read each other), so with as many slots as :meth:`run`'s batch has worlds
        (the same compiled program) its results are :meth:`run`'s bit for bit (against another batch size, up to
        XLA's rounding, which differs between programs).

        A world starts only at a batch tick that is a multiple of :func:`schedule_period` (every chunk boundary
        when ``batching.chunk_ticks`` is one of its multiples, as by default), so that the schedules read from the
        batch's tick meet it at its own ticks; a finished slot waits until then. ``slots`` is capped at N and, on
        a mesh, rounded up to a multiple of its devices (extra slots beyond N run copies of the last layout that
        count for nothing, though ``on_chunk`` sees them).

        progress: as :meth:`run`'s, per chunk of the batch (simulated seconds each slot advanced, wall seconds).
        on_chunk: callable(before, after) of the ``slots`` slots' states around each chunk (before: after the
        refill, so a new world's state is its initial one); a slot whose world finished and was not replaced
        holds that world, frozen. Returns the final states (numpy, leading axis N, the layouts' order) and the traces
        (numpy, leading axes ticks, N): world i's row t is its state after its own tick t, as :meth:`run`'s, over
        the chunks it ran (a multiple of ``batching.chunk_ticks`` ticks), then padded with its last row (a world
        with an outcome is frozen, so as :meth:`run`'s) to the longest world's.
        """
        cfg = self.config
        num_worlds = layouts.start.shape[0]
        if slots < 1:
            raise ValueError(f"slots must be >= 1, got {slots}")
        slots = min(slots, num_worlds)
        if self.mesh is not None:
            slots = -(-slots // self.mesh.size) * self.mesh.size
        period = schedule_period(cfg)
        # world[s]: the layout index slot s runs (-1: none, its state is a finished or filler world's).
        world = np.full(slots, -1)
        first = np.zeros(num_worlds, int)  # the chunk each world started in
        chunks_run = np.zeros(num_worlds, int)
        pick = np.minimum(np.arange(slots), num_worlds - 1)
        world[: min(slots, num_worlds)] = np.arange(min(slots, num_worlds))
        slot_of = np.minimum(np.arange(num_worlds), slots - 1)  # the slot each world runs in
        ws = self.init(jax.tree.map(lambda a: a[pick], layouts))
        begin = np.zeros(slots, np.int32)
        queue = min(slots, num_worlds)  # the next layout to start
        finals: list = [None] * num_worlds
        traces, c = [], 0
        while True:
            start = time.perf_counter()
            before = ws
            ws, trace = self.chunk(ws, c * cfg.batching.chunk_ticks, use_perception, begin)
            traces.append(jax.tree.map(np.asarray, trace))
            c += 1
            if progress is not None:
                progress(cfg.batching.chunk_ticks * cfg.tick_dt, time.perf_counter() - start)
            if on_chunk is not None:
                on_chunk(before, ws)
            done = (np.asarray(ws.outcome) != RUNNING) & (world >= 0)
            host = jax.tree.map(np.asarray, ws) if done.any() else None
            for s in np.flatnonzero(done):  # retire: the world's final state and its number of chunks
                finals[world[s]] = jax.tree.map(lambda a, s=s: a[s], host)
                chunks_run[world[s]] = c - first[world[s]]
                world[s] = -1
            if queue == num_worlds and np.all(world < 0):
                break
            k = c * cfg.batching.chunk_ticks
            free = np.flatnonzero(world < 0)
            if queue < num_worlds and len(free) and k % period == 0:
                fresh = np.zeros(slots, bool)
                pick = np.full(slots, queue)
                for s in free[: num_worlds - queue]:
                    world[s], first[queue], slot_of[queue], begin[s], fresh[s], pick[s] = queue, c, s, k, True, queue
                    queue += 1
                new = self.init(jax.tree.map(lambda a, p=pick: a[p], layouts))
                ws = self._refill(jax.device_put(fresh, self._worlds_sharding), new, ws)
        final = jax.tree.map(lambda *xs: np.stack(xs), *finals)
        ticks = cfg.batching.chunk_ticks
        length = ticks * int(chunks_run.max())

        def own(a, i):  # world i's rows (its own ticks) of one trace leaf, padded with its last row
            rows = np.concatenate([tr[:, slot_of[i]] for tr in a[first[i]: first[i] + chunks_run[i]]])
            return np.concatenate([rows, np.repeat(rows[-1:], length - len(rows), 0)])

        trace = jax.tree.map(lambda *a: np.stack([own(a, i) for i in range(num_worlds)], 1), *traces)
        return final, trace


def trial_metrics(ws: WorldState) -> dict[str, np.ndarray]:
    """Per-world results (W,) of final states: outcome (code), success, moving_time (s, NaN unless success),
    path_length (m), energy (J), air_time (s), waited (s), replans, plan_failures, guide_plans, escapes, nan_plans, unsafe, stops,
    perceptions, nan_perceptions, min_clearance (m), collided_with (the first collision's obstacle class,
    ``worlds.CLASS_NAMES``; 0: none), statuses (W, 6) planner calls per status code."""
    outcome = np.asarray(ws.outcome)
    success = outcome == SUCCESS
    out = {
        "outcome": outcome,
        "success": success,
        "moving_time": np.where(success, np.asarray(ws.t_end), np.nan),
        "path_length": np.asarray(ws.stats.path_length),
        "energy": np.asarray(ws.sim.energy),
        "air_time": np.asarray(ws.stats.air_time),
        "waited": np.asarray(ws.stats.waited),
        "min_clearance": np.asarray(ws.sim.min_clearance),
        "collided_with": np.asarray(ws.sim.collided_with),
    }
    for name in ("replans", "plan_failures", "guide_plans", "escapes", "nan_plans", "unsafe", "stops", "perceptions",
                 "nan_perceptions", "statuses"):
        out[name] = np.asarray(getattr(ws.stats, name))
    return out
