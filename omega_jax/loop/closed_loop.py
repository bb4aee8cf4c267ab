"""Closed-loop OMEGA: LiDAR -> local map (+ predicted occupancy) -> replanning -> control + MJX physics, scored.

One jitted ``lax.scan`` over sensor ticks advances a batch of worlds (one :class:`WorldState` per world, leading
axis W). Each tick (``sensor_steps`` physics steps, 0.1 s by default, the LiDAR's 10 Hz):

1. sense: LiDAR scan; returns below ``ground_cut`` are the floor (height-based ground removal) and only clear
   free space; the robot-centred local map is re-centred and integrated;
2. perceive, every ``perception_every`` ticks when enabled: the whole cloud in the network's grid
   (:mod:`omega_jax.loop.perception`), predicted obstacles fused by ``local_map.mark_predicted``;
3. replan, every ``replan_every`` ticks and whenever the next ``safety_time`` seconds of the current trajectory
   cross the inflated map (or its next ``mover_safety_time`` seconds a mover's prediction): AGR-Planner or the
   ESDF baseline from the robot's state to a local target ``horizon`` metres toward the goal (moved to a free
   spot when that is occupied); a robot inside the inflated map (it may graze the inflation while tracking)
   plans from the nearest free point instead; a failed plan keeps the old trajectory, or stops the robot if the
   old one is unsafe (where it is, or at the free point it planned from); movers the scan saw are tracked: they
   stay out of the local map (step 1), block the planner's map along their next ``mover_horizon`` seconds of
   constant-velocity motion, and the planner's back end, the safety check and the choice of the local target
   keep clear of their predicted positions in time, ``mover_clearance`` beyond the collision radius;
4. ``sensor_steps`` steps of control and physics (:func:`omega_jax.sim.simulator.step`) tracking the trajectory;
5. scoring: success (within ``goal_radius`` of the goal), collision, numerical failure (non-finite physics) or
   timeout; a world with an outcome is frozen, so its energy, path length and air time stop there.

Batching: the per-world phases are vmapped, except the planner, which runs through ``lax.map`` with
``plan_batch`` worlds at a time (1 = one world after another: under vmap every ``while_loop`` of the planner runs
until its slowest lane and both sides of every ``cond`` execute, which makes batches slower than single plans on a
CPU; on a GPU pass the batch size). Inside ``lax.map`` a world that needs no replan skips the planner entirely.
With ``plan_pool`` the tick's planner calls go instead through the batched planner's lane pools, which run only
the worlds that replan, each lane taking the next plan as its last one ends.
Schedules (perception, periodic replanning) depend only on the tick counter, so they are real branches.

The planner sees the local map with its z origin set so that the centre of its layer 0 is the wheels' driving
height (``inflated_map`` convention): with the map floor at z = 0 and 0.1 m voxels that shifts the voxel contents
up by 0.05 m, well inside the robot-radius inflation.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import PartitionSpec

from omega_jax.geometry import raycast
from omega_jax.loop import perception
from omega_jax.mapping import local_map
from omega_jax.planning import bspline_optimizer, inflated_map, kinodynamic_astar, planner, planner_esdf
from omega_jax.planning.movers import dynamic_hits, least_gaps
from omega_jax.runtime import parallel
from omega_jax.sim import control, robot, simulator, worlds

__all__ = ["OUTCOMES", "RUNNING", "SUCCESS", "COLLISION", "TIMEOUT", "NUMERICAL", "PLANNERS", "BATCH_PLANNERS",
           "LIDAR", "MAP", "PLANNER", "LoopConfig", "PlanProblem", "Movers", "Tracks", "WorldState", "Trace",
           "hold_spline", "spline_from_plan", "spline_from_guide", "spline_clear", "init_world", "planner_grid",
           "local_target", "target_velocity", "escape_start", "evade_point", "hold_point", "trajectory_unsafe",
           "seen_movers", "no_tracks", "update_tracks", "tracked_movers", "planner_movers", "mover_sweep",
           "planner_inputs", "airborne_height", "ClosedLoop", "trial_metrics", "planning_latency"]

OUTCOMES = ("running", "success", "collision", "timeout", "numerical")
RUNNING, SUCCESS, COLLISION, TIMEOUT, NUMERICAL = range(len(OUTCOMES))
PLANNERS = {"agr": planner.plan, "esdf": planner_esdf.plan_esdf}
BATCH_PLANNERS = {"agr": planner.plan_batch, "esdf": planner_esdf.plan_esdf_batch}

# 360-degree LiDAR of the loop, mounted where the export's sensor sits (perception's training data).
LIDAR = raycast.Lidar(n_azimuth=180, n_elevation=16, elevation_deg=(-15.0, 15.0), max_range=10.0,
                      offset=robot.LIDAR_OFFSET)
# 6.4 x 6.4 x 3.2 m around the robot at 0.1 m, floor at z = 0: high enough to fly over the 2 m walls. Each
# network run replaces the last one's predicted voxels (replace_predictions; AGRNav's node keeps every address it
# was sent): kept, the occasional false blob of every run piles up and closes routes.
MAP = local_map.MapConfig(shape=(64, 64, 32), resolution=0.1, z_min=0.0, max_range=5.0, replace_predictions=True)
# Inflation (robot_radius, m): the hull sphere (0.25 m) plus 0.1 m for tracking error (about 0.1 m on the ground);
# with the hull alone, tracked paths grazed obstacles. 4 voxels of 0.1 m. init_from_guide: the back end starts from
# the kinodynamic search's path (Fast-Planner's initialisation) instead of EGO's obstacle-blind minimum-jerk curve,
# which in the local map, inflated this much, rarely converged. check_fraction: as in EGO-Planner's receding
# horizon, only the nearer 2/3 of a plan must be clear; the loop replans before the rest. kappa_max 100 1/m (a 1 cm
# radius) is no ground curvature limit in effect: the robot yaws on the spot, and the standalone planner's 1 1/m
# made the back end swing wide loops around the search path's corners into the walls. mover_time 0 s: the search
# ignores the movers (the back end and the safety check still test them in time); testing them in the search too
# did not raise the loop's success rate.
PLANNER = planner.PlannerConfig(robot_radius=0.35, max_inflation_voxels=4, init_from_guide=True, kappa_max=100.0,
                                astar=kinodynamic_astar.KinoAstarConfig(mover_time=0.0),
                                solver=bspline_optimizer.OptimizerConfig(check_fraction=2.0 / 3.0))


@dataclasses.dataclass(frozen=True)
class LoopConfig:
    """Everything static about a closed-loop run (hashable). Times in s, lengths in m, speeds in m/s.

    sim: the simulator's config (world kind, robot, physics step ``sim.dt`` in s, dynamic or kinematic mode).
    lidar / map / planner: the robot's LiDAR (:data:`LIDAR`), local map (:data:`MAP`), planner config
    (:data:`PLANNER`, read by both planner kinds). planner_kind: a key of :data:`PLANNERS` ("agr" or "esdf").
    sensor_steps: physics steps per tick (the LiDAR period: 20 x 5 ms = 0.1 s by default).
    perception_every: ticks between network runs. replan_every: ticks between periodic replans (0.5 s by default).
    horizon: m, how far toward the goal the local target lies (plus the planner's robot radius, it must stay
    inside the local map's half extent). goal_radius: m, success is the robot within this of the goal.
    time_limit: s, a trial still running then is a timeout.
    safety_time / mover_safety_time: s, how far ahead the current trajectory is checked against the inflated
    map / the predicted movers (2 s for movers: they close in at up to 1 m/s; a longer map check lowered the
    `static` success rate). safety_samples: samples per check.
    ground_cut: m, returns below this height are the floor (they only clear free space).
    self_clear: m, predicted voxels closer than this to the robot are dropped (the robot stands there, and a
    prediction on it would block every plan's start; 0.9 m covers the 4-voxel inflation cube's diagonal).
    perceive_airborne: fuse the network's predictions from scans taken in the air too. Off (default), a flying
    robot's map keeps the last ground run's: the network is trained on ground-level scans only, and from the
    air, with no floor returns near it, it predicts obstacles in the blind space under the robot, which no beam
    ever clears (a robot over the goal then hovers until the time limit).
    obstacle_threshold: a voxel is a predicted obstacle when the network's softmax mass on the obstacle classes
    reaches this (None: when its arg-max class is one).
    target_clearance: m of free space a local target (other than the goal itself) needs around it.
    target_mover_time: s; with predicted movers, a local target also needs no mover within target_clearance for
    this long (0: movers are not considered).
    target_speed: m/s, the plan's speed at a local target short of the goal (:func:`target_velocity`). 0
    (default): every plan ends at rest; the robot already reaches v_max between 0.5 s replans, and a nonzero
    target speed lowered the `static` success rate.
    escape_radius: m; a robot inside the inflated map plans, at rest, from the nearest free point up to this far
    (0: never; the planner then reports START_IN_OBSTACLE, and the robot stays until the map changes).
    track_movers: track the movers the LiDAR saw this tick (off: movers are only what the map holds). The
    simulator's mover states stand in for a tracker: a mover counts as seen when a return of the mover class
    lies on it, and is then known exactly (position, velocity), as a perfect track would be. Returns on
    tracked movers clear their rays without marking the map (no trails of stale voxels), and the network's
    voxels of moving classes (``perception.MOVER_CLASSES``) are not fused.
    track_memory: s; a tracked mover out of sight stays tracked this long, coasting at the velocity it was last
    seen with (a tracker's prediction; 0: only the movers seen this tick).
    mover_horizon: s; each tracked mover blocks the planner's map (and the safety check) along the disc it
    sweeps in this time at its current velocity (0: its disc now).
    predict_movers: the planner's back end and the safety check also test the tracked movers in time, at their
    constant-velocity predictions (``planner.plan``'s ``movers``).
    max_movers: how many seen movers (the nearest to the robot) the planner and the checks get as predictions
    (each costs the back end a term per control point and the checks a test per sample).
    mover_clearance: m added to the planner's mover collision radius (the mover's plus the robot radius).
    evade_time: s; with predicted movers, a robot whose plan failed holds at the nearby free point that keeps
    farthest from them over this time (:func:`evade_point`), not where it stands (0: where it stands).
    evade_height: m above the driving height; a robot on its wheels whose evade point lies away from it takes
    off and hovers this high over that point (:func:`hold_point`): in the air it can move off at once in any
    direction, on its wheels it must turn first. 0 (default): it holds on its wheels; hovering traded
    collisions for timeouts without raising success beyond the run-to-run spread, and cost energy.
    give_way: s; each planner mover's collision radius is at most its current distance less 0.05 m and less
    what it closes on the robot in this time (never below the mover's and the hull's radii together), so that
    from inside the radius, or beside a fast mover, plans that move away are valid (0: off; every plan from
    inside the radius fails its mover check at its first sample).
    movers_in_map: with predicted movers, also block the planner's map with them (:func:`mover_sweep`); off,
    only the predictions represent them (a mover's disc in the map stands still for the planner and puts a
    robot beside it inside the inflated map). Without predictions the movers are always in the map.
    unseen_drop: m; a local target (other than the goal) more than this far below the robot must lie in a voxel
    the LiDAR has observed or a network run's grid covered (``local_map.known``): flying above the walls, the
    robot sees nothing below its lowest beam (15 degrees down), and a plan down into unseen space lands on
    whatever is there (inf: off).
    guide_fallback: when the back end fails but the kinodynamic search reached the target, track the search's
    path instead if it is clear of the inflated map (counted in ``guide_plans``). Off: the planner as published.
    plan_batch: worlds per planner call inside the loop (1: one at a time, fastest on a CPU; 0: all worlds in
    one vmap).
    plan_pool: when > 0, a tick's planner calls run through the batched planner (``planner.plan_batch``) with
    pools of this many lanes instead (``plan_batch`` is then unused): only the worlds that replan are searched
    and optimised, and a lane whose plan ended takes the next, so a tick costs about the mean plan, not the
    slowest (for GPUs; on a CPU one plan after another is faster). With a pool as wide as the worlds, plans
    equal the ``plan_batch`` 0 vmap's up to XLA's last-bit rounding, which differs between the programs.
    chunk_ticks: ticks per jitted call (the progress granularity).
    """

    sim: simulator.SimConfig = simulator.SimConfig(world=worlds.world_config("toy"))
    lidar: raycast.Lidar = LIDAR
    map: local_map.MapConfig = MAP
    planner: planner.PlannerConfig = PLANNER
    planner_kind: str = "agr"
    sensor_steps: int = 20
    perception_every: int = 5
    # Every 0.5 s at the default tick. EGO-Swarm replans every 1 s toward a local target 7.5 m ahead; ours is 2.5 m
    # ahead (the local map's reach) and each plan ends there at rest, so rarer replans leave the robot braking.
    replan_every: int = 5
    horizon: float = 2.5
    goal_radius: float = 0.5
    time_limit: float = 40.0
    safety_time: float = 1.0
    mover_safety_time: float = 2.0
    safety_samples: int = 12
    ground_cut: float = 0.05
    self_clear: float = 0.9
    perceive_airborne: bool = False
    obstacle_threshold: float | None = None
    target_clearance: float = 0.2
    target_mover_time: float = 3.0
    target_speed: float = 0.0
    escape_radius: float = 0.8
    track_movers: bool = True
    track_memory: float = 0.0
    mover_horizon: float = 0.0
    predict_movers: bool = True
    max_movers: int = 8
    mover_clearance: float = 0.2
    evade_time: float = 2.0
    evade_height: float = 0.0
    give_way: float = 0.0
    movers_in_map: bool = True
    unseen_drop: float = 0.6
    guide_fallback: bool = False
    plan_batch: int = 1
    plan_pool: int = 0
    chunk_ticks: int = 20

    def __post_init__(self):
        if self.planner_kind not in PLANNERS:
            raise ValueError(f"planner_kind {self.planner_kind!r} not in {sorted(PLANNERS)}")
        for name in ("sensor_steps", "perception_every", "replan_every", "safety_samples", "chunk_ticks", "max_movers"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("target_clearance", "target_mover_time", "target_speed", "track_memory", "mover_clearance",
                     "escape_radius", "mover_horizon", "evade_time", "evade_height", "unseen_drop"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.plan_batch < 0:
            raise ValueError(f"plan_batch must be >= 0 (0 = all worlds at once), got {self.plan_batch}")
        if self.plan_pool < 0:
            raise ValueError(f"plan_pool must be >= 0 (0 = no pools, plan_batch decides), got {self.plan_pool}")
        for name in ("horizon", "goal_radius", "time_limit", "safety_time", "mover_safety_time"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        reach = self.horizon + self.planner.robot_radius
        if reach >= min(self.map.extent[:2]) / 2:
            raise ValueError(f"horizon {self.horizon} m (+ robot radius) must stay inside the local map's half extent "
                             f"{min(self.map.extent[:2]) / 2} m")

    @property
    def tick_dt(self) -> float:
        """Seconds per sensor tick (``sensor_steps`` physics steps of ``sim.dt``)."""
        return self.sensor_steps * self.sim.dt

    @property
    def num_ticks(self) -> int:
        """Ticks until the time limit."""
        return math.ceil(self.time_limit / self.tick_dt - 1e-9)


@flax.struct.dataclass
class PlanProblem:
    """A planner call's inputs: occupancy (X, Y, Z) bool (raw, not inflated), origin (3,) m, start_pos, start_vel,
    start_acc, goal, goal_vel (3,) m, m/s, m/s^2, m, m/s; movers (M, 5) (``planner.plan``'s, at the call's time)
    or None."""

    occupancy: jax.Array
    origin: jax.Array
    start_pos: jax.Array
    start_vel: jax.Array
    start_acc: jax.Array
    goal: jax.Array
    goal_vel: jax.Array
    movers: jax.Array | None = None


@flax.struct.dataclass
class Movers:
    """Movers of one world as a tracker reports them: xy (M, 2) m, vel (M, 2) m/s, seen (M,) bool."""

    xy: jax.Array
    vel: jax.Array
    seen: jax.Array


@flax.struct.dataclass
class Tracks:
    """The tracker's memory of one world's movers: xy (M, 2) m and vel (M, 2) m/s when each was last seen, at
    t_seen (M,) s (-inf: never)."""

    xy: jax.Array
    vel: jax.Array
    t_seen: jax.Array


@flax.struct.dataclass
class WorldState:
    """One world of the loop. sim: physics; map: local map; spline: the trajectory tracked, started at plan_t0 (s);
    outcome: an :data:`OUTCOMES` code and t_end (s) when it was decided (the moving time of a success);
    path_length (m), air_time (s). Counters: replans (planner calls), plan_failures, failure_streak (failed
    plans since the last success), guide_plans (search paths tracked, ``guide_fallback``), escapes (plans
    started from a free point beside a robot inside the inflated map), statuses (6,)
    planner calls per ``planner`` status code, nan_plans (non-finite planner output), unsafe (ticks whose
    trajectory crossed the map), stops (emergency stops), perceptions (network runs fused into the map),
    nan_perceptions (non-finite logits among them). problem: the last planner call's inputs. tracks: the mover
    tracker's memory."""

    sim: simulator.SimState
    map: local_map.LocalMap
    spline: control.Spline
    plan_t0: jax.Array
    outcome: jax.Array
    t_end: jax.Array
    path_length: jax.Array
    air_time: jax.Array
    replans: jax.Array
    plan_failures: jax.Array
    failure_streak: jax.Array
    guide_plans: jax.Array
    escapes: jax.Array
    statuses: jax.Array
    nan_plans: jax.Array
    unsafe: jax.Array
    stops: jax.Array
    perceptions: jax.Array
    nan_perceptions: jax.Array
    problem: PlanProblem
    tracks: Tracks


@flax.struct.dataclass
class Trace:
    """Per tick of a run (leading axes ticks, W): robot pos (3,) m, orientation quat (4,) (w, x, y, z), airborne ()
    bool, outcome () code."""

    pos: jax.Array
    quat: jax.Array
    airborne: jax.Array
    outcome: jax.Array


def _zeros_i() -> jax.Array:
    return jnp.asarray(0, jnp.int32)


def hold_spline(cfg: LoopConfig, pos: jax.Array, ground: jax.Array) -> control.Spline:
    """A trajectory that stays at ``pos`` (3,), on the ground or hovering."""
    n = cfg.planner.num_ctrl
    return control.Spline(jnp.broadcast_to(pos, (n, 3)).astype(jnp.float32), jnp.asarray(0.5, jnp.float32),
                          jnp.full(n - 3, ground))


def spline_from_plan(res: planner.PlanResult) -> control.Spline:
    """The controller's spline of a plan: padding rows repeat the last valid control point (the end at rest); a
    segment is driven on the ground when none of its four control points is airborne."""
    n = res.control_points.shape[0]
    last = jnp.sum(res.mask.astype(jnp.int32)) - 1
    rows = jnp.minimum(jnp.arange(n), last)
    air = res.air[rows]
    ground = ~jnp.any(jnp.stack([air[i : i + n - 3] for i in range(4)]), axis=0)
    return control.Spline(res.control_points[rows], res.dt, ground)


def spline_from_guide(cfg: LoopConfig, path, floor: jax.Array) -> control.Spline:
    """The search's path (``KinoPath``: G samples at uniform times) as the controller's spline: num_ctrl samples
    as control points over its duration; segments above ``ground_judge`` fly."""
    n = cfg.planner.num_ctrl
    idx = jnp.round(jnp.linspace(0, path.samples.shape[0] - 1, n)).astype(jnp.int32)
    ctrl = path.samples[idx]
    air = ctrl[:, 2] > floor + cfg.planner.ground_judge
    ground = ~jnp.any(jnp.stack([air[i : i + n - 3] for i in range(4)]), axis=0)
    return control.Spline(ctrl, jnp.maximum(path.duration, 0.5) / (n - 3), ground)


def spline_clear(cfg: LoopConfig, om: inflated_map.OccupancyMap, spline: control.Spline,
                 samples: int = 48) -> jax.Array:
    """Whether the whole of ``spline`` stays out of the inflated map."""
    ts = jnp.linspace(0.0, spline.duration, samples)
    pos = jax.vmap(lambda u: control.reference_at(spline, u).pos)(ts)
    pos = pos.at[:, 2].set(jnp.maximum(pos[:, 2], inflated_map.floor_height(om)))
    return ~jnp.any(inflated_map.is_occupied(om, pos))


def init_world(cfg: LoopConfig, s: simulator.Sim, layout: worlds.Layout) -> WorldState:
    """A world at rest at its start with an empty map and a hold trajectory (the first tick plans)."""
    state = simulator.reset(s, layout)
    start = layout.start
    zero = jnp.asarray(0.0, jnp.float32)
    m = local_map.empty_map(cfg.map, start.at[2].set(0.0))
    movers = jnp.zeros((_num_planner_movers(cfg), 5)) if _predicts_movers(cfg) else None
    zeros = jnp.zeros(3)
    problem = PlanProblem(jnp.zeros(cfg.map.shape, bool), m.origin, start, zeros, zeros, start, zeros, movers)
    i = _zeros_i()
    return WorldState(
        sim=state, map=m, spline=hold_spline(cfg, start, jnp.asarray(True)), plan_t0=zero, outcome=i, t_end=zero,
        path_length=zero, air_time=zero, replans=i, plan_failures=i, failure_streak=i, guide_plans=i, escapes=i,
        statuses=jnp.zeros(6, jnp.int32), nan_plans=i, unsafe=i, stops=i, perceptions=i, nan_perceptions=i,
        problem=problem, tracks=no_tracks(cfg.sim.world.n_movers))


def planner_grid(cfg: LoopConfig, m: local_map.LocalMap) -> tuple[jax.Array, jax.Array]:
    """The planner's raw occupancy (X, Y, Z) bool and origin (3,) m of a local map (see the module doc)."""
    z0 = cfg.sim.robot.wheel_radius - cfg.map.resolution / 2
    return local_map.occupied(m), m.origin.at[2].set(z0)


def _inflated(cfg: LoopConfig, occupancy: jax.Array, origin: jax.Array) -> inflated_map.OccupancyMap:
    p = cfg.planner
    return inflated_map.make_map(occupancy, origin, cfg.map.resolution, p.robot_radius, p.max_inflation_voxels)


def local_target(cfg: LoopConfig, om: inflated_map.OccupancyMap, pos: jax.Array, goal: jax.Array,
                 skip: jax.Array, movers: jax.Array | None = None, known: jax.Array | None = None) -> jax.Array:
    """(3,) the planner's goal: the goal when within ``horizon``, else the point ``horizon`` toward it on the
    ground; if that is occupied, a free candidate nearer, beside it or above it (ground first). ``skip`` (int)
    passes over that many free candidates (modulo their number): after failed plans the next attempt aims
    elsewhere, as EGO-Planner's random waypoint after failures does. With ``movers`` (``planner.plan``'s (M, 5)),
    free also means no mover comes within ``target_clearance`` of the point in the next ``target_mover_time``
    seconds (each plan ends at rest there), when any candidate is so free. With ``known`` (the map's observed
    or network-completed voxels, (X, Y, Z) bool on ``om``'s grid), a candidate other than the goal more than
    ``unseen_drop`` below ``pos`` is free only where known."""
    d = (goal - pos)[:2]
    dist = jnp.linalg.norm(d)
    ahead = d / jnp.maximum(dist, 1e-6)
    side = jnp.array([-ahead[1], ahead[0]])
    reach = jnp.minimum(dist, cfg.horizon)
    floor = inflated_map.floor_height(om)
    top = om.origin[2] + (cfg.map.shape[2] - cfg.planner.max_inflation_voxels - 1) * cfg.map.resolution
    along = jnp.array([1.0, 0.75, 0.5])
    lateral = jnp.array([0.0, 0.6, -0.6, 1.2, -1.2])
    heights = jnp.array([0.0, 1.2, 2.4])
    a, l, h = (x.ravel() for x in jnp.meshgrid(along, lateral, heights, indexing="ij"))
    order = jnp.argsort(h * 100 + jnp.arange(h.shape[0]), stable=True)  # every ground candidate before any aerial
    a, l, h = a[order], l[order], h[order]
    xy = pos[:2] + (a * reach)[:, None] * ahead + l[:, None] * side
    cand = jnp.concatenate([xy, jnp.minimum(floor + h, top)[:, None]], -1)
    cand = jnp.concatenate([jnp.concatenate([goal[:2], floor[None]])[None], cand])
    # Free with a margin: a target on the edge of the inflated map leaves the back end no room to converge.
    ring = cfg.target_clearance * jnp.array([[0.0, 0, 0], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]])
    ok = ~jnp.any(inflated_map.is_occupied(om, cand[:, None] + ring), axis=1)
    if known is not None:
        ok &= (cand[:, 2] >= pos[2] - cfg.unseen_drop) | inflated_map.grid_value(om, known, cand, False)
    ok = ok.at[0].set(~inflated_map.is_occupied(om, cand[0]) & (dist <= cfg.horizon))
    if movers is not None and cfg.target_mover_time > 0:
        clear = ok & (least_gaps(movers, cand[:, :2], cfg.target_mover_time, 7) >= cfg.target_clearance)
        ok = jnp.where(jnp.any(clear), clear, ok)
    rank = jnp.cumsum(ok) - 1  # index of each free candidate among the free ones
    pick = ok & (rank == skip % jnp.maximum(jnp.sum(ok), 1))
    return jnp.where(jnp.any(ok), cand[jnp.argmax(pick)], cand[1])


def target_velocity(cfg: LoopConfig, om: inflated_map.OccupancyMap, target: jax.Array, goal: jax.Array) -> jax.Array:
    """(3,) m/s the plan's velocity at the local ``target`` (3,) m: ``target_speed`` toward ``goal`` (3,) m, level,
    as EGO-Swarm's local target takes the global trajectory's velocity there; at rest (zeros) when the target
    is the goal or within braking distance of it, is not on the ground, or when the way on toward the goal,
    braking distance plus ``target_clearance``, is not free in the inflated map (a robot that reaches the
    target with its plan's successors failing brakes beyond it)."""
    if cfg.target_speed == 0:  # static config: the default loop computes nothing here
        return jnp.zeros(3, target.dtype)
    d = (goal - target)[:2]
    dist = jnp.linalg.norm(d)
    ahead = jnp.concatenate([d / jnp.maximum(dist, 1e-6), jnp.zeros(1)])
    brake = cfg.target_speed**2 / (2 * cfg.planner.a_max)
    way = target + (brake + cfg.target_clearance) * jnp.linspace(0.25, 1.0, 4)[:, None] * ahead
    grounded = target[2] <= inflated_map.floor_height(om) + 1e-3
    moving = (dist > brake + cfg.goal_radius) & grounded
    moving &= ~jnp.any(inflated_map.is_occupied(om, way))
    return jnp.where(moving, cfg.target_speed, 0.0) * ahead


def _around(pos: jax.Array, radii: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Candidate points (K, 3) at ``pos``'s height on rings of ``radii`` (R,) m, 16 angles each, and their
    radius and angle (K,)."""
    angles = jnp.arange(16) * (2 * jnp.pi / 16)
    r, a = (x.ravel() for x in jnp.meshgrid(radii, angles, indexing="ij"))
    return pos + jnp.stack([r * jnp.cos(a), r * jnp.sin(a), jnp.zeros_like(r)], -1), r, a


def escape_start(cfg: LoopConfig, om: inflated_map.OccupancyMap, pos: jax.Array, toward: jax.Array) -> jax.Array:
    """(3,) the planner's start for a robot at ``pos``: pos itself when it is outside the inflated map, else the
    nearest free point at the same height within ``escape_radius`` (of equally near ones, the one most toward
    ``toward``), else pos. The robot then stands within the inflation margin, not in the obstacle: EGO-style
    planners refuse such a start, and a robot that grazed the margin would stop there for good."""
    cand, r, a = _around(pos, cfg.escape_radius * jnp.arange(1, 5) / 4)
    heading = jnp.arctan2(*(toward - pos)[1::-1])
    off = jnp.abs(jnp.mod(a - heading + jnp.pi, 2 * jnp.pi) - jnp.pi)  # angle from the heading, 0..pi
    score = jnp.where(inflated_map.is_occupied(om, cand), jnp.inf, r + 1e-3 * off)
    inside = inflated_map.is_occupied(om, pos) & (cfg.escape_radius > 0)
    return jnp.where(inside & jnp.isfinite(jnp.min(score)), cand[jnp.argmin(score)], pos)


def evade_point(cfg: LoopConfig, om: inflated_map.OccupancyMap, pos: jax.Array, movers: jax.Array) -> jax.Array:
    """(3,) where a robot whose plan failed should hold: of ``pos`` and the points within ``escape_radius`` around
    it (4 radii x 16 angles, same height) outside the inflated map, the one whose least gap to the predicted movers
    (``planner.plan``'s (M, 5)) over the next ``evade_time`` s is largest, gaps counted up to 0.5 m (beyond that
    every point is as good, and the nearest wins). Standing where a mover is about to pass gets the robot hit."""
    cand, r, _ = _around(pos, cfg.escape_radius * jnp.arange(5) / 4)
    least = jnp.minimum(least_gaps(movers, cand[:, :2], cfg.evade_time, 9), 0.5)
    score = jnp.where(inflated_map.is_occupied(om, cand) & (r > 0), -jnp.inf, least - 1e-3 * r)
    return cand[jnp.argmax(score)]


def hold_point(cfg: LoopConfig, om: inflated_map.OccupancyMap, pos: jax.Array, ground: jax.Array,
               movers: jax.Array | None) -> tuple[jax.Array, jax.Array]:
    """(3,) where and () whether on its wheels a robot at ``pos`` (on the ground: ``ground``) holds when its plan
    failed and its trajectory is unsafe: ``pos`` without predicted movers (``planner.plan``'s (M, 5)) or with
    ``evade_time`` 0, else :func:`evade_point`; with ``evade_height``, a robot on its wheels whose evade point
    lies away from it hovers that high above the driving height over the point, where that is outside the
    inflated map."""
    if movers is None or cfg.evade_time == 0:
        return pos, ground
    hold = evade_point(cfg, om, pos, movers)
    if cfg.evade_height == 0:
        return hold, ground
    lifted = hold.at[2].set(inflated_map.floor_height(om) + cfg.evade_height)
    fly = ground & (jnp.linalg.norm(hold[:2] - pos[:2]) > 0.05) & ~inflated_map.is_occupied(om, lifted)
    return jnp.where(fly, lifted, hold), ground & ~fly


def trajectory_unsafe(cfg: LoopConfig, om: inflated_map.OccupancyMap, spline: control.Spline, t: jax.Array,
                      movers: jax.Array | None = None) -> jax.Array:
    """Whether the next ``safety_time`` seconds of ``spline`` (at spline time t) cross the inflated map, or its
    next ``mover_safety_time`` seconds come within the collision radius of a mover (``planner.plan``'s movers
    (M, 5) at spline time t) predicted then."""

    def ahead(horizon):
        dt = jnp.linspace(0.0, horizon, cfg.safety_samples)
        pos = jax.vmap(lambda u: control.reference_at(spline, u).pos)(t + dt)
        return pos.at[:, 2].set(jnp.maximum(pos[:, 2], inflated_map.floor_height(om))), dt

    pos, _ = ahead(cfg.safety_time)
    unsafe = jnp.any(inflated_map.is_occupied(om, pos))
    if movers is None:
        return unsafe
    pos, dt = ahead(cfg.mover_safety_time)
    return unsafe | jnp.any(dynamic_hits(movers, pos, dt))


def _plan(cfg: LoopConfig, problem: PlanProblem) -> planner.PlanResult:
    p = problem
    return PLANNERS[cfg.planner_kind](p.occupancy, p.origin, cfg.map.resolution, p.start_pos, p.start_vel,
                                      p.start_acc, p.goal, cfg.planner, p.movers, p.goal_vel)


def _plan_some(cfg: LoopConfig, problems: PlanProblem, active: jax.Array) -> planner.PlanResult:
    """The plans (leading axis W) of ``problems`` where ``active`` (W,), zeros elsewhere, through the batched
    planner's pools of ``plan_pool`` lanes."""
    p = problems
    resolution = jnp.full(active.shape, cfg.map.resolution, jnp.float32)
    return BATCH_PLANNERS[cfg.planner_kind](p.occupancy, p.origin, resolution, p.start_pos, p.start_vel, p.start_acc,
                                            p.goal, cfg.planner, p.movers, p.goal_vel, pool_size=cfg.plan_pool,
                                            active=active)


def seen_movers(cfg: LoopConfig, xy: jax.Array, vel: jax.Array, points: jax.Array, hit: jax.Array,
                cls: jax.Array) -> Movers:
    """The movers at ``xy`` (M, 2) m moving at ``vel`` (M, 2) m/s that a scan (world points (R, 3), hit (R,),
    class (R,)) saw: some mover-class return within 0.1 m of a mover's surface."""
    mover = hit & (cls == worlds.CLASS_NAMES.index("mover"))
    d = jnp.linalg.norm(points[None, :, :2] - xy[:, None], axis=-1)
    return Movers(xy, vel, jnp.any(mover[None] & (d < cfg.sim.world.mover_radius + 0.1), axis=1))


def no_tracks(num_movers: int) -> Tracks:
    """A tracker that has seen none of ``num_movers`` movers."""
    zeros = jnp.zeros((num_movers, 2), jnp.float32)
    return Tracks(zeros, zeros, jnp.full(num_movers, -jnp.inf, jnp.float32))


def update_tracks(tracks: Tracks, sighting: Movers, t: jax.Array) -> Tracks:
    """The tracker's memory after the movers of ``sighting`` were seen at time t (s)."""
    seen = sighting.seen
    return Tracks(jnp.where(seen[:, None], sighting.xy, tracks.xy), jnp.where(seen[:, None], sighting.vel, tracks.vel),
                  jnp.where(seen, t, tracks.t_seen))


def tracked_movers(cfg: LoopConfig, tracks: Tracks, t: jax.Array) -> Movers:
    """The movers as the tracker reports them at time t (s): those seen within ``track_memory`` s, each where it
    was last seen moved on at the velocity it had then."""
    age = t - tracks.t_seen
    xy = tracks.xy + tracks.vel * jnp.minimum(age, cfg.track_memory)[:, None]
    return Movers(xy, tracks.vel, age <= cfg.track_memory)


def planner_movers(cfg: LoopConfig, movers: Movers, pos: jax.Array) -> jax.Array:
    """(K, 5) the planner's movers, K = min(``max_movers``, M): the seen ones nearest to ``pos`` (3,) with their
    collision radius (theirs plus the planner's robot radius); unseen ones far away, where they cost nothing."""
    xy = jnp.where(movers.seen[:, None], movers.xy, 1e4)
    dist2 = jnp.sum((xy - pos[:2]) ** 2, -1)
    nearest = jnp.argsort(dist2)[: _num_planner_movers(cfg)]
    radius = jnp.full(nearest.shape, cfg.sim.world.mover_radius + cfg.planner.robot_radius + cfg.mover_clearance)
    if cfg.give_way > 0:
        # A robot within a mover's radius could plan nothing (every curve starts with a hit), and beside a fast
        # one no robot from rest can keep its distance: the radius is cut below the distance by what the mover
        # closes in give_way seconds, never below the hull's contact distance.
        contact = cfg.sim.world.mover_radius + cfg.sim.robot.hull_radius
        dist = jnp.sqrt(dist2[nearest])
        away = (xy[nearest] - pos[:2]) / jnp.maximum(dist, 1e-6)[:, None]
        closing = jnp.maximum(-jnp.sum(movers.vel[nearest] * away, -1), 0.0)
        radius = jnp.minimum(radius, jnp.maximum(dist - 0.05 - closing * cfg.give_way, contact))
    return jnp.concatenate([xy[nearest], movers.vel[nearest], radius[:, None]], -1)


def mover_sweep(cfg: LoopConfig, origin: jax.Array, movers: Movers) -> jax.Array:
    """(X, Y, Z) bool: voxels of the map at ``origin`` (3,) whose column centre lies within the mover radius of
    a seen mover's path over the next ``mover_horizon`` s (movers span the map's full height)."""
    nx, ny, _ = cfg.map.shape
    ij = jnp.stack(jnp.meshgrid(jnp.arange(nx), jnp.arange(ny), indexing="ij"), -1)
    centres = origin[:2] + (ij + 0.5) * cfg.map.resolution  # (X, Y, 2)
    seg = movers.vel * cfg.mover_horizon  # (M, 2)
    rel = centres[None] - movers.xy[:, None, None]  # (M, X, Y, 2)
    u = jnp.sum(rel * seg[:, None, None], -1) / jnp.maximum(jnp.sum(seg**2, -1), 1e-9)[:, None, None]
    gap = rel - jnp.clip(u, 0.0, 1.0)[..., None] * seg[:, None, None]
    cols = jnp.any(movers.seen[:, None, None] & (jnp.sum(gap**2, -1) <= cfg.sim.world.mover_radius**2), axis=0)
    return jnp.broadcast_to(cols[..., None], cfg.map.shape)


def planner_inputs(cfg: LoopConfig, m: local_map.LocalMap, movers: Movers | None,
                   pos: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array | None]:
    """What the planner gets of a world with local map ``m``, tracked ``movers`` (None: none tracked) and the
    robot at ``pos`` (3,) m: raw occupancy (X, Y, Z) bool, its origin (3,) m and the predicted movers (K, 5)
    (:func:`planner_movers`; None without predictions)."""
    occ, origin = planner_grid(cfg, m)
    predicted = None
    if movers is not None:
        predicted = planner_movers(cfg, movers, pos) if _predicts_movers(cfg) else None
        if predicted is None or cfg.movers_in_map:
            occ = occ | mover_sweep(cfg, origin, movers)
    return occ, origin, predicted


@flax.struct.dataclass
class _Motion:
    """The part of a world's physics the planner step reads: qpos, qvel, t () s, goal (3,) m, movers (None
    without mover prediction)."""

    qpos: jax.Array
    qvel: jax.Array
    t: jax.Array
    goal: jax.Array
    movers: Movers | None = None


def _start_state(cfg: LoopConfig, ws: WorldState, motion: _Motion):
    """Planner start (pos, vel, acc) from the measured state and the reference acceleration; on the ground z is
    the driving height and vertical velocity zero. Also whether the robot is on the ground."""
    pos, vel = motion.qpos[:3], motion.qvel[:3]
    ref = control.reference_at(ws.spline, motion.t - ws.plan_t0)
    wheel = cfg.sim.robot.wheel_radius
    ground = pos[2] < wheel + cfg.planner.ground_judge
    pos = jnp.where(ground, pos.at[2].set(wheel), pos)
    vel = jnp.where(ground, vel.at[2].set(0.0), vel)
    acc = jnp.where(ground, ref.acc.at[2].set(0.0), ref.acc)
    return pos, vel, acc, ground


@flax.struct.dataclass
class _Request:
    """A world's replanning step before the planner call: whether it calls (need), the call's problem, and what
    applying the result reads (the inflated map, the trajectory's safety, the start and its kind)."""

    need: jax.Array
    problem: PlanProblem
    om: inflated_map.OccupancyMap
    unsafe: jax.Array
    ground: jax.Array
    escaped: jax.Array


def _replan_request(cfg: LoopConfig, ws: WorldState, motion: _Motion, periodic: jax.Array) -> _Request:
    """Safety check of one world whose physics is ``motion`` (``ws.sim`` is not read: mapped loops slice every
    leaf, and MJX data has empty ones) and, when a plan is due, its problem."""
    occ, origin, predicted = planner_inputs(cfg, ws.map, motion.movers, motion.qpos[:3])
    om = _inflated(cfg, occ, origin)
    unsafe = trajectory_unsafe(cfg, om, ws.spline, motion.t - ws.plan_t0, predicted)
    need = (periodic | unsafe) & (ws.outcome == RUNNING)
    pos, vel, acc, ground = _start_state(cfg, ws, motion)
    start = escape_start(cfg, om, pos, motion.goal)
    escaped = jnp.any(start != pos)
    vel, acc = jnp.where(escaped, 0.0, vel), jnp.where(escaped, 0.0, acc)
    target = local_target(cfg, om, start, motion.goal, ws.failure_streak, predicted, local_map.known(ws.map))
    target_vel = target_velocity(cfg, om, target, motion.goal)
    problem = PlanProblem(occ, origin, start, vel, acc, target, target_vel, predicted)
    return _Request(need, problem, om, unsafe, ground, escaped)


def _replan_apply(cfg: LoopConfig, ws: WorldState, t: jax.Array, req: _Request, res: planner.PlanResult) -> WorldState:
    """The world at time t (s) after the planner answered its request with ``res`` (read only if ``req.need``):
    its spline, plan_t0, counters and problem updated."""
    need, unsafe, om, problem = req.need, req.unsafe, req.om, req.problem
    start, predicted = problem.start_pos, problem.movers
    finite = jnp.all(jnp.isfinite(res.control_points)) & jnp.isfinite(res.dt)
    planned = spline_from_plan(res)
    use_guide = jnp.asarray(False)
    if cfg.guide_fallback:
        guide = spline_from_guide(cfg, res.search, inflated_map.floor_height(om))
        use_guide = (need & ~(res.success & finite) & (res.search.status == kinodynamic_astar.REACHED)
                     & jnp.all(jnp.isfinite(res.search.samples)) & spline_clear(cfg, om, guide))
        planned = jax.tree.map(lambda a, b: jnp.where(use_guide, a, b), guide, planned)
    ok = need & ((res.success & finite) | use_guide)
    stop = need & ~ok & unsafe
    hold, hold_ground = hold_point(cfg, om, start, req.ground, predicted)
    spline = jax.tree.map(lambda a, b, c: jnp.where(ok, a, jnp.where(stop, b, c)),
                          planned, hold_spline(cfg, hold, hold_ground), ws.spline)
    i32 = lambda x: x.astype(jnp.int32)  # noqa: E731
    return ws.replace(
        spline=spline,
        plan_t0=jnp.where(ok | stop, t, ws.plan_t0),
        replans=ws.replans + i32(need),
        plan_failures=ws.plan_failures + i32(need & ~ok),
        failure_streak=jnp.where(ok, 0, ws.failure_streak + i32(need)),
        statuses=ws.statuses.at[res.status].add(i32(need)),
        guide_plans=ws.guide_plans + i32(use_guide),
        escapes=ws.escapes + i32(need & req.escaped),
        nan_plans=ws.nan_plans + i32(need & ~finite),
        unsafe=ws.unsafe + i32(unsafe & (ws.outcome == RUNNING)),
        stops=ws.stops + i32(stop),
        problem=jax.tree.map(lambda a, b: jnp.where(need, a, b), problem, ws.problem),
    )


def _replan_world(cfg: LoopConfig, ws: WorldState, motion: _Motion, periodic: jax.Array) -> WorldState:
    """Safety check and, when due, a planner call for one world (see ``_replan_request``)."""
    req = _replan_request(cfg, ws, motion, periodic)
    plan = functools.partial(_plan, cfg)
    blank = jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), jax.eval_shape(plan, req.problem))
    res = jax.lax.cond(req.need, plan, lambda _: blank, req.problem)
    return _replan_apply(cfg, ws, motion.t, req, res)


def _replan_pooled(cfg: LoopConfig, ws: WorldState, motion: _Motion, periodic: jax.Array) -> WorldState:
    """``_replan_world`` of every world (leading axis W), the planner calls of the worlds that need one run
    together through the batched planner's lane pools (``plan_pool`` lanes)."""
    req = jax.vmap(lambda w, mo: _replan_request(cfg, w, mo, periodic))(ws, motion)
    res = _plan_some(cfg, req.problem, req.need)
    return jax.vmap(functools.partial(_replan_apply, cfg))(ws, motion.t, req, res)


def _tracks_movers(cfg: LoopConfig) -> bool:
    return bool(cfg.sim.world.n_movers) and cfg.track_movers


def _predicts_movers(cfg: LoopConfig) -> bool:
    return _tracks_movers(cfg) and cfg.predict_movers


def _num_planner_movers(cfg: LoopConfig) -> int:
    return min(cfg.max_movers, cfg.sim.world.n_movers)


def _sense(cfg: LoopConfig, s: simulator.Sim, ws: WorldState):
    """LiDAR scan and map update of one world; returns the world and the cloud (world points (R, 3), hit (R,),
    classes (R,)) for perception."""
    pos, rot, _, _ = simulator.robot_pose(ws.sim.data)
    cloud = raycast.scan(cfg.lidar, simulator.scene(s, ws.sim), pos, rot)
    world_pts = pos + cloud.points @ rot.T
    obstacle = cloud.hit & (world_pts[:, 2] >= cfg.ground_cut)
    dist = jnp.where(obstacle, cloud.dist, jnp.inf)
    # Tracked movers stay out of the map: mapped, a mover leaves a trail of occupied voxels that only rays
    # through them clear, and the planner sees its predicted path instead.
    mark = cloud.cls != worlds.CLASS_NAMES.index("mover") if _tracks_movers(cfg) else None
    m = local_map.recenter(cfg.map, ws.map, pos.at[2].set(0.0))
    dirs = jnp.asarray(cfg.lidar.directions(), jnp.float32)
    m = local_map.integrate_cloud(cfg.map, m, pos, rot, cfg.lidar.offset, dirs, dist, mark)
    return ws.replace(map=m), (world_pts, cloud.hit, cloud.cls)


def _yaw(data) -> jax.Array:
    _, rot, _, _ = simulator.robot_pose(data)
    return jnp.arctan2(rot[1, 0], rot[0, 0])


def airborne_height(cfg: LoopConfig) -> float:
    """Height (m) of the robot's centre above which it counts as airborne (the planner's ground judge)."""
    return cfg.sim.robot.wheel_radius + cfg.planner.ground_judge


def _perceive(cfg: LoopConfig, net: perception.Perception, net_state, ws: WorldState, cloud) -> WorldState:
    """The network on every world's cloud (one batch), its obstacles fused into the maps of the worlds on the ground
    (of all of them with ``perceive_airborne``)."""
    wheel = cfg.sim.robot.wheel_radius
    pos = ws.sim.data.qpos[:, :3]
    yaw = jax.vmap(_yaw)(ws.sim.data)
    inputs = jax.vmap(lambda p, h, c, x, y: perception.network_inputs(net.config, p, h, c, x, y, wheel))(*cloud, pos, yaw)
    # Tracked movers stay out of the map (see _sense), so the voxels the network gives a moving class do too.
    obstacle, finite = perception.predict_obstacles(net, net_state, *inputs, threshold=cfg.obstacle_threshold,
                                                    movers=not _tracks_movers(cfg))
    pred, covered = jax.vmap(lambda m, o, x, y: perception.to_local_map(net.config, cfg.map, m, o, x, y, wheel))(
        ws.map, obstacle, pos, yaw)
    centres = jax.vmap(functools.partial(local_map.voxel_centres, cfg.map))(ws.map)
    pred = pred & (jnp.linalg.norm(centres - pos[:, None, None, None], axis=-1) > cfg.self_clear)
    maps = jax.vmap(functools.partial(local_map.mark_predicted, cfg.map))(ws.map, pred, covered)
    fuse = jnp.full(pos.shape[0], cfg.perceive_airborne) | (pos[:, 2] <= airborne_height(cfg))
    maps = jax.tree.map(lambda new, old: jnp.where(fuse.reshape((-1,) + (1,) * (new.ndim - 1)), new, old),
                        maps, ws.map)
    i32 = lambda x: x.astype(jnp.int32)  # noqa: E731
    return ws.replace(map=maps, perceptions=ws.perceptions + i32(fuse),
                      nan_perceptions=ws.nan_perceptions + i32(fuse & ~finite))


def _physics(cfg: LoopConfig, s: simulator.Sim, ws: WorldState) -> WorldState:
    """``sensor_steps`` steps of control and physics of one world; accumulates its time in the air."""
    airborne_z = airborne_height(cfg)

    def body(carry, _):
        state, air = carry
        state = simulator.step(s, state, control.reference_at(ws.spline, state.t - ws.plan_t0))
        return (state, air + jnp.where(state.data.qpos[2] > airborne_z, cfg.sim.dt, 0.0)), None

    (state, air), _ = jax.lax.scan(body, (ws.sim, ws.air_time), None, length=cfg.sensor_steps)
    return ws.replace(sim=state, air_time=air)


def _score(cfg: LoopConfig, before: WorldState, ws: WorldState, last: jax.Array) -> WorldState:
    """Path length and the outcome of one world after a tick (``last``: the time limit's tick); a world decided
    before the tick stays as it was."""
    pos, prev = ws.sim.data.qpos[:3], before.sim.data.qpos[:3]
    st = ws.sim
    reached = jnp.linalg.norm(pos - st.layout.goal) < cfg.goal_radius
    outcome = jnp.where(st.nan, NUMERICAL, jnp.where(st.collided, COLLISION, jnp.where(
        reached, SUCCESS, jnp.where(last, TIMEOUT, RUNNING))))
    ws = ws.replace(path_length=ws.path_length + jnp.linalg.norm(pos - prev), outcome=outcome.astype(jnp.int32),
                    t_end=jnp.where(outcome != RUNNING, st.t, ws.t_end))
    decided = before.outcome != RUNNING
    return jax.tree.map(lambda old, new: jnp.where(decided, old, new), before, ws)


def _tick(cfg: LoopConfig, s: simulator.Sim, net, net_state, use_net, ws: WorldState, k: jax.Array):
    """One sensor tick of all worlds (leading axis W) at tick index k."""
    before = ws
    ws, cloud = jax.vmap(lambda w: _sense(cfg, s, w))(ws)
    if net is not None:
        run = use_net & (k % cfg.perception_every == 0)
        ws = jax.lax.cond(run, lambda w: _perceive(cfg, net, net_state, w, cloud), lambda w: w, ws)
    periodic = k % cfg.replan_every == 0
    movers = None
    if _tracks_movers(cfg):
        state = jax.vmap(lambda lay, t: worlds.mover_state(cfg.sim.world, lay, t))(ws.sim.layout, ws.sim.t)
        sighting = jax.vmap(lambda p, v, *c: seen_movers(cfg, p[:, :2], v[:, :2], *c))(*state, *cloud)
        ws = ws.replace(tracks=jax.vmap(update_tracks)(ws.tracks, sighting, ws.sim.t))
        movers = jax.vmap(functools.partial(tracked_movers, cfg))(ws.tracks, ws.sim.t)
    motion = _Motion(ws.sim.data.qpos, ws.sim.data.qvel, ws.sim.t, ws.sim.layout.goal, movers)

    if cfg.plan_pool:
        light = _replan_pooled(cfg, ws.replace(sim=None), motion, periodic)
    else:
        light = _map_worlds(cfg, lambda args: _replan_world(cfg, *args, periodic), (ws.replace(sim=None), motion))
    ws = light.replace(sim=ws.sim)
    ws = jax.vmap(lambda w: _physics(cfg, s, w))(ws)
    last = k + 1 >= cfg.num_ticks  # by the tick counter: the float32 clock drifts over thousands of steps
    ws = jax.vmap(lambda b, w: _score(cfg, b, w, last))(before, ws)
    airborne = ws.sim.data.qpos[:, 2] > airborne_height(cfg)
    return ws, Trace(ws.sim.data.qpos[:, :3], ws.sim.data.qpos[:, 3:7], airborne, ws.outcome)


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
            chunk = parallel.shard_map(chunk, mesh, in_specs=(whole, worlds_axis, whole, whole, whole),
                                       out_specs=(worlds_axis, PartitionSpec(None, parallel.AXIS)))
        self._init = jax.jit(jax.vmap(lambda layout: init_world(config, self.sim, layout)),
                             out_shardings=worlds_sharding)
        self._chunk = jax.jit(chunk)

    def _run_chunk(self, sim_arrays, ws: WorldState, k0: jax.Array, net_state, use_net: jax.Array):
        cfg = self.config
        s = dataclasses.replace(self.sim, model=sim_arrays[0], data0=sim_arrays[1])
        body = functools.partial(_tick, cfg, s, self.net, net_state, use_net)
        return jax.lax.scan(body, ws, k0 + jnp.arange(cfg.chunk_ticks, dtype=jnp.int32))

    def init(self, layouts: worlds.Layout) -> WorldState:
        """Initial states (leading axis W) of the worlds of ``layouts``."""
        return self._init(layouts)

    def chunk(self, ws: WorldState, k0: int, use_perception: bool = False) -> tuple[WorldState, Trace]:
        """``chunk_ticks`` ticks from tick ``k0`` (jitted; the same program with and without perception)."""
        if use_perception and self.net is None:
            raise ValueError("use_perception=True needs a ClosedLoop built with a network")
        sim_arrays, net_state = self._shared
        return self._chunk(sim_arrays, ws, jnp.asarray(k0, jnp.int32), net_state, jnp.asarray(use_perception))

    def run(self, layouts: worlds.Layout, use_perception: bool = False, progress=None) -> tuple[WorldState, Trace]:
        """All worlds until every one has an outcome (at most the time limit), chunk by chunk.

        progress: optional callable(sim_seconds, wall_seconds) called after each chunk with the simulated time
        it advanced every world by and the wall time it took (the first chunk includes compilation). Returns
        the final states and the trace of every tick (numpy, leading axes ticks, W).
        """
        cfg = self.config
        num_worlds = layouts.start.shape[0]
        if self.mesh is not None:  # repeat the last world so the worlds split over the devices
            layouts = parallel.pad_leading(layouts, self.mesh.size)
        ws = self.init(layouts)
        traces = []
        for k0 in range(0, cfg.num_ticks, cfg.chunk_ticks):
            start = time.perf_counter()
            ws, trace = self.chunk(ws, k0, use_perception)
            traces.append(jax.tree.map(np.asarray, trace))
            if progress is not None:
                progress(cfg.chunk_ticks * cfg.tick_dt, time.perf_counter() - start)
            if not np.any(np.asarray(ws.outcome) == RUNNING):
                break
        ws = jax.tree.map(lambda a: a[:num_worlds], ws)
        return ws, jax.tree.map(lambda *xs: np.concatenate(xs)[:, :num_worlds], *traces)


def trial_metrics(ws: WorldState) -> dict[str, np.ndarray]:
    """Per-world results (W,) of final states: outcome (code), success, moving_time (s, NaN unless success),
    path_length (m), energy (J), air_time (s), replans, plan_failures, guide_plans, escapes, nan_plans, unsafe, stops,
    perceptions, nan_perceptions, min_clearance (m), statuses (W, 6) planner calls per status code."""
    outcome = np.asarray(ws.outcome)
    success = outcome == SUCCESS
    out = {
        "outcome": outcome,
        "success": success,
        "moving_time": np.where(success, np.asarray(ws.t_end), np.nan),
        "path_length": np.asarray(ws.path_length),
        "energy": np.asarray(ws.sim.energy),
        "air_time": np.asarray(ws.air_time),
        "min_clearance": np.asarray(ws.sim.min_clearance),
    }
    for name in ("replans", "plan_failures", "guide_plans", "escapes", "nan_plans", "unsafe", "stops", "perceptions",
                 "nan_perceptions", "statuses"):
        out[name] = np.asarray(getattr(ws, name))
    return out


def _map_worlds(cfg: LoopConfig, fn, xs):
    """``fn`` over the leading (world) axis of ``xs`` as the loop runs its planner: one vmap (``plan_batch`` 0) or
    ``lax.map`` with ``plan_batch`` worlds at a time. 1 means no batching at all: a batch of one would still be a
    vmap, and under vmap every ``while_loop`` predicate is batched (which slows the planner on a CPU)."""
    if cfg.plan_batch == 0:
        return jax.vmap(fn)(xs)
    return jax.lax.map(fn, xs, batch_size=None if cfg.plan_batch == 1 else cfg.plan_batch)


@functools.lru_cache(maxsize=None)
def _planner_runner(cfg: LoopConfig):
    if cfg.plan_pool:
        return jax.jit(lambda p: _plan_some(cfg, p, jnp.ones(p.start_pos.shape[0], bool)))
    plan = functools.partial(_plan, cfg)
    return jax.jit(lambda p: _map_worlds(cfg, plan, p))


def planning_latency(cfg: LoopConfig, problems: PlanProblem, repeats: int = 3) -> float:
    """Median wall time (ms) per plan of the loop's planner on ``problems`` (leading axis W), called exactly as in
    the loop (``lax.map`` with ``plan_batch`` worlds at a time, one vmap, or the pools of ``plan_pool`` lanes), after
    compilation, each call ended by ``block_until_ready``. The compiled planner is shared by every loop config with
    the same planner."""
    # The planner reads only these fields: one compilation serves every world kind.
    run = _planner_runner(LoopConfig(planner=cfg.planner, planner_kind=cfg.planner_kind, map=cfg.map,
                                     plan_batch=cfg.plan_batch, plan_pool=cfg.plan_pool, horizon=cfg.horizon))
    jax.block_until_ready(run(problems))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(run(problems))
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times)) / problems.start_pos.shape[0]
