"""Gradient-based B-spline optimisation (EGO-Planner's back end) with a pluggable collision term.

Cost (``omega_jax.planning.costs``: the terms, their shapes and units; one pure function, every gradient by
``jax.grad``):
    J = ls Js + lc' Jc + lf Jf + lt Jt + ln Jn + ld Jd      (rebound stage)
    J = ls Js + lfit Jfit + lf Jf + ln Jn + ld Jd           (refine stage, after time re-allocation)
Jc is the collision term (EGO's {p, v} barrier or the ESDF baseline's distance penalty: a ``CollisionTerm``); Jd
sets each control point, at its knot time, against each mover's predicted position. The final check samples movers
in time too.

Variables: control points 3..n-1 (the first three encode the start state); ground points keep z on
the floor (``jnp.where`` on the variable, so their z gradient is exactly zero).

Solver: ``optax.lbfgs`` with its zoom line search (``omega_jax.planning.linesearch``: optax's steps, one cost evaluation per
iteration under vmap), stopped by the LBFGS-Lite criterion |g| < eps max(1, |x|),
the iteration cap, or a rebound (a point newly in collision once the curve is smooth enough). Rounds:
rebound -> new pairs and resume; converged -> check the curve for collisions: hit in the first segment
fails, another hit restarts with lc' doubled (at most ``max_restarts``), none succeeds. Then time
re-allocation if the feasibility ratio exceeds 1 + tol. All of it is one ``lax.while_loop`` of L-BFGS
iterations (see "Solver" below: what that buys under ``vmap``).

``OptimizerConfig.back_end = "fixed"`` swaps the solver for one of fixed work (see "Fixed-work back end"
below): the same cost, rounds, checks and statuses, each round a fixed number of damped Newton steps
(``newton``) with a line search of fixed work, so a vmapped batch of plans has no divergent control flow.

The cost's public names (``Problem``, ``CostTerms``, ``CollisionTerm``, ``cost_terms``, the terms, ...) are
re-exported here from ``costs``.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import optax

from omega_jax.geometry.bspline import evaluate_bspline, num_valid, retime_bspline
from omega_jax.planning.costs import (
    CollisionTerm,
    CostTerms,
    Problem,
    assemble,
    cost_terms,
    curvature_cost,
    dynamic_cost,
    feasibility_cost,
    feasibility_ratio,
    fitness_cost,
    ground_curvatures,
    smoothness_cost,
    terminal_cost,
    variable_mask,
    weighted_cost,
)
from omega_jax.planning.inflated_map import OccupancyMap, is_occupied
from omega_jax.planning.lane_pool import Loop, run, select, when
from omega_jax.planning.linesearch import scale_by_zoom_linesearch
from omega_jax.planning.movers import dynamic_hits
from omega_jax.planning.newton import newton_step

__all__ = [
    "CollisionTerm",
    "CostTerms",
    "FixedWork",
    "OptInput",
    "OptResult",
    "OptimizerConfig",
    "Problem",
    "assemble",
    "check_trajectory",
    "cost_terms",
    "curvature_cost",
    "dynamic_cost",
    "feasibility_cost",
    "feasibility_ratio",
    "fitness_cost",
    "ground_curvatures",
    "optimize",
    "optimizer_loop",
    "smoothness_cost",
    "terminal_cost",
    "weighted_cost",
    "when",
]

RUNNING, SUCCESS, FAILED = 0, 1, 2


@dataclasses.dataclass(frozen=True)
class FixedWork:
    """The fixed-work back end's schedule (``OptimizerConfig.back_end = "fixed"``): every plan runs ``rounds``
    rebound rounds of ``steps`` damped Newton steps each (``newton.newton_step``: dense Hessian, a line search of
    ``backtracks`` step sizes tried at once, steepest descent where the Newton direction does not descend), then
    ``refine_steps`` such steps in the refine stage; Tikhonov ``damping`` relative to max |diag H|. ``rounds`` is
    the fixed back end's ``max_rounds``: a plan with no verdict after them fails. ``hessian_band``: the cost's
    Hessian couples only control points at most this many rows apart (3 for the jerk over four rows, every other
    term of ``costs`` over three or fewer, the collision terms per point), so it is computed from
    (2 band + 1) x 3 Hessian-vector products (``newton.banded_hessian``); None: the dense Hessian (3N products),
    for a collision term that couples points further apart."""

    rounds: int = 6
    steps: int = 6
    refine_steps: int = 3
    damping: float = 1e-6
    backtracks: int = 12
    hessian_band: int | None = 3


@dataclasses.dataclass(frozen=True)
class OptimizerConfig:
    """Back-end parameters (m, s, m/s, m/s^2, 1/m); EGO-Planner defaults where it has one, except
    g_epsilon: EGO's 0.01 (relative to |x|, the whole curve) stops early enough that ulp-level
    differences (batched vs single kernels) move the result by decimetres; 0.001 makes it reproducible."""

    v_max: float = 2.0
    a_max: float = 3.0
    kappa_max: float = 1.0
    ground_judge: float = 0.1
    lambda_smooth: float = 1.0
    lambda_collision: float = 0.5
    lambda_feasibility: float = 0.1
    lambda_terminal: float = 1.0
    lambda_curvature: float = 1.0
    lambda_fitness: float = 1.0
    lambda_dynamic: float = 1.0
    mover_margin: float = 0.3
    """the dynamic term pushes control points this far (m) beyond a mover's collision radius"""
    lbfgs_memory: int = 16
    max_iterations: int = 150
    g_epsilon: float = 0.001
    linesearch_steps: int = 12
    refine_iterations: int = 40
    refine_g_epsilon: float = 0.001
    max_rounds: int = 6
    max_restarts: int = 3
    max_total_iterations: int = 300
    """L-BFGS iterations of one optimisation, all rounds and the refine stage together (a plan retried from its
    other initial curve, ``PlannerConfig.retry_other_init``, gets a second budget); a plan that uses them up ends
    unconverged. Under ``vmap`` the batch runs as long as its longest plan, so the cap bounds a batch's time."""
    feasibility_tolerance: float = 0.05
    goal_tolerance: float = 0.3
    check_samples: int = 1024
    check_fraction: float = 1.0
    """share of the duration the collision checks cover. 1: a success is collision-free to its end. EGO-Planner
    checks only the nearer 2/3, which suits a receding horizon (the closed loop replans before the rest)"""
    back_end: str = "lbfgs"
    """"lbfgs": L-BFGS with optax's zoom line search, each minimisation to convergence (the module doc), or
    "fixed": the same rounds, checks and statuses with the same work in every plan (``fixed``; ``optimizer_loop``
    says more)"""
    fixed: FixedWork = FixedWork()
    """the fixed-work back end's schedule (read only when ``back_end`` is "fixed")"""


# ----------------------------------------------------------------------------------------------
# Checks
# ----------------------------------------------------------------------------------------------


def check_trajectory(m: OccupancyMap, q: jax.Array, mask: jax.Array, dt: jax.Array, samples: int, fraction: float = 1.0,
                     movers: jax.Array | None = None):
    """Sample the first ``fraction`` of the curve's duration at ``samples`` uniform times: (any sample occupied
    or inside a mover, one so at t <= dt)."""
    t = jnp.linspace(0.0, fraction, samples) * (num_valid(mask) - 3) * dt
    pos, _, _ = evaluate_bspline(q, mask, dt, t)
    hit = is_occupied(m, pos) | dynamic_hits(movers, pos, t)
    return jnp.any(hit), jnp.any(hit & (t <= dt))


# ----------------------------------------------------------------------------------------------
# Solver: one while loop, one L-BFGS iteration per pass
# ----------------------------------------------------------------------------------------------
#
# The rebound rounds, restarts and the refine stage are phases of a single ``lax.while_loop`` whose body
# is one L-BFGS iteration of whichever minimisation a plan is in. Nested loops (a loop of rounds around
# an L-BFGS loop) give the same result for one plan, but under ``vmap`` each round would run until the
# slowest plan of the batch ends *that round*: the batch would pay the sum over rounds of the maxima. Here it
# pays the maximum of the totals (and a finished plan's line search ends at once, see ``_objective``).
#
# A round's end (new pairs, the collision check, a restart, time re-allocation) is the loop's *rare* step
# (``lane_pool.Loop``): an iteration that ends a round only marks it ``due``. Under ``vmap`` the rare step
# then runs at once (in every iteration where some plan needs it: with many plans, nearly all of them); in a
# lane pool the lanes with a due step wait until enough of them do. The rare step also evaluates the cost
# and gradient where the next minimisation starts (a plan's first one too), which its first line search begins
# from, so an iteration evaluates the cost only in its line search; and the evaluation runs at the width of the
# pool, not at the width of a harvest's ``init`` (XLA rounds the last bit differently at other widths).

_ROUND, _REFINE, _DONE = 0, 1, 2
# What a plan's rare step has to do: nothing; evaluate where a minimisation starts; end a round, which
# converged or hit its cap, or which a rebound stopped (and then evaluate).
_DUE_NONE, _DUE_START, _DUE_END, _DUE_REBOUND = 0, 1, 2, 3


def _lbfgs(cfg: OptimizerConfig) -> optax.GradientTransformationExtraArgs:
    # optax's zoom line search, evaluating the cost once per iteration under vmap (optax's evaluates it twice)
    return optax.lbfgs(memory_size=cfg.lbfgs_memory,
                       linesearch=scale_by_zoom_linesearch(cfg.linesearch_steps, initial_guess_strategy="one"))


@flax.struct.dataclass
class _Loop:
    """The optimiser's state: the running minimisation (x, opt_state and its iteration count it) of the
    current phase, the phase's problem (the re-timed one in the refine phase), the collision model's data
    and the ground flags, the rebound bookkeeping (status: RUNNING while rounds remain), and what the rare step
    has to do (due: one of the _DUE codes)."""

    x: jax.Array
    opt_state: Any
    it: jax.Array
    phase: jax.Array
    problem: Problem
    ground: jax.Array
    data: Any
    lambda_collision: jax.Array
    rounds: jax.Array
    rebounds: jax.Array
    restarts: jax.Array
    iterations: jax.Array
    status: jax.Array
    due: jax.Array


@flax.struct.dataclass
class OptResult:
    """Optimised curve: control_points (N, 3) m, mask (N,), dt s, ground (N,) frozen-z points, success,
    collision_free, feasible, reached (end within goal_tolerance), terms (CostTerms), cost (weighted), iterations, rebounds, restarts."""

    control_points: jax.Array
    mask: jax.Array
    dt: jax.Array
    ground: jax.Array
    success: jax.Array
    collision_free: jax.Array
    feasible: jax.Array
    reached: jax.Array
    terms: CostTerms
    cost: jax.Array
    iterations: jax.Array
    rebounds: jax.Array
    restarts: jax.Array


def _restart_lbfgs(s: _Loop, opt) -> _Loop:
    """A new minimisation from ``s.x``."""
    return s.replace(opt_state=opt.init(s.x), it=jnp.int32(0))


def _rebound(term, m, s: _Loop, q: jax.Array) -> jax.Array:
    """() bool: a point of q (N, 3) newly in collision (one the collision term does not know yet) once the curve is
    smooth enough (mean squared jerk per window below 0.1 m^2)."""
    smooth_enough = smoothness_cost(q, s.problem.mask) / jnp.maximum(num_valid(s.problem.mask) - 6, 1) < 0.1
    return smooth_enough & jnp.any(term.new_hits(s.data, m, q, s.problem.free))


def _end_round(cfg, term, m, start_vel, start_acc, s: _Loop, rebound: jax.Array, branch=when) -> _Loop:
    """A rebound round ended (``rebound``: a new collision stopped it; else it converged or hit the cap):
    new pairs and another round, a restart, or the verdict, then the refine phase (re-timed, from ``x``) or the
    end. ``branch`` runs the conditional parts (``lane_pool.when``, or ``lane_pool.select`` in fixed-work code);
    the caller restarts its minimisation from the returned ``x``."""
    problem, rows = s.problem, s.problem.free
    q = assemble(s.x, problem, s.ground)
    s = s.replace(x=q, rounds=s.rounds + 1)

    def after_rebound(s):
        data, ground = term.on_rebound(s.data, m, q, rows, s.ground)
        return s.replace(data=data, ground=ground, rebounds=s.rebounds + 1)

    def after_convergence(s):
        hit, hit_early = check_trajectory(m, q, problem.mask, problem.dt, cfg.check_samples, cfg.check_fraction, problem.movers)
        restart = hit & ~hit_early & (s.restarts < cfg.max_restarts)
        s = s.replace(status=jnp.where(hit, jnp.where(restart, RUNNING, FAILED), SUCCESS).astype(jnp.int32))

        def restarted(s):
            data, ground = term.on_restart(s.data, m, q, rows, s.ground)
            return s.replace(data=data, ground=ground, restarts=s.restarts + 1, lambda_collision=2.0 * s.lambda_collision)

        # New pairs only when restarting (a single plan then skips building them on success).
        return branch(restart, restarted, s)

    s = branch(rebound, after_rebound, s)
    s = branch(~rebound, after_convergence, s)
    s = s.replace(status=jnp.where((s.status == RUNNING) & (s.rounds >= cfg.max_rounds), FAILED, s.status))
    done = s.status != RUNNING
    needs_time = done & (feasibility_ratio(q, problem.mask, problem.dt, cfg.v_max, cfg.a_max) > 1.0 + cfg.feasibility_tolerance)
    s = branch(needs_time, lambda s: _retimed(cfg, start_vel, start_acc, s), s)
    return s.replace(phase=jnp.where(done, jnp.where(needs_time, _REFINE, _DONE), _ROUND).astype(jnp.int32))


def _retimed(cfg, start_vel, start_acc, s: _Loop) -> _Loop:
    """Time re-allocation: stretch dt by the feasibility ratio and re-fit (``x`` the re-fitted curve); the refine
    phase then polishes the curve with the fitness cost against the re-timed reference."""
    q, problem = s.x, s.problem
    stretch = jnp.maximum(feasibility_ratio(q, problem.mask, problem.dt, cfg.v_max, cfg.a_max), 1.0)
    q_new, mask, dt = retime_bspline(q, problem.mask, problem.dt, stretch, start_vel, start_acc)
    reference, _, _ = evaluate_bspline(q_new, mask, dt, jnp.arange(q.shape[0]) * dt)
    q_new = q_new.at[:, 2].set(jnp.where(s.ground, problem.z_ground, q_new[:, 2]))
    refined = problem.replace(base=q_new, mask=mask, dt=dt, reference=reference, free=problem.free & mask)
    return s.replace(problem=refined, x=q_new)


def _objective(cfg, term, m, s: _Loop):
    """The current phase's weighted cost as a function of the free control points."""
    refine, active = s.phase == _REFINE, s.phase != _DONE

    def fun(x):
        terms = cost_terms(x, s.problem, s.ground, cfg, term, s.data, m, refine)
        # A finished plan (vmap runs it with the rest) sees a flat cost, so its line search ends at once.
        return jnp.where(active, weighted_cost(terms, cfg, jnp.where(refine, 0.0, s.lambda_collision)), 0.0)

    return fun


def _evaluated(cfg, term, m, s: _Loop) -> _Loop:
    """``s`` with the cost and gradient at ``s.x`` stored in the L-BFGS state: where a (re)started minimisation's
    first line search begins (optax's value_and_grad_from_state would compute them through a cond, which vmap
    runs in every iteration)."""
    value, grad = jax.value_and_grad(_objective(cfg, term, m, s))(s.x)
    return s.replace(opt_state=optax.tree.set(s.opt_state, value=value, grad=grad))


def _close(cfg, s: _Loop, refined: jax.Array) -> _Loop:
    """After an iteration that leaves no round's end due, or after a round's end: a plan out of its iteration
    budget ends (a round unconverged; a refine phase with its verdict already given), and so does a ``refined`` one."""
    over = (s.due == _DUE_NONE) & (s.phase != _DONE) & (s.iterations >= cfg.max_total_iterations)
    s = s.replace(status=jnp.where(over & (s.status == RUNNING), FAILED, s.status).astype(jnp.int32))
    return when(refined | over, lambda s: s.replace(x=assemble(s.x, s.problem, s.ground), phase=jnp.int32(_DONE)), s)


def _iteration(cfg, term, m, opt, s: _Loop) -> _Loop:
    """One L-BFGS iteration (optax, zoom line search) of the current phase; a minimisation ends at the
    LBFGS-Lite criterion |g| < eps max(1, |x|), at its iteration cap, or (rounds only) at a rebound: a
    point newly in collision once the curve is smooth enough. A round that ends is left ``due``."""
    refine, active = s.phase == _REFINE, s.phase != _DONE
    fun = _objective(cfg, term, m, s)
    value = jnp.where(active, optax.tree.get(s.opt_state, "value"), 0.0)
    grad = jnp.where(active, optax.tree.get(s.opt_state, "grad"), 0.0)
    eps = jnp.where(refine, cfg.refine_g_epsilon, cfg.g_epsilon)
    converged = jnp.sqrt(jnp.sum(grad**2)) < eps * jnp.maximum(1.0, jnp.sqrt(jnp.sum(s.x**2)))
    updates, opt_state = opt.update(grad, s.opt_state, s.x, value=value, grad=grad, value_fn=fun)
    x = optax.apply_updates(s.x, updates)
    finite = jnp.all(jnp.isfinite(x))
    x = jnp.where(converged | ~finite, s.x, x)

    rebound = ~refine & (s.it > 3) & _rebound(term, m, s, assemble(x, s.problem, s.ground))
    it = s.it + 1
    # A finished plan's flat cost reads as converged: without ``active`` its lane would ask for a round's end every
    # iteration, and under vmap that makes every plan pay for it (vmap discards a finished lane's results anyway).
    finished = active & (converged | ~finite | rebound | (it >= jnp.where(refine, cfg.refine_iterations, cfg.max_iterations)))
    due = jnp.where(finished & ~refine, jnp.where(rebound, _DUE_REBOUND, _DUE_END), _DUE_NONE).astype(jnp.int32)
    s = s.replace(x=x, opt_state=opt_state, it=it, iterations=s.iterations + 1, due=due)
    return _close(cfg, s, finished & refine)


def _round_end(cfg, term, m, opt, start_vel, start_acc, s: _Loop) -> _Loop:
    """The rare step: the due round's end and the budget check, then the cost and gradient where the plan goes on."""
    ended, rebound = s.due >= _DUE_END, s.due == _DUE_REBOUND
    s = when(ended, lambda s: _restart_lbfgs(_end_round(cfg, term, m, start_vel, start_acc, s, rebound), opt), s)
    s = s.replace(due=jnp.int32(_DUE_NONE))
    s = _close(cfg, s, jnp.bool_(False))
    return when(s.phase != _DONE, lambda s: _evaluated(cfg, term, m, s), s)


@flax.struct.dataclass
class OptInput:
    """One optimisation's inputs (what ``optimize`` takes besides the term and config): the collision term's
    data, the map, the problem, the initial ground flags (N,), start velocity and acceleration (3,)."""

    data: Any
    m: OccupancyMap
    problem: Problem
    ground: jax.Array
    start_vel: jax.Array
    start_acc: jax.Array


def _initial(cfg: OptimizerConfig, x: OptInput, opt_state, due) -> _Loop:
    """The optimiser's state before its first round: the initial curve, no rounds, RUNNING."""
    x0 = assemble(x.problem.base, x.problem, x.ground)
    return _Loop(
        x=x0,
        opt_state=opt_state(x0),
        it=jnp.int32(0),
        phase=jnp.int32(_ROUND),
        problem=x.problem,
        ground=x.ground,
        data=x.data,
        lambda_collision=jnp.asarray(cfg.lambda_collision, jnp.float32),
        rounds=jnp.int32(0),
        rebounds=jnp.int32(0),
        restarts=jnp.int32(0),
        iterations=jnp.int32(0),
        status=jnp.int32(RUNNING),
        due=jnp.int32(due),
    )


def _finish(cfg: OptimizerConfig, term, x: OptInput, s: _Loop) -> OptResult:
    """The final checks of an ended run: collision-free (``check_trajectory``), feasible (velocity, acceleration
    and ground curvature within 1 + ``feasibility_tolerance`` of their limits), at the goal; the terms and cost."""
    m, problem = x.m, x.problem
    q, mask, dt = s.x, s.problem.mask, s.problem.dt
    final = problem.replace(base=q, mask=mask, dt=dt)
    hit, _ = check_trajectory(m, q, mask, dt, cfg.check_samples, cfg.check_fraction, problem.movers)
    kappa, triple = ground_curvatures(q, mask, s.ground)
    tol = 1.0 + cfg.feasibility_tolerance
    feasible = feasibility_ratio(q, mask, dt, cfg.v_max, cfg.a_max) <= tol
    feasible &= jnp.all(~triple | (kappa <= cfg.kappa_max * tol))
    reached = jnp.sqrt(terminal_cost(q, mask, problem.goal)) <= cfg.goal_tolerance
    terms = cost_terms(q, final, s.ground, cfg, term, s.data, m, False)
    return OptResult(
        control_points=q,
        mask=mask,
        dt=dt,
        ground=s.ground,
        success=(s.status == SUCCESS) & ~hit & feasible & reached,
        collision_free=~hit,
        feasible=feasible,
        reached=reached,
        terms=terms,
        cost=weighted_cost(terms, cfg, cfg.lambda_collision),
        iterations=s.iterations,
        rebounds=s.rebounds,
        restarts=s.restarts,
    )


def _lbfgs_loop(term: CollisionTerm, cfg: OptimizerConfig) -> Loop:
    """The L-BFGS back end: one L-BFGS iteration per step, a round's end as the rare step."""
    opt = _lbfgs(cfg)

    def body(x: OptInput, s: _Loop) -> _Loop:
        return _iteration(cfg, term, x.m, opt, s)

    def rare(x: OptInput, s: _Loop) -> _Loop:
        return _round_end(cfg, term, x.m, opt, x.start_vel, x.start_acc, s)

    return Loop(init=lambda x: _initial(cfg, x, opt.init, _DUE_START), cond=lambda x, s: s.phase != _DONE, body=body,
                finish=lambda x, s: _finish(cfg, term, x, s), rare=rare, wants_rare=lambda x, s: s.due != _DUE_NONE)


# ----------------------------------------------------------------------------------------------
# Fixed-work back end: the same rounds with the same work in every plan
# ----------------------------------------------------------------------------------------------
#
# Every plan runs ``FixedWork.rounds`` rounds of ``steps`` damped Newton steps (a ``lax.scan``; each step's line
# search tries its step sizes at once), each round ended by ``_end_round`` with ``lane_pool.select`` (every branch
# computed, no loop), then ``refine_steps`` in the refine stage. A plan whose verdict came early keeps its curve
# through the remaining steps (its steps are computed and discarded). No while loop: under ``vmap`` no lane waits.
# A rebound is looked for at a round's end only (the L-BFGS back end stops a minimisation at one).


def _newton_steps(cfg: OptimizerConfig, term, m, s: _Loop, phase: int, steps: int) -> _Loop:
    """``steps`` damped Newton steps on the current phase's objective from ``s.x`` for a plan in ``phase``; any
    other plan's curve (and one that would not be finite) is kept."""
    fun = _objective(cfg, term, m, s)
    vm = variable_mask(s.problem, s.ground)

    def step(x, _):
        return newton_step(fun, x, vm, cfg.fixed.damping, cfg.fixed.backtracks, fallback=True,
                           band=cfg.fixed.hessian_band), None

    x = jax.lax.scan(step, s.x, None, length=steps)[0]
    return s.replace(x=jnp.where((s.phase == phase) & jnp.all(jnp.isfinite(x)), x, s.x))


def _fixed_round(cfg: OptimizerConfig, term, x: OptInput, s: _Loop) -> _Loop:
    """One rebound round of a plan still in its rounds: the Newton steps, then the round's end (a rebound if the
    curve reached a new collision)."""
    s = _newton_steps(cfg, term, x.m, s, _ROUND, cfg.fixed.steps)
    rebound = _rebound(term, x.m, s, assemble(s.x, s.problem, s.ground))
    end = lambda s: _end_round(cfg, term, x.m, x.start_vel, x.start_acc, s, rebound, branch=select)
    return select(s.phase == _ROUND, end, s)


def _fixed_run(cfg: OptimizerConfig, term, x: OptInput, s: _Loop) -> _Loop:
    """A whole optimisation of fixed work: the rounds, then the refine stage; ``iterations`` counts every step."""
    s = jax.lax.scan(lambda s, _: (_fixed_round(cfg, term, x, s), None), s, None, length=cfg.max_rounds)[0]
    s = _newton_steps(cfg, term, x.m, s, _REFINE, cfg.fixed.refine_steps)
    work = cfg.max_rounds * cfg.fixed.steps + cfg.fixed.refine_steps
    return s.replace(x=assemble(s.x, s.problem, s.ground), phase=jnp.int32(_DONE), iterations=jnp.int32(work))


def _fixed_loop(term: CollisionTerm, cfg: OptimizerConfig) -> Loop:
    """The fixed-work back end as a one-pass ``Loop`` (its whole run is one ``body`` call)."""
    cfg = dataclasses.replace(cfg, max_rounds=cfg.fixed.rounds)
    return Loop(init=lambda x: _initial(cfg, x, lambda x0: (), _DUE_NONE), cond=lambda x, s: s.phase != _DONE,
                body=lambda x, s: _fixed_run(cfg, term, x, s), finish=lambda x, s: _finish(cfg, term, x, s),
                one_pass=True)


def optimizer_loop(term: CollisionTerm, cfg: OptimizerConfig) -> Loop:
    """``optimize`` as a ``lane_pool.Loop`` over ``OptInput``: for pooled batches. ``cfg.back_end`` "lbfgs": one
    L-BFGS iteration per step, each minimisation to convergence, a round's end as the rare step; "fixed": a
    one-pass loop of the same rounds, round ends, refine stage and final checks (so the same statuses) with
    ``cfg.fixed``'s fixed number of damped Newton steps in each, and no data-dependent control flow."""
    if cfg.back_end == "lbfgs":
        return _lbfgs_loop(term, cfg)
    if cfg.back_end == "fixed":
        return _fixed_loop(term, cfg)
    raise ValueError(f"OptimizerConfig.back_end {cfg.back_end!r} is not 'lbfgs' or 'fixed'")


def optimize(term: CollisionTerm, data, m: OccupancyMap, problem: Problem, ground, cfg: OptimizerConfig, start_vel, start_acc) -> OptResult:
    """Run the rebound/restart rounds, then time re-allocation when needed; the start state is kept.

    problem.base holds the initial control points (N, 3); ground (N,) their initial frozen-z flags.
    Rounds: rebound -> new pairs and resume; converged -> check the curve for collisions: a hit in the first
    segment fails, another hit restarts with lc' doubled (at most ``max_restarts``), none succeeds; at most
    ``max_rounds``. Then the refine phase if the feasibility ratio exceeds 1 + ``feasibility_tolerance``.
    """
    return run(optimizer_loop(term, cfg), OptInput(data, m, problem, ground, start_vel, start_acc))
