"""The replanning step of the loop: the safety check, the planner call when one is due, and what its answer does to
the world; and the planner's timing as the loop calls it.

Inside the jitted tick the planner runs through ``lax.map`` with ``BatchingConfig.plan_batch`` worlds at a time (1 =
one world after another: under vmap every ``while_loop`` of the planner runs until its slowest lane and both sides
of every ``cond`` execute, which makes batches slower than single plans on a CPU), where a world that needs no
replan skips the planner; or, with ``BatchingConfig.plan_pool``, through the batched planner's lane pools, which run
only the worlds that replan, each lane taking the next plan as its last one ends.
"""

from __future__ import annotations

import functools
import time

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from omega_jax.loop import policy
from omega_jax.loop.config import BATCH_PLANNERS, PLANNERS, BatchingConfig, LoopConfig
from omega_jax.loop.state import RUNNING, PlanProblem, WorldState
from omega_jax.loop.tracking import Movers
from omega_jax.mapping import local_map
from omega_jax.planning import inflated_map, kinodynamic_astar, planner
from omega_jax.sim import control

__all__ = ["Motion", "plan_start", "replan_world", "replan_pooled", "replan_worlds", "planning_latency", "planning_times"]


def _plan(cfg: LoopConfig, problem: PlanProblem) -> planner.PlanResult:
    p = problem
    return PLANNERS[cfg.planner_kind](p.occupancy, p.origin, cfg.map.resolution, p.start_pos, p.start_vel,
                                      p.start_acc, p.goal, cfg.planner, p.movers, p.goal_vel)


def _plan_some(cfg: LoopConfig, problems: PlanProblem, active: jax.Array) -> planner.PlanResult:
    """The plans (leading axis W) of ``problems`` where ``active`` (W,), zeros elsewhere, through the batched
    planner's pools of ``batching.plan_pool`` lanes."""
    p = problems
    resolution = jnp.full(active.shape, cfg.map.resolution, jnp.float32)
    return BATCH_PLANNERS[cfg.planner_kind](p.occupancy, p.origin, resolution, p.start_pos, p.start_vel, p.start_acc,
                                            p.goal, cfg.planner, p.movers, p.goal_vel, pool_size=cfg.batching.plan_pool,
                                            active=active)


@flax.struct.dataclass
class Motion:
    """The part of a world's physics the planner step reads: qpos, qvel, t () s, goal (3,) m, movers (None
    without mover prediction)."""

    qpos: jax.Array
    qvel: jax.Array
    t: jax.Array
    goal: jax.Array
    movers: Movers | None = None


def plan_start(cfg: LoopConfig, spline: control.Spline, plan_t0: jax.Array, qpos: jax.Array, qvel: jax.Array,
               t: jax.Array):
    """Planner start (pos (3,) m, vel (3,) m/s, acc (3,) m/s^2) and whether the robot is on the ground, for a robot
    at ``qpos[:3]`` moving at ``qvel[:3]`` at time t (s) on ``spline`` (started at ``plan_t0``). The measured state
    with the reference acceleration; or, with planner latency L, the trajectory's reference L s ahead, where the
    robot will be when the answer takes effect (EGO-Planner's start on its trajectory ahead), unless the robot is
    more than ``safety.track_error`` m from its reference now: then its measured state at rest acceleration (a plan
    from where the robot is not would be checked against movers and walls at the wrong place). On the ground z is the driving height
    and vertical velocity zero."""
    pos, vel = qpos[:3], qvel[:3]
    ts = t - plan_t0
    ref = control.reference_at(spline, ts + cfg.latency.planner)
    acc = ref.acc
    if cfg.latency.planner > 0:
        on_track = jnp.asarray(True)
        if cfg.safety.track_error > 0:
            on_track = jnp.linalg.norm(control.reference_at(spline, ts).pos - pos) <= cfg.safety.track_error
        pos, vel = jnp.where(on_track, ref.pos, pos), jnp.where(on_track, ref.vel, vel)
        acc = jnp.where(on_track, ref.acc, 0.0)
    wheel = cfg.sim.robot.wheel_radius
    ground = pos[2] < wheel + cfg.planner.ground_judge
    pos = jnp.where(ground, pos.at[2].set(wheel), pos)
    vel = jnp.where(ground, vel.at[2].set(0.0), vel)
    acc = jnp.where(ground, acc.at[2].set(0.0), acc)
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


def _replan_request(cfg: LoopConfig, ws: WorldState, motion: Motion, periodic: jax.Array) -> _Request:
    """Safety check of one world whose physics is ``motion`` (``ws.sim`` is not read: mapped loops slice every
    leaf, and MJX data has empty ones) and, when a plan is due, its problem."""
    occ, origin, predicted = policy.planner_inputs(cfg, ws.map, motion.movers, motion.qpos[:3])
    om = policy.inflated_grid(cfg, occ, origin)
    unsafe = policy.trajectory_unsafe(cfg, om, ws.spline, motion.t - ws.plan_t0, predicted)
    need = (periodic | unsafe) & (ws.outcome == RUNNING)
    if ws.pending is not None:  # one planner call at a time: none while an answer is pending
        need &= ~ws.pending.active
    pos, vel, acc, ground = plan_start(cfg, ws.spline, ws.plan_t0, motion.qpos, motion.qvel, motion.t)
    start = policy.escape_start(cfg, om, pos, motion.goal)
    escaped = jnp.any(start != pos)
    vel, acc = jnp.where(escaped, 0.0, vel), jnp.where(escaped, 0.0, acc)
    target = policy.local_target(cfg, om, start, motion.goal, ws.failure_streak, predicted, local_map.known(ws.map))
    target_vel = policy.target_velocity(cfg, om, target, motion.goal)
    problem = PlanProblem(occ, origin, start, vel, acc, target, target_vel, predicted)
    return _Request(need, problem, om, unsafe, ground, escaped)


def _replan_apply(cfg: LoopConfig, ws: WorldState, t: jax.Array, req: _Request, res: planner.PlanResult) -> WorldState:
    """The world at time t (s) after the planner answered its request with ``res`` (read only if ``req.need``):
    its spline, plan_t0, counters and problem updated."""
    need, unsafe, om, problem = req.need, req.unsafe, req.om, req.problem
    start, predicted = problem.start_pos, problem.movers
    finite = jnp.all(jnp.isfinite(res.control_points)) & jnp.isfinite(res.dt)
    planned = policy.spline_from_plan(res)
    use_guide = jnp.asarray(False)
    if cfg.safety.guide_fallback:
        guide = policy.spline_from_guide(cfg, res.search, inflated_map.floor_height(om))
        use_guide = (need & ~(res.success & finite) & (res.search.status == kinodynamic_astar.REACHED)
                     & jnp.all(jnp.isfinite(res.search.samples)) & policy.spline_clear(cfg, om, guide))
        planned = jax.tree.map(lambda a, b: jnp.where(use_guide, a, b), guide, planned)
    ok = need & ((res.success & finite) | use_guide)
    stop = need & ~ok & unsafe
    hold, hold_ground = policy.hold_point(cfg, om, start, req.ground, predicted)
    spline = jax.tree.map(lambda a, b, c: jnp.where(ok, a, jnp.where(stop, b, c)),
                          planned, policy.hold_spline(cfg, hold, hold_ground, start), ws.spline)
    i32 = lambda x: x.astype(jnp.int32)  # noqa: E731
    st = ws.stats
    stats = st.replace(
        replans=st.replans + i32(need),
        plan_failures=st.plan_failures + i32(need & ~ok),
        statuses=st.statuses.at[res.status].add(i32(need)),
        guide_plans=st.guide_plans + i32(use_guide),
        escapes=st.escapes + i32(need & req.escaped),
        nan_plans=st.nan_plans + i32(need & ~finite),
        unsafe=st.unsafe + i32(unsafe & (ws.outcome == RUNNING)),
        stops=st.stops + i32(stop),
    )
    if ws.pending is not None:  # the answer takes effect after the planner's latency
        answer = jax.tree.map(lambda a, b: jnp.where(ok, a, b), planned, policy.hold_spline(cfg, hold, hold_ground, start))
        pending = ws.pending.replace(
            spline=jax.tree.map(lambda a, b: jnp.where(ok | stop, a, b), answer, ws.pending.spline),
            t0=jnp.where(ok | stop, t + cfg.latency.planner, ws.pending.t0))
        return ws.replace(failure_streak=jnp.where(ok, 0, ws.failure_streak + i32(need)), stats=stats,
                          problem=jax.tree.map(lambda a, b: jnp.where(need, a, b), problem, ws.problem),
                          pending=pending)
    return ws.replace(
        spline=spline,
        plan_t0=jnp.where(ok | stop, t, ws.plan_t0),
        failure_streak=jnp.where(ok, 0, ws.failure_streak + i32(need)),
        stats=stats,
        problem=jax.tree.map(lambda a, b: jnp.where(need, a, b), problem, ws.problem),
    )


def replan_world(cfg: LoopConfig, ws: WorldState, motion: Motion, periodic: jax.Array) -> WorldState:
    """Safety check and, when due, a planner call for one world (see ``_replan_request``)."""
    req = _replan_request(cfg, ws, motion, periodic)
    plan = functools.partial(_plan, cfg)
    blank = jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), jax.eval_shape(plan, req.problem))
    res = jax.lax.cond(req.need, plan, lambda _: blank, req.problem)
    return _replan_apply(cfg, ws, motion.t, req, res)


def replan_pooled(cfg: LoopConfig, ws: WorldState, motion: Motion, periodic: jax.Array) -> WorldState:
    """``replan_world`` of every world (leading axis W), the planner calls of the worlds that need one run
    together through the batched planner's lane pools (``batching.plan_pool`` lanes)."""
    req = jax.vmap(lambda w, mo: _replan_request(cfg, w, mo, periodic))(ws, motion)
    res = _plan_some(cfg, req.problem, req.need)
    return jax.vmap(functools.partial(_replan_apply, cfg))(ws, motion.t, req, res)


def replan_worlds(cfg: LoopConfig, ws: WorldState, motion: Motion, periodic: jax.Array) -> WorldState:
    """The replanning step of every world (leading axis W; ``ws.sim`` must be None, ``motion`` holds the physics
    it reads): through the lane pools with ``batching.plan_pool``, else ``batching.plan_batch`` worlds at a time."""
    if cfg.batching.plan_pool:
        return replan_pooled(cfg, ws, motion, periodic)
    return _map_worlds(cfg, lambda args: replan_world(cfg, *args, periodic), (ws, motion))


def _map_worlds(cfg: LoopConfig, fn, xs):
    """``fn`` over the leading (world) axis of ``xs`` as the loop runs its planner: one vmap
    (``batching.plan_batch`` 0) or ``lax.map`` with ``batching.plan_batch`` worlds at a time. 1 means no batching at
    all: a batch of one would still be a vmap, and under vmap every ``while_loop`` predicate is batched (which slows
    the planner on a CPU)."""
    if cfg.batching.plan_batch == 0:
        return jax.vmap(fn)(xs)
    return jax.lax.map(fn, xs, batch_size=None if cfg.batching.plan_batch == 1 else cfg.batching.plan_batch)


@functools.cache
def _planner_runner(cfg: LoopConfig):
    if cfg.batching.plan_pool:
        return jax.jit(lambda p: _plan_some(cfg, p, jnp.ones(p.start_pos.shape[0], bool)))
    plan = functools.partial(_plan, cfg)
    return jax.jit(lambda p: _map_worlds(cfg, plan, p))


def _median_call_s(run, problems: PlanProblem, repeats: int) -> float:
    """Median wall time (s) of ``repeats`` calls of ``run`` on ``problems`` after a first (compiling) one, each
    ended by ``block_until_ready``."""
    jax.block_until_ready(run(problems))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(run(problems))
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def _timed_runner(cfg: LoopConfig, batching: BatchingConfig):
    # The planner reads only these fields: one compilation serves every world kind.
    return _planner_runner(LoopConfig(planner=cfg.planner, planner_kind=cfg.planner_kind, map=cfg.map,
                                      batching=batching, targets=cfg.targets))


def planning_latency(cfg: LoopConfig, problems: PlanProblem, repeats: int = 3) -> float:
    """Median wall time (ms) per plan of the loop's planner on ``problems`` (leading axis W), called exactly as in
    the loop (``lax.map`` with ``batching.plan_batch`` worlds at a time, one vmap, or the pools of
    ``batching.plan_pool`` lanes), after compilation, each call ended by ``block_until_ready``. The compiled planner
    is shared by every loop config with the same planner."""
    run = _timed_runner(cfg, cfg.batching)
    return 1e3 * _median_call_s(run, problems, repeats) / problems.start_pos.shape[0]


def planning_times(cfg: LoopConfig, problems: PlanProblem, repeats: int = 3) -> np.ndarray:
    """(W,) wall time (ms) of one call of the loop's planner on each of ``problems`` (leading axis W) alone, the
    median of ``repeats`` calls after compilation, each ended by ``block_until_ready``: one robot's planning
    latency, comparable between planners on the same problems."""
    run = _timed_runner(cfg, BatchingConfig(plan_batch=1))
    return np.array([1e3 * _median_call_s(run, jax.tree.map(lambda a, w=w: a[w:w + 1], problems), repeats)
                     for w in range(problems.start_pos.shape[0])])
