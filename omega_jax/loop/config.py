"""The closed loop's static configuration: :class:`LoopConfig` and its parts, one per concern of a tick.

Every config is a frozen, hashable dataclass (the loop's programs are compiled per config), validated when built,
with a one-line description and unit per field. Times are in s, lengths in m, speeds in m/s. The defaults are the
loop's: :data:`LIDAR`, :data:`MAP` and :data:`PLANNER` (why each value was chosen: ``docs/closed-loop.md``).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Annotated, Union

import tyro

from omega_jax.geometry import raycast, sensor_noise
from omega_jax.mapping import local_map, tracker
from omega_jax.planning import bspline_optimizer, kinodynamic_astar, planner, planner_esdf
from omega_jax.sim import control, robot, simulator, worlds

__all__ = ["MOVER_SOURCES", "COMPLETIONS", "ORACLE_COMPLETIONS", "FUSION_REGIONS", "PLANNERS", "BATCH_PLANNERS", "LIDAR", "CAMERA", "MAP", "PLANNER",
           "UNKNOWN_RULES", "SensingConfig", "FusionConfig", "UnknownConfig", "TargetConfig", "SafetyConfig", "MoverConfig", "LatencyConfig",
           "BatchingConfig", "LoopConfig", "ROBOT_SENSES"]

MOVER_SOURCES = ("oracle", "oracle_all", "tracker")
COMPLETIONS = ("network", "oracle", "oracle_map")
ORACLE_COMPLETIONS = ("oracle", "oracle_map")
FUSION_REGIONS = ("grid", "view")
PLANNERS = {"agr": planner.plan, "esdf": planner_esdf.plan_esdf}
BATCH_PLANNERS = {"agr": planner.plan_batch, "esdf": planner_esdf.plan_esdf_batch}

# 360-degree LiDAR of the loop, mounted where the export's sensor sits (perception's training data).
LIDAR = raycast.Lidar(n_azimuth=180, n_elevation=16, elevation_deg=(-15.0, 15.0), max_range=10.0,
                      offset=robot.LIDAR_OFFSET)
# A forward depth camera with the D435i's field of view (87 x 58 degrees) and the reference simulators' 8 m sensing
# horizon, 80 x 48 rays, mounted where the LiDAR is (its map integration reaches MAP.max_range, 5 m); every ray
# against every primitive (no culling: exact however many obstacles are in view).
CAMERA = raycast.DepthCamera(width=80, height=48, hfov_deg=87.0, vfov_deg=58.0, max_range=8.0,
                             offset=robot.LIDAR_OFFSET, cull_k=None)
# 6.4 x 6.4 x 3.2 m around the robot at 0.1 m, floor at z = 0: high enough to fly over the 2 m walls; each network
# run replaces the last one's predicted voxels.
MAP = local_map.MapConfig(shape=(64, 64, 32), resolution=0.1, z_min=0.0, max_range=5.0, prediction_life=1)
# Inflated by the hull sphere (0.25 m) plus 0.1 m of tracking error; the back end starts from the kinodynamic
# search's path; only the nearer 2/3 of a plan must be clear (the loop replans before the rest); no ground
# curvature limit in effect (the robot yaws on the spot); the search ignores the movers, the back end and the
# safety check test them in time.
PLANNER = planner.PlannerConfig(robot_radius=0.35, max_inflation_voxels=4, init_from_guide=True, kappa_max=100.0,
                                astar=kinodynamic_astar.KinoAstarConfig(mover_time=0.0),
                                solver=bspline_optimizer.OptimizerConfig(check_fraction=2.0 / 3.0))


# The loop's sensor; on the command line a subcommand whose defaults are the loop's LIDAR or CAMERA.
Sensor = Union[Annotated[raycast.Lidar, tyro.conf.subcommand("lidar", default=LIDAR)],  # noqa: UP007 (tyro)
               Annotated[raycast.DepthCamera, tyro.conf.subcommand("camera", default=CAMERA)]]


def _check(cfg, positive=(), non_negative=(), at_least_one=()) -> None:
    """ValueError naming the first field of ``cfg`` outside its range."""
    for name in at_least_one:
        if getattr(cfg, name) < 1:
            raise ValueError(f"{type(cfg).__name__}.{name} must be >= 1, got {getattr(cfg, name)}")
    for name in non_negative:
        if getattr(cfg, name) < 0:
            raise ValueError(f"{type(cfg).__name__}.{name} must be >= 0, got {getattr(cfg, name)}")
    for name in positive:
        if not getattr(cfg, name) > 0:
            raise ValueError(f"{type(cfg).__name__}.{name} must be > 0, got {getattr(cfg, name)}")


@dataclasses.dataclass(frozen=True)
class SensingConfig:
    """The robot's sensor and how its returns enter the local map. On the command line the sensor is a subcommand:
    ``loop.sensing.sensor:lidar`` (the default) or ``loop.sensing.sensor:camera``."""

    sensor: Sensor = LIDAR  # :data:`LIDAR` (360 degrees, 16 beams, 10 m) or :data:`CAMERA` (forward, 87 x 58 degrees)
    # the sensor's range noise and dropouts (default none; a D435i: sigma-quadratic 0.0036, grazing-deg 75, dropout
    # 0.01 (``geometry.sensor_noise.D435I_NOISE``); a 16-beam LiDAR: sigma-constant 0.03, grazing-deg 85)
    noise: sensor_noise.NoiseConfig = sensor_noise.NoiseConfig()
    sensor_steps: int = 20  # physics steps per tick, the sensor period (20 x 5 ms = 0.1 s, the LiDAR's 10 Hz)
    ground_cut: float = 0.05  # m; returns below this height are the floor: they only clear free space

    def __post_init__(self):
        _check(self, at_least_one=("sensor_steps",))


@dataclasses.dataclass(frozen=True)
class FusionConfig:
    """How the completion network's predictions (or, as an oracle bound, the true scene in the network's grid)
    enter the local map (``mapping.local_map.mark_predicted``)."""

    # "network": the completion network's; "oracle": the true scene in the network's grid; "oracle_map": the true
    # scene in the whole local map around the robot (a map of everything)
    completion: str = "network"
    perception_every: int = 5  # ticks between network runs
    self_clear: float = 0.9  # m; predicted voxels this close to the robot are dropped (it stands there)
    perceive_airborne: bool = False  # fuse scans taken in the air too (off: the map keeps the last ground run's)
    obstacle_threshold: float | None = None  # obstacle: softmax mass on obstacle classes >= this (None: arg-max)
    # where predictions enter the map: "grid", anywhere in the completion's grid; "view", only inside the sensor's
    # field of view and range at the scan (space hidden behind what it saw, not space it never looked at)
    region: str = "grid"

    def __post_init__(self):
        _check(self, non_negative=("self_clear",), at_least_one=("perception_every",))
        if self.completion not in COMPLETIONS:
            raise ValueError(f"FusionConfig.completion must be one of {COMPLETIONS}, got {self.completion!r}")
        if self.region not in FUSION_REGIONS:
            raise ValueError(f"FusionConfig.region must be one of {FUSION_REGIONS}, got {self.region!r}")
        if self.obstacle_threshold is not None and not 0.0 < self.obstacle_threshold <= 1.0:
            raise ValueError(f"FusionConfig.obstacle_threshold must be in (0, 1] or None, "
                             f"got {self.obstacle_threshold}")


UNKNOWN_RULES = ("free", "occupied")


@dataclasses.dataclass(frozen=True)
class UnknownConfig:
    """What the planner and the safety check make of voxels that no scan observed and no completion covered
    (``local_map.known`` False)."""

    rule: str = "free"  # "free": the planner may go anywhere not seen occupied; "occupied": only where known
    near: float = 1.0  # m; with "occupied", unknown voxels this near the robot (horizontally) stay free (the sensor's blind near field)

    def __post_init__(self):
        _check(self, non_negative=("near",))
        if self.rule not in UNKNOWN_RULES:
            raise ValueError(f"UnknownConfig.rule must be one of {UNKNOWN_RULES}, got {self.rule!r}")


@dataclasses.dataclass(frozen=True)
class TargetConfig:
    """The local target each plan aims at (``loop.policy.local_target``, ``loop.policy.target_velocity``)."""

    horizon: float = 2.5  # m toward the goal; plus the planner's robot radius it must stay inside the local map
    clearance: float = 0.2  # m of free space a local target (other than the goal) needs around it
    mover_time: float = 3.0  # s a local target must stay clear of the predicted movers (0: movers not considered)
    speed: float = 0.0  # m/s, the plan's speed at a local target short of the goal (0: every plan ends at rest)
    unseen_drop: float = 0.6  # m; a target more than this below the robot must lie in known space (inf: off)

    def __post_init__(self):
        _check(self, positive=("horizon",), non_negative=("clearance", "mover_time", "speed", "unseen_drop"))


@dataclasses.dataclass(frozen=True)
class SafetyConfig:
    """The check of the current trajectory between replans and what a robot does when planning fails."""

    time: float = 1.0  # s of the trajectory ahead checked against the inflated map
    mover_time: float = 2.0  # s of the trajectory ahead checked against the predicted movers
    samples: int = 12  # samples per check
    escape_radius: float = 0.8  # m; a robot in the inflated map plans from the nearest free point this near (0: never)
    evade_time: float = 2.0  # s; a robot whose plan failed holds where movers stay farthest this long (0: in place)
    evade_height: float = 0.0  # m above the driving height a grounded robot hovers to evade (0: stays on its wheels)
    guide_fallback: bool = False  # when the back end fails, track the search's path if it is clear (off: as published)
    # m; with planner latency, a robot farther than this from its reference plans from its measured state, not from
    # the reference ahead (0: always the reference)
    track_error: float = 0.0
    # while the robot turns on its wheels, the trajectory's clock runs only as fast as the ground controller lets
    # its push through (``sim.control.ground_heading``'s align), so the reference does not run on while the robot
    # turns to face its way (off: the clock runs with the world's)
    wait_turn: bool = False
    # m/s; a robot sent to hold elsewhere goes there from the plan's start along a straight trajectory at this mean
    # speed, and the evade point is scored by the movers' gaps along that way (0: the reference jumps to the point)
    hold_speed: float = 0.0

    def __post_init__(self):
        _check(self, positive=("time", "mover_time"),
               non_negative=("escape_radius", "evade_time", "evade_height", "track_error", "hold_speed"),
               at_least_one=("samples",))


@dataclasses.dataclass(frozen=True)
class MoverConfig:
    """How the loop knows and avoids the movers (``loop.tracking``)."""

    track: bool = True  # track the movers the sensor saw (off: movers are only what the map holds)
    # "oracle": the simulator's states of the movers seen; "oracle_all": of every mover, seen or not (the bound of
    # any mover sensing); "tracker": tracks from returns
    source: str = "oracle"
    tracker: tracker.TrackerConfig = tracker.TrackerConfig()  # the tracker of source "tracker"
    memory: float = 0.0  # s a track out of sight coasts at its last velocity (0: only movers seen this tick)
    horizon: float = 0.0  # s of constant-velocity motion each track blocks in the planner's map (0: its disc now)
    predict: bool = True  # the back end and the safety check test the tracks in time (``planner.plan``'s movers)
    max_count: int = 8  # tracks the planner and the checks get (the nearest to the robot)
    clearance: float = 0.2  # m added to the planner's mover collision radius (the mover's plus the robot's)
    give_way: float = 0.0  # s; a mover's collision radius shrinks by what it closes in this time (0: off)
    in_map: bool = True  # with predictions, also block the planner's map with the tracks (without: always)

    def __post_init__(self):
        _check(self, non_negative=("memory", "horizon", "clearance", "give_way"), at_least_one=("max_count",))
        if self.source not in MOVER_SOURCES:
            raise ValueError(f"MoverConfig.source must be one of {MOVER_SOURCES}, got {self.source!r}")


@dataclasses.dataclass(frozen=True)
class LatencyConfig:
    """Compute latencies in simulated time: while the planner computes, the world and the robot move on."""

    planner: float = 0.0  # s from a planner call to its answer taking effect (0: at once; the world waits)
    # s from a network run's scan to its predictions entering the map, taking effect at the first tick at or after
    # it (0: at once; OccMamba at the paper's 22.1 FPS: 0.045, so the next tick)
    perception: float = 0.0

    def __post_init__(self):
        _check(self, non_negative=("planner", "perception"))


@dataclasses.dataclass(frozen=True)
class BatchingConfig:
    """How a batch of worlds runs the planner, and the jitted chunk's length. Results do not depend on it beyond
    XLA's rounding of the different programs."""

    plan_batch: int = 1  # worlds per planner call (1: one after another, fastest on a CPU; 0: all in one vmap)
    plan_pool: int = 0  # > 0: the planner calls go through lane pools this wide (GPUs; plan_batch unused)
    chunk_ticks: int = 20  # ticks per jitted call (the progress granularity)

    def __post_init__(self):
        _check(self, non_negative=("plan_batch", "plan_pool"), at_least_one=("chunk_ticks",))


@dataclasses.dataclass(frozen=True)
class LoopConfig:
    """Everything static about a closed-loop run (hashable; see ``docs/closed-loop.md`` for a tick's phases)."""

    sim: simulator.SimConfig = simulator.SimConfig(world=worlds.world_config("toy"))  # world kind, robot, physics
    planner_kind: str = "agr"  # a key of :data:`PLANNERS`: "agr" (AGR-Planner) or "esdf" (the ESDF baseline)
    planner: planner.PlannerConfig = PLANNER  # read by both planner kinds
    sensing: SensingConfig = SensingConfig()
    map: local_map.MapConfig = MAP  # the robot-centred local map
    unknown: UnknownConfig = UnknownConfig()  # the planner's rule for space nobody has seen
    fusion: FusionConfig = FusionConfig()
    targets: TargetConfig = TargetConfig()
    safety: SafetyConfig = SafetyConfig()
    movers: MoverConfig = MoverConfig()
    latency: LatencyConfig = LatencyConfig()
    batching: BatchingConfig = BatchingConfig()
    replan_every: int = 5  # ticks between periodic replans (0.5 s at the default tick)
    goal_radius: float = 0.5  # m; success is the robot within this of the goal
    time_limit: float = 40.0  # s; a trial still running then is a timeout

    def __post_init__(self):
        if self.planner_kind not in PLANNERS:
            raise ValueError(f"planner_kind {self.planner_kind!r} not in {sorted(PLANNERS)}")
        _check(self, positive=("goal_radius", "time_limit"), at_least_one=("replan_every",))
        reach = self.targets.horizon + self.planner.robot_radius
        if reach >= min(self.map.extent[:2]) / 2:
            raise ValueError(f"targets.horizon {self.targets.horizon} m (+ robot radius) must stay inside the local "
                             f"map's half extent {min(self.map.extent[:2]) / 2} m")

    @property
    def tick_dt(self) -> float:
        """Seconds per sensor tick (``sensing.sensor_steps`` physics steps of ``sim.dt``)."""
        return self.sensing.sensor_steps * self.sim.dt

    @property
    def num_ticks(self) -> int:
        """Ticks until the time limit."""
        return math.ceil(self.time_limit / self.tick_dt - 1e-9)

    @property
    def tracks_movers(self) -> bool:
        """Whether the loop tracks movers (the world has some and ``movers.track``)."""
        return bool(self.sim.world.n_movers) and self.movers.track

    @property
    def predicts_movers(self) -> bool:
        """Whether the planner and the checks get the tracks as predictions in time."""
        return self.tracks_movers and self.movers.predict

    @property
    def num_tracks(self) -> int:
        """How many movers the loop's tracks can hold: the world's movers (oracle) or the tracker's slots."""
        if self.movers.source == "tracker":
            return self.movers.tracker.max_tracks
        return self.sim.world.n_movers

    @property
    def num_planner_movers(self) -> int:
        """How many tracks the planner gets (K of its (K, 5) movers)."""
        return min(self.movers.max_count, self.num_tracks)


# The loop with only what the robot senses (the paper protocol's default): the forward depth camera with the D435i's
# noise, movers from the tracker built from its returns, and a grounded robot that turns to face a way behind
# instead of reversing into space its camera cannot see. Everything else is LoopConfig's.
ROBOT_SENSES = LoopConfig(
    sim=dataclasses.replace(LoopConfig().sim, control=control.ControlConfig(reverse=False)),
    sensing=SensingConfig(sensor=CAMERA, noise=sensor_noise.D435I_NOISE),
    movers=MoverConfig(source="tracker"),
)
