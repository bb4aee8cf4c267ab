"""The state the closed loop carries per world: physics, local map, trajectory, outcome, statistics, the last
planner call and the mover tracker's memory; and the per-tick trace.

Every leaf of :class:`WorldState` has a leading world axis W in the loop (shapes below are one world's).
"""

from __future__ import annotations

import functools

import flax.struct
import jax
import jax.numpy as jnp

from omega_jax.loop.config import LoopConfig
from omega_jax.loop.policy import hold_spline
from omega_jax.loop.tracking import Tracks, no_tracks
from omega_jax.mapping import local_map, tracker
from omega_jax.planning import planner
from omega_jax.sim import control, simulator, worlds

__all__ = ["OUTCOMES", "RUNNING", "SUCCESS", "COLLISION", "TIMEOUT", "NUMERICAL", "STATUS_COUNT", "PlanProblem",
           "Pending", "PendingPrediction", "Stats", "WorldState", "Trace", "layout_key", "init_world"]

OUTCOMES = ("running", "success", "collision", "timeout", "numerical")
RUNNING, SUCCESS, COLLISION, TIMEOUT, NUMERICAL = range(len(OUTCOMES))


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


STATUS_COUNT = planner.OFF_MAP + 1  # planner status codes 0 (OK) .. OFF_MAP


@flax.struct.dataclass
class Stats:
    """What a world's run has done so far, all scalars (int32 counters unless a unit is given).

    path_length: m driven or flown; air_time: s above the airborne height; replans: planner calls; plan_failures:
    calls that gave no plan; guide_plans: search paths tracked instead (``SafetyConfig.guide_fallback``); escapes:
    plans started from a free point beside a robot inside the inflated map; statuses (S,): planner calls per
    ``planner`` status code; nan_plans: calls with non-finite output; unsafe: ticks whose trajectory crossed the
    map or a mover's prediction; stops: emergency stops; perceptions: network runs fused into the map;
    nan_perceptions: those with non-finite logits; waited: s the trajectory's clock lost waiting for the robot to
    turn (``SafetyConfig.wait_turn``).
    """

    path_length: jax.Array
    air_time: jax.Array
    replans: jax.Array
    plan_failures: jax.Array
    guide_plans: jax.Array
    escapes: jax.Array
    statuses: jax.Array
    nan_plans: jax.Array
    unsafe: jax.Array
    stops: jax.Array
    perceptions: jax.Array
    nan_perceptions: jax.Array
    waited: jax.Array

    @classmethod
    def zeros(cls) -> Stats:
        """A run that has done nothing yet."""
        zero, i = jnp.asarray(0.0, jnp.float32), jnp.asarray(0, jnp.int32)
        return cls(path_length=zero, air_time=zero, replans=i, plan_failures=i, guide_plans=i, escapes=i,
                   statuses=jnp.zeros(STATUS_COUNT, jnp.int32), nan_plans=i, unsafe=i, stops=i, perceptions=i,
                   nan_perceptions=i, waited=zero)


@flax.struct.dataclass
class Pending:
    """A planner answer not yet in effect (``LatencyConfig.planner`` > 0): the trajectory it gives and the time t0
    () s from which the controller tracks it (inf: none pending; the spline's time origin is t0)."""

    spline: control.Spline
    t0: jax.Array

    @property
    def active(self) -> jax.Array:
        """() bool: an answer is pending."""
        return jnp.isfinite(self.t0)


@flax.struct.dataclass
class PendingPrediction:
    """A completion run not yet in the map (``LatencyConfig.perception`` > 0): obstacle (X, Y, Z) bool and
    covered (X, Y, Z) bool in the local map of corner origin (3,) m at the run, fuse () bool (the run's scan may
    enter the map), due () s (inf: none pending)."""

    obstacle: jax.Array
    covered: jax.Array
    origin: jax.Array
    fuse: jax.Array
    due: jax.Array

    @property
    def active(self) -> jax.Array:
        """() bool: a run is pending."""
        return jnp.isfinite(self.due)


@flax.struct.dataclass
class WorldState:
    """One world of the loop.

    sim: physics (MJX data, layout, energy, clearance); map: the robot's local map; spline: the trajectory tracked,
    started at plan_t0 () s; outcome: an :data:`OUTCOMES` code () int32 and t_end () s when it was decided (the moving
    time of a success); failure_streak () int32: failed plans since the last success (the next local target skips
    that many candidates); stats: :class:`Stats`; problem: the last planner call's inputs; tracks: the mover
    tracker's memory (``loop.tracking.Tracks`` of the oracle, or ``mapping.tracker.TrackState``); pending: the
    planner's answer not yet in effect (:class:`Pending`; None without planner latency); key: the sensor noise's
    PRNG key (None without noise); pending_prediction: the completion run not yet in the map
    (:class:`PendingPrediction`; None without perception latency).
    """

    sim: simulator.SimState
    map: local_map.LocalMap
    spline: control.Spline
    plan_t0: jax.Array
    outcome: jax.Array
    t_end: jax.Array
    failure_streak: jax.Array
    stats: Stats
    problem: PlanProblem
    tracks: Tracks | tracker.TrackState
    pending: Pending | None = None
    key: jax.Array | None = None
    pending_prediction: PendingPrediction | None = None


@flax.struct.dataclass
class Trace:
    """Per tick of a run (leading axes ticks, W): robot pos (3,) m, orientation quat (4,) (w, x, y, z), airborne ()
    bool, outcome () code."""

    pos: jax.Array
    quat: jax.Array
    airborne: jax.Array
    outcome: jax.Array


def _no_tracks(cfg: LoopConfig) -> Tracks | tracker.TrackState:
    if cfg.tracks_movers and cfg.movers.source == "tracker":
        return tracker.init_tracks(cfg.movers.tracker)
    return no_tracks(cfg.sim.world.n_movers)


def _no_pending(cfg: LoopConfig, start: jax.Array) -> Pending | None:
    if cfg.latency.planner == 0:
        return None
    return Pending(hold_spline(cfg, start, jnp.asarray(True)), jnp.asarray(jnp.inf, jnp.float32))


def _no_pending_prediction(cfg: LoopConfig, origin: jax.Array) -> PendingPrediction | None:
    if cfg.latency.perception == 0:
        return None
    never = jnp.zeros(cfg.map.shape, bool)
    return PendingPrediction(never, never, origin, jnp.asarray(False), jnp.asarray(jnp.inf, jnp.float32))


def layout_key(layout: worlds.Layout) -> jax.Array:
    """A PRNG key that depends only on the layout's start and goal: every method run on the same layout draws the
    same sensor noise (common random numbers for paired comparisons), wherever the layout sits in a batch."""
    bits = jax.lax.bitcast_convert_type(jnp.concatenate([layout.start, layout.goal]).astype(jnp.float32), jnp.uint32)
    return jax.random.key_data(functools.reduce(jax.random.fold_in, bits, jax.random.key(0)))


def init_world(cfg: LoopConfig, s: simulator.Sim, layout: worlds.Layout) -> WorldState:
    """A world at rest at its start with an empty map and a hold trajectory (the first tick plans)."""
    state = simulator.reset(s, layout)
    start = layout.start
    zero = jnp.asarray(0.0, jnp.float32)
    m = local_map.empty_map(cfg.map, start.at[2].set(0.0))
    movers = jnp.zeros((cfg.num_planner_movers, 5)) if cfg.predicts_movers else None
    zeros = jnp.zeros(3)
    problem = PlanProblem(jnp.zeros(cfg.map.shape, bool), m.origin, start, zeros, zeros, start, zeros, movers)
    i = jnp.asarray(0, jnp.int32)
    return WorldState(sim=state, map=m, spline=hold_spline(cfg, start, jnp.asarray(True)), plan_t0=zero, outcome=i,
                      t_end=zero, failure_streak=i, stats=Stats.zeros(), problem=problem,
                      tracks=_no_tracks(cfg), pending=_no_pending(cfg, start),
                      key=layout_key(layout) if cfg.sensing.noise.active else None,
                      pending_prediction=_no_pending_prediction(cfg, m.origin))
