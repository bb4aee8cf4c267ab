"""AGR-Planner: ESDF-free, energy-aware B-spline planning for an air-ground robot (OMEGA), in JAX.

Pipeline of ``plan`` (one pure, jit- and vmap-able function):
  1. map: inflate the occupancy grid by the robot radius (out of map = occupied);
  2. front end: a minimum-jerk initial curve from the start state (p, v, a) to the goal as a uniform
     cubic B-spline (about ``ctrl_spacing`` between control points, fixed N rows with a mask); the
     energy-aware kinodynamic A* (``kinodynamic_astar``) as the guide; {p, v} pairs for the control
     points on colliding edges of the control polygon (``anchor_pairs``);
  3. back end: topological alternatives (flip v on up to ``topo_segments`` segments, 2^S candidates;
     off by default, see ``PlannerConfig``) optimised in parallel by ``vmap``
     (``bspline_optimizer.optimize``: L-BFGS with rebound, restarts and time re-allocation, or the same rounds
     with fixed work per plan, ``OptimizerConfig.back_end = "fixed"``); the
     cheapest successful candidate (cost + ``w_air_rank`` x air time) is kept; if none succeeds, the
     back end runs once more from the other initial curve (``retry_other_init``: the search's path, or
     the minimum-jerk curve when ``init_from_guide`` started from the path);
  4. result: the curve, a status code, per-term costs and the ground/air mode of each control point.

Status codes (``PlanResult.status``): 0 OK; 1 START_IN_OBSTACLE; 2 GOAL_IN_OBSTACLE; 3 NO_PATH (the
guide search failed); 4 NOT_CONVERGED (no candidate is collision-free, feasible and at the goal);
5 OFF_MAP (start or goal outside the grid). On 1, 2 and 5 the returned curve stays at the start.

``plan_with_collision`` is the same pipeline for any ``CollisionTerm``; ``planner_esdf`` uses it.
"""

from __future__ import annotations

import dataclasses

import flax.struct
import jax
import jax.numpy as jnp

from omega_jax.geometry.bspline import evaluate_bspline, fit_bspline
from omega_jax.planning import lane_pool
from omega_jax.planning.anchor_pairs import (
    PairSet,
    add_pairs,
    clearances,
    empty_pairs,
    flip_segments,
    known_collision,
    polygon_collision_points,
    segment_labels,
)
from omega_jax.planning.bspline_optimizer import OptimizerConfig, OptInput, OptResult, optimizer_loop
from omega_jax.planning.costs import CostTerms, Problem
from omega_jax.planning.inflated_map import (
    OccupancyMap,
    floor_height,
    height_above_floor,
    is_occupied,
    make_map,
    voxel_index,
)
from omega_jax.planning.kinodynamic_astar import (
    REACHED,
    KinoAstarConfig,
    KinoPath,
    SearchInput,
    search_input,
    search_loop,
)

__all__ = [
    "GOAL_IN_OBSTACLE",
    "NOT_CONVERGED",
    "NO_PATH",
    "OFF_MAP",
    "OK",
    "START_IN_OBSTACLE",
    "PairCollision",
    "PairData",
    "PlanResult",
    "PlannerConfig",
    "assemble_ground",
    "batch_maps",
    "evaluate_bspline",
    "initial_from_guide",
    "initial_min_jerk",
    "plan",
    "plan_batch",
    "plan_batch_with_collision",
    "pair_term",
    "plan_with_collision",
]

OK, START_IN_OBSTACLE, GOAL_IN_OBSTACLE, NO_PATH, NOT_CONVERGED, OFF_MAP = 0, 1, 2, 3, 4, 5


@dataclasses.dataclass(frozen=True)
class PlannerConfig:
    """All planner parameters (hashable: pass it as a static argument). Robot limits live here once and
    are copied into the search and optimiser configs (``search`` and ``optimizer`` properties).

    ``topo_segments`` 0 (one candidate) by default: under vmap every one of EGO-Swarm's 2^S flipped
    alternatives runs to the slowest one's iteration count, a large cost in time for a small gain in success
    (docs/deviations.md). ``air_margin`` 3: with two released neighbours a take-off is too late to clear
    a 0.5 m wall."""

    v_max: float = 2.0
    a_max: float = 3.0
    ground_judge: float = 0.1
    kappa_max: float = 1.0
    robot_radius: float = 0.1
    max_inflation_voxels: int = 2
    num_ctrl: int = 32
    ctrl_spacing: float = 0.4
    pair_slots: int = 4
    clearance: float = 0.3
    march_steps: int = 40
    edge_samples: int = 12
    topo_segments: int = 0
    w_air_rank: float = 1.0
    air_margin: int = 3
    init_from_guide: bool = False
    retry_other_init: bool = True
    """a failed plan is optimised once more from the other initial curve: the kinodynamic search's path after
    the minimum-jerk curve, or the reverse with ``init_from_guide`` (under vmap a batch with one failing plan
    runs up to twice the iterations)"""
    free_end: bool = False
    astar: KinoAstarConfig = KinoAstarConfig()
    solver: OptimizerConfig = OptimizerConfig()

    @property
    def search(self) -> KinoAstarConfig:
        return dataclasses.replace(self.astar, v_max=self.v_max, a_max=self.a_max, ground_judge=self.ground_judge)

    @property
    def optimizer(self) -> OptimizerConfig:
        return dataclasses.replace(self.solver, v_max=self.v_max, a_max=self.a_max, ground_judge=self.ground_judge, kappa_max=self.kappa_max)


@flax.struct.dataclass
class PlanResult:
    """control_points (N, 3) m, mask (N,), dt s, success, status (see module doc), cost (weighted) and
    terms (CostTerms, unweighted), air (N,) airborne control points, duration s, air_time s (curve
    time spent airborne), collision_free / feasible / reached (the final checks), search (KinoPath of
    the guide), iterations (L-BFGS, both attempts when retried), rebounds, restarts (of the returned attempt)."""

    control_points: jax.Array
    mask: jax.Array
    dt: jax.Array
    success: jax.Array
    status: jax.Array
    cost: jax.Array
    terms: CostTerms
    air: jax.Array
    duration: jax.Array
    air_time: jax.Array
    collision_free: jax.Array
    feasible: jax.Array
    reached: jax.Array
    search: KinoPath
    iterations: jax.Array
    rebounds: jax.Array
    restarts: jax.Array


# ----------------------------------------------------------------------------------------------
# {p, v} collision term (ESDF-free)
# ----------------------------------------------------------------------------------------------


@flax.struct.dataclass
class PairData:
    """Pairs and the guide polyline (L, 3) m they are built from."""

    pairs: PairSet
    guide: jax.Array


@dataclasses.dataclass(frozen=True)
class PairCollision:
    """EGO-Planner's collision term: j(c) on c = s_f - D_ij, C^2 piecewise cubic/quadratic."""

    clearance: float
    slots: int
    march_steps: int
    edge_samples: int
    ground_judge: float
    topo_segments: int
    air_margin: int

    def cost(self, data: PairData, m: OccupancyMap, q: jax.Array, rows: jax.Array) -> jax.Array:
        sf = self.clearance
        c = sf - clearances(data.pairs, q)
        j = jnp.where(c <= 0, 0.0, jnp.where(c <= sf, c**3, 3 * sf * c**2 - 3 * sf**2 * c + sf**3))
        return jnp.sum(jnp.where(data.pairs.valid & rows[:, None], j, 0.0))

    def new_hits(self, data: PairData, m: OccupancyMap, q: jax.Array, rows: jax.Array) -> jax.Array:
        return rows & is_occupied(m, q) & ~known_collision(data.pairs, q, m.resolution)

    def _add(self, data, m, q, needs, ground):
        pairs, ground = add_pairs(data.pairs, m, q, needs, ground, data.guide, self.ground_judge, self.march_steps, self.air_margin)
        return PairData(pairs=pairs, guide=data.guide), ground

    def on_rebound(self, data, m, q, rows, ground):
        return self._add(data, m, q, self.new_hits(data, m, q, rows), ground)

    def on_restart(self, data, m, q, rows, ground):
        return self._add(data, m, q, polygon_collision_points(m, q, rows, self.edge_samples), ground)

    def initial(self, m: OccupancyMap, q, rows, ground, guide):
        """Pairs on the colliding segments of the initial polygon, and its 2^S flipped alternatives."""
        data = PairData(pairs=empty_pairs(q.shape[0], self.slots), guide=guide)
        needs = polygon_collision_points(m, q, rows, self.edge_samples)
        data, ground = self._add(data, m, q, needs, ground)
        flipped, valid = flip_segments(data.pairs, m, q, segment_labels(needs), self.topo_segments, self.march_steps)
        return PairData(pairs=flipped, guide=jnp.broadcast_to(guide, (valid.shape[0],) + guide.shape)), valid, ground


# ----------------------------------------------------------------------------------------------
# Initial curves
# ----------------------------------------------------------------------------------------------


def _num_samples(length: jax.Array, cfg: PlannerConfig) -> jax.Array:
    return jnp.clip(jnp.ceil(length / cfg.ctrl_spacing).astype(jnp.int32) + 1, 7, cfg.num_ctrl - 2)


def _fit(samples_fn, duration, length, start_vel, start_acc, goal_vel, cfg: PlannerConfig):
    n_s = _num_samples(length, cfg)
    dt = duration / (n_s - 1)
    times = jnp.minimum(jnp.arange(cfg.num_ctrl - 2) * dt, duration)
    zero = jnp.zeros(3)
    return (*fit_bspline(samples_fn(times), n_s, dt, jnp.stack([start_vel, goal_vel, start_acc, zero])), dt)


def initial_min_jerk(start_pos, start_vel, start_acc, goal, cfg: PlannerConfig, goal_vel=None):
    """EGO's initial curve, ignoring obstacles: a quintic from (p, v, a) to (goal, goal_vel, 0) (goal_vel None:
    at rest) whose duration respects v_max and a_max for a rest-to-rest move, sampled about every
    ``ctrl_spacing`` and fitted. Returns (control_points (N, 3), mask (N,), dt)."""
    v1 = jnp.zeros(3) if goal_vel is None else goal_vel
    delta = goal - start_pos
    dist = jnp.sqrt(jnp.sum(delta**2) + 1e-12)
    t = jnp.maximum(jnp.maximum(1.875 * dist / cfg.v_max, jnp.sqrt(5.774 * dist / cfg.a_max)), 0.5)
    v0, a0 = start_vel, start_acc
    c3 = (20 * delta - (8 * v1 + 12 * v0) * t - 3 * a0 * t**2) / (2 * t**3)
    c4 = (-30 * delta + (14 * v1 + 16 * v0) * t + 3 * a0 * t**2) / (2 * t**4)
    c5 = (12 * delta - 6 * (v1 + v0) * t - a0 * t**2) / (2 * t**5)

    def samples(s):
        s = s[:, None]
        return start_pos + v0 * s + 0.5 * a0 * s**2 + c3 * s**3 + c4 * s**4 + c5 * s**5

    return _fit(samples, t, dist, start_vel, start_acc, v1, cfg)


def initial_from_guide(path: KinoPath, start_vel, start_acc, cfg: PlannerConfig, goal_vel=None):
    """TABV/AGRNav's initial curve: the guide trajectory (arriving at ``goal_vel``, None: at rest) resampled
    in time and fitted (N, 3), mask, dt."""
    g = path.samples
    length = jnp.sum(jnp.sqrt(jnp.sum((g[1:] - g[:-1]) ** 2, -1) + 1e-12))
    duration = jnp.maximum(path.duration, 0.5)
    grid = jnp.linspace(0.0, 1.0, g.shape[0]) * duration

    def samples(s):
        return jax.vmap(lambda col: jnp.interp(s, grid, col), in_axes=1, out_axes=1)(g)

    return _fit(samples, duration, length, start_vel, start_acc, jnp.zeros(3) if goal_vel is None else goal_vel, cfg)


# ----------------------------------------------------------------------------------------------
# Pipeline
# ----------------------------------------------------------------------------------------------


def _precheck(m: OccupancyMap, start_pos, goal):
    _, start_in = voxel_index(m, start_pos)
    _, goal_in = voxel_index(m, goal)
    status = jnp.where(
        ~start_in | ~goal_in,
        OFF_MAP,
        jnp.where(is_occupied(m, start_pos), START_IN_OBSTACLE, jnp.where(is_occupied(m, goal), GOAL_IN_OBSTACLE, OK)),
    )
    return status.astype(jnp.int32)


def _air_time(m, q, mask, dt, ground_judge, samples):
    t = jnp.linspace(0.0, 1.0, samples) * (jnp.sum(mask) - 3) * dt
    pos, _, _ = evaluate_bspline(q, mask, dt, t)
    return jnp.mean(height_above_floor(m, pos) > ground_judge) * t[-1]


@flax.struct.dataclass
class _Attempt:
    """One optimisation of a plan: the best candidate's result, its air time (s), and ok (it succeeded)."""

    result: OptResult
    air_time: jax.Array
    ok: jax.Array


@flax.struct.dataclass
class _Start:
    """A plan's checked inputs: the pre-check's status (OK or why not) and the start state, goal and goal
    velocity, replaced by a harmless stand-in problem (stay at the start) when it failed."""

    status: jax.Array
    pos: jax.Array
    vel: jax.Array
    acc: jax.Array
    goal: jax.Array
    goal_vel: jax.Array


def _start(m: OccupancyMap, start_pos, start_vel, start_acc, goal, goal_vel) -> _Start:
    status = _precheck(m, start_pos, goal)
    ok = status == OK
    # Failed pre-checks still run (static shapes, vmap) on the stand-in problem.
    dims = jnp.array(m.occupied.shape, jnp.float32)
    start_safe = jnp.clip(start_pos, m.origin, m.origin + dims * m.resolution - 1e-3)
    start_pos = jnp.where(ok, start_pos, start_safe)
    return _Start(
        status=status,
        pos=start_pos,
        vel=jnp.where(ok, start_vel, 0.0),
        acc=jnp.where(ok, start_acc, 0.0),
        goal=jnp.where(ok, goal, start_pos),
        goal_vel=jnp.where(ok, jnp.zeros(3) if goal_vel is None else jnp.asarray(goal_vel, jnp.float32), 0.0),
    )


def _search(m: OccupancyMap, st: _Start, movers) -> SearchInput:
    return search_input(m, st.pos, st.vel, st.goal, movers, st.goal_vel)


def _initial_curve(path: KinoPath, st: _Start, cfg: PlannerConfig, from_guide: bool):
    """The initial curve (control points (N, 3), mask (N,), dt): the search's path, or the minimum-jerk curve."""
    if from_guide:
        return initial_from_guide(path, st.vel, st.acc, cfg, st.goal_vel)
    return initial_min_jerk(st.pos, st.vel, st.acc, st.goal, cfg, st.goal_vel)


def _candidates(term, m: OccupancyMap, curve, path: KinoPath, st: _Start, cfg: PlannerConfig, movers) -> tuple[OptInput, jax.Array]:
    """The optimiser's inputs for the initial curve (q0 (N, 3), mask, dt) and its alternatives, with a leading
    candidate axis K, and which candidates are valid (K,)."""
    q0, mask, dt = curve
    ground0 = (height_above_floor(m, q0) <= cfg.ground_judge) & mask
    index = jnp.arange(cfg.num_ctrl)
    # EGO-Planner keeps the last three points (the goal at rest) fixed; EGO-Swarm frees them.
    rows = (index >= 3) & (index <= jnp.sum(mask) - (1 if cfg.free_end else 4))
    data, valid, ground = term.initial(m, assemble_ground(q0, ground0, m), rows, ground0, path.samples)
    problem = Problem(base=q0, free=rows, mask=mask, dt=dt, goal=st.goal, z_ground=floor_height(m), reference=q0, movers=movers)
    k = valid.shape[0]
    shared = OptInput(data=None, m=m, problem=problem, ground=ground, start_vel=st.vel, start_acc=st.acc)
    shared = jax.tree.map(lambda a: jnp.broadcast_to(a, (k, *jnp.shape(a))), shared)
    return shared.replace(data=data), valid


def _best(m: OccupancyMap, results: OptResult, valid: jax.Array, cfg: PlannerConfig) -> _Attempt:
    """The cheapest successful candidate (cost + ``w_air_rank`` x air time) of results (K,)."""
    air_times = jax.vmap(lambda r: _air_time(m, r.control_points, r.mask, r.dt, cfg.ground_judge, cfg.optimizer.check_samples))(results)
    score = jnp.where(results.success & valid, results.cost + cfg.w_air_rank * air_times, jnp.inf)
    best = jnp.argmin(score)
    return _Attempt(result=jax.tree.map(lambda a: a[best], results), air_time=air_times[best], ok=results.success[best] & valid[best])


def _needs_retry(st: _Start, path: KinoPath, first: _Attempt) -> jax.Array:
    # EGO-Planner's FSM retries a failed plan from another initial curve.
    return (st.status == OK) & (path.status == REACHED) & ~first.ok


def _after_retry(first: _Attempt, second: _Attempt) -> _Attempt:
    """The retry's attempt where it succeeded, else the first; iterations count both."""
    b = jax.tree.map(lambda x, y: jnp.where(second.ok, x, y), second, first)
    return b.replace(result=b.result.replace(iterations=first.result.iterations + second.result.iterations))


def _plan_result(m: OccupancyMap, st: _Start, path: KinoPath, chosen: _Attempt, cfg: PlannerConfig) -> PlanResult:
    res, ok0 = chosen.result, st.status == OK
    status = jnp.where(
        ~ok0, st.status, jnp.where(path.status != REACHED, NO_PATH, jnp.where(chosen.ok, OK, NOT_CONVERGED))
    ).astype(jnp.int32)
    q = jnp.where(ok0, res.control_points, st.pos)
    air = (height_above_floor(m, q) > cfg.ground_judge) & res.mask
    return PlanResult(
        control_points=q,
        mask=res.mask,
        dt=res.dt,
        success=status == OK,
        status=status,
        cost=res.cost,
        terms=res.terms,
        air=air,
        duration=(jnp.sum(res.mask) - 3) * res.dt,
        air_time=jnp.where(ok0, chosen.air_time, 0.0),
        collision_free=res.collision_free,
        feasible=res.feasible,
        reached=res.reached,
        search=path,
        iterations=res.iterations,
        rebounds=res.rebounds,
        restarts=res.restarts,
    )


def run_pipeline(term, m: OccupancyMap, start_pos, start_vel, start_acc, goal, config: PlannerConfig, loop: lane_pool.Loop,
                 movers: jax.Array | None = None, goal_vel: jax.Array | None = None):
    """The planning pipeline's steps with back end ``loop`` (``optimizer_loop`` or a variant of it): pre-check,
    search, candidates, best candidate, retry from the other initial curve. Returns (start, search path, chosen
    attempt); ``plan_with_collision`` turns them into its result."""
    cfg = config
    movers = None if movers is None else jnp.asarray(movers, jnp.float32)
    st = _start(m, start_pos, start_vel, start_acc, goal, goal_vel)
    path = lane_pool.run(search_loop(cfg.search), _search(m, st, movers))

    def attempt(from_guide: bool) -> _Attempt:
        xs, valid = _candidates(term, m, _initial_curve(path, st, cfg, from_guide), path, st, cfg, movers)
        # One candidate (the default) runs unbatched: under vmap, even of size 1, every while loop's predicate is
        # batched, so each iteration selects all loop-carried arrays and each cond runs both branches.
        if valid.shape[0] == 1:
            results = jax.tree.map(lambda a: a[None], lane_pool.run(loop, jax.tree.map(lambda a: a[0], xs)))
        else:
            results = jax.vmap(lambda x: lane_pool.run(loop, x))(xs)
        return _best(m, results, valid, cfg)

    chosen = attempt(cfg.init_from_guide)
    if cfg.retry_other_init:
        chosen = lane_pool.when(_needs_retry(st, path, chosen), lambda a: _after_retry(a, attempt(not cfg.init_from_guide)), chosen)
    return st, path, chosen


def plan_with_collision(term, m: OccupancyMap, start_pos, start_vel, start_acc, goal, config: PlannerConfig,
                        movers: jax.Array | None = None, goal_vel: jax.Array | None = None) -> PlanResult:
    """The planning pipeline on an inflated map with any collision term (see ``plan``)."""
    st, path, chosen = run_pipeline(term, m, start_pos, start_vel, start_acc, goal, config,
                                    optimizer_loop(term, config.optimizer), movers, goal_vel)
    return _plan_result(m, st, path, chosen, config)


def _run_some(loop: lane_pool.Loop, xs, which: jax.Array, **pool):
    """``run(loop, xs[i])`` for the items where ``which`` (N,) holds, zeros elsewhere: those items are moved to
    the front and the pool runs only them (``lane_pool.run_pooled`` with a traced count and the ``pool``
    keywords)."""
    n = which.shape[0]
    (order,) = jnp.nonzero(which, size=n, fill_value=0)
    count = jnp.sum(which)
    done = lane_pool.run_pooled(loop, jax.tree.map(lambda a: a[order], xs), count=count, **pool)
    slots = jnp.where(jnp.arange(n) < count, order, n)
    return jax.tree.map(lambda z, r: z.at[slots].set(r, mode="drop"), jax.tree.map(jnp.zeros_like, done), done)


def plan_batch_with_collision(term, m: OccupancyMap, start_pos, start_vel, start_acc, goal, config: PlannerConfig,
                              movers: jax.Array | None = None, goal_vel: jax.Array | None = None, *,
                              pool_size: int = 1024, harvest: int | None = None, harvest_when: int | None = None,
                              rare_when: int | None = None, active: jax.Array | None = None) -> PlanResult:
    """``vmap(plan_with_collision)`` over a leading batch axis B of every input, with the search and the
    optimiser run through pools of ``pool_size`` lanes (``lane_pool.run_pooled``): a lane whose search or
    optimisation has ended takes the next one, and only failed plans are optimised again. The batch's time then
    follows the mean plan, not the slowest. The vmap's results at equal width (to the bit on the tests' problems;
    XLA rounds the last bit differently at other widths, and may in other programs: docs/numerics.md, "Separately
    compiled programs agree only to rounding"). The second attempt's inputs are built for every plan, a small
    vmapped cost; only the failed plans' optimisations run.

    active (B,) bool or None (all): only these plans are searched and optimised; the others' results are zeros
    (a closed loop's worlds that need no new plan this tick cost the pools nothing). harvest, harvest_when,
    rare_when: as ``lane_pool.run_pooled``'s (they change the time, never the results); the optimiser's rare step
    is a rebound round's end."""
    cfg = config
    pool = dict(pool_size=pool_size, harvest=harvest, harvest_when=harvest_when, rare_when=rare_when)
    movers = None if movers is None else jnp.asarray(movers, jnp.float32)
    st = jax.vmap(_start)(m, start_pos, start_vel, start_acc, goal, goal_vel)
    b = st.status.shape[0]
    active = jnp.ones(b, bool) if active is None else jnp.asarray(active, bool)
    searches = jax.vmap(_search)(m, st, movers)
    path = _run_some(search_loop(cfg.search), searches, active, **pool)
    loop = optimizer_loop(term, cfg.optimizer)

    def attempt(from_guide: bool, which: jax.Array) -> _Attempt:
        def inputs(m, path, st, mv):
            return _candidates(term, m, _initial_curve(path, st, cfg, from_guide), path, st, cfg, mv)

        xs, valid = jax.vmap(inputs)(m, path, st, movers)  # (B, K, ...)
        k = valid.shape[1]
        flat = jax.tree.map(lambda a: a.reshape((b * k, *a.shape[2:])), xs)
        results = _run_some(loop, flat, jnp.repeat(which, k), **pool)
        results = jax.tree.map(lambda a: a.reshape((b, k, *a.shape[1:])), results)
        return jax.vmap(lambda m, r, v: _best(m, r, v, cfg))(m, results, valid)

    chosen = attempt(cfg.init_from_guide, active)
    if cfg.retry_other_init:
        retry = active & jax.vmap(_needs_retry)(st, path, chosen)
        merged = jax.vmap(_after_retry)(chosen, attempt(not cfg.init_from_guide, retry))
        chosen = jax.tree.map(lambda x, y: jnp.where(retry.reshape((b,) + (1,) * (x.ndim - 1)), x, y), merged, chosen)
    res = jax.vmap(lambda m, st, p, c: _plan_result(m, st, p, c, cfg))(m, st, path, chosen)
    return jax.tree.map(lambda a: jnp.where(active.reshape((b,) + (1,) * (a.ndim - 1)), a, jnp.zeros_like(a)), res)


def assemble_ground(q: jax.Array, ground: jax.Array, m: OccupancyMap) -> jax.Array:
    """Control points (N, 3) with the ground ones put on the floor."""
    return q.at[:, 2].set(jnp.where(ground, floor_height(m), q[:, 2]))


def pair_term(config: PlannerConfig) -> PairCollision:
    """The {p, v} collision term configured from ``config``."""
    return PairCollision(
        clearance=config.clearance,
        slots=config.pair_slots,
        march_steps=config.march_steps,
        edge_samples=config.edge_samples,
        ground_judge=config.ground_judge,
        topo_segments=config.topo_segments,
        air_margin=config.air_margin,
    )


def plan(occupancy, origin, resolution, start_pos, start_vel, start_acc, goal, config: PlannerConfig = PlannerConfig(),
         movers=None, goal_vel=None) -> PlanResult:
    """Plan from the start state to ``goal`` on a raw occupancy grid.

    occupancy (X, Y, Z) bool/uint8 (non-zero = occupied, not yet inflated); origin (3,) m; resolution () m;
    start_pos, start_vel, start_acc, goal (3,) in m, m/s, m/s^2. ``config`` is static under jit.
    movers (M, 5) or None: moving obstacles predicted at constant velocity (x, y m at the start time, vx, vy
    m/s, collision radius m: theirs plus the robot's); the back end keeps the curve clear of them in time
    (``costs.dynamic_cost``) and its checks test them; the kinodynamic search avoids them in time.
    goal_vel (3,) m/s or None (at rest): the velocity at the goal (EGO-Swarm's local target velocity: a robot
    replanning toward a receding target need not brake for each); the curve's end rows keep it.
    """
    m = make_map(occupancy, origin, resolution, config.robot_radius, config.max_inflation_voxels)
    start_pos, start_vel, start_acc, goal = (jnp.asarray(a, jnp.float32) for a in (start_pos, start_vel, start_acc, goal))
    return plan_with_collision(pair_term(config), m, start_pos, start_vel, start_acc, goal, config, movers, goal_vel)


def batch_maps(occupancy, origin, resolution, config: PlannerConfig) -> OccupancyMap:
    """Inflated maps (leading axis B) of raw grids occupancy (B, X, Y, Z), origins (B, 3) m, resolutions (B,) m."""
    return jax.vmap(lambda o, org, r: make_map(o, org, r, config.robot_radius, config.max_inflation_voxels))(
        occupancy, origin, resolution)


def plan_batch(occupancy, origin, resolution, start_pos, start_vel, start_acc, goal, config: PlannerConfig = PlannerConfig(),
               movers=None, goal_vel=None, *, pool_size: int = 1024, harvest: int | None = None,
               harvest_when: int | None = None, rare_when: int | None = None,
               active: jax.Array | None = None) -> PlanResult:
    """``vmap(plan)`` over a leading batch axis B of every input (occupancy (B, X, Y, Z), origin (B, 3), resolution
    (B,), ...), through lane pools (``plan_batch_with_collision``, which says what ``active`` does): for large
    batches of plans whose lengths differ."""
    cfg = config
    m = batch_maps(occupancy, origin, resolution, cfg)
    start_pos, start_vel, start_acc, goal = (jnp.asarray(a, jnp.float32) for a in (start_pos, start_vel, start_acc, goal))
    return plan_batch_with_collision(pair_term(cfg), m, start_pos, start_vel, start_acc, goal, cfg, movers, goal_vel,
                                     pool_size=pool_size, harvest=harvest, harvest_when=harvest_when,
                                     rare_when=rare_when, active=active)
