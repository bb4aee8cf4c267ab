"""Differentiable plans: gradients of the back end's solution with respect to the plan's continuous inputs.

``planner.plan`` is a ``lax.while_loop`` (search, L-BFGS rounds, rebounds, restarts), which reverse mode cannot
differentiate. Here a plan is split in two:

1. the *discrete forward* (``plan_fixed``): the ordinary pipeline (``planner.plan_with_collision``'s steps, the
   same functions), which also returns what its last minimisation held fixed: a ``FixedPlan``;
2. the *continuous solve* (``solve``): the control points Q* (N, 3) m as the stationary point of that last
   minimisation's objective J(Q; theta), polished by damped Newton steps from the back end's result, with an
   implicit-function gradient (``jax.custom_vjp``): grad_Q J(Q*, theta) = 0 gives
   dQ*/dtheta = -H^-1 d(grad_Q J)/dtheta, H the Hessian of J over the free variables. The backward pass
   solves (H + lambda I) v = Qbar (one dense solve: at most 3N unknowns) and returns
   theta_bar = -(d(grad_Q J)/dtheta)^T v (a vector-Jacobian product of ``jax.grad``).

theta is a ``PlanParams`` (a pytree of arrays): start state, goal, the cost weights and limits the cost reads
(the ``OptimizerConfig`` floats; ``costs.cost_terms`` and ``costs.weighted_cost`` read them by attribute, so a
``PlanParams`` stands in for the config) and the flying-energy weight (read only by ``energy``). The objective is
the optimiser's own (``costs.cost_terms`` + ``costs.weighted_cost``); nothing of it is re-implemented.

Held fixed (the discrete parts; their derivative is zero or undefined): the search path, the anchor pairs and
guide (the collision term's data), the ground/air assignment, which rows are free, the mask (number of control
points), the knot interval dt (so the duration), the restarts' collision-weight doubling (as a factor), whether
the plan was re-timed and, in a re-timed plan, the fitness stage's reference curve. theta moves the fixed
boundary rows (start rows: ``boundary_control_points`` of the start state; fixed end rows: translated with the
goal) and every term. The map enters the {p, v} collision term only through the pairs, so its gradient there is
zero; a smooth clearance to the map is ``soft_clearance`` on the map's distance field (differentiable in the
field's values). docs/differentiable-planning.md says more.

``solve_unrolled`` is the reference: the same objective minimised by a fixed number of L-BFGS steps (a
``lax.scan``, differentiated by reverse mode through every step) from the last stage's initial curve.
"""

from __future__ import annotations

import dataclasses
import functools

import flax.struct
import jax
import jax.numpy as jnp

from omega_jax.geometry.bspline import boundary_control_points, evaluate_bspline, num_valid
from omega_jax.planning import costs, lane_pool
from omega_jax.planning import planner as _planner
from omega_jax.planning.bspline_optimizer import OptimizerConfig, OptResult, optimizer_loop
from omega_jax.planning.costs import CostTerms, Problem, assemble, cost_terms, weighted_cost
from omega_jax.planning.inflated_map import OccupancyMap, make_map
from omega_jax.planning.newton import damped_hessian, line_step, masked_solve, newton_step
from omega_jax.planning.planner import PlannerConfig, PlanResult, pair_term
from omega_jax.planning.planner_esdf import trilinear

__all__ = [
    "DiffPlan",
    "FixedPlan",
    "PlanParams",
    "SolveOptions",
    "curve_energy",
    "energy",
    "objective",
    "plan_differentiable",
    "plan_fixed",
    "plan_params",
    "soft_clearance",
    "solve",
    "solve_unrolled",
    "to_dtype",
    "variable_mask",
]


@flax.struct.dataclass
class PlanParams:
    """The continuous inputs theta, every leaf an array: start_pos, start_vel, start_acc, goal (3,) m, m/s,
    m/s^2, m; the cost weights lambda_* () (``OptimizerConfig``'s names and meaning; lambda_collision is the
    first round's, a restart's doubling is held fixed as a factor); the limits v_max () m/s, a_max () m/s^2,
    kappa_max () 1/m, mover_margin () m; w_air () the flying-energy weight (``KinoAstarConfig.w_air``'s units:
    energy per second airborne; read by ``energy``, not by the back end's cost)."""

    start_pos: jax.Array
    start_vel: jax.Array
    start_acc: jax.Array
    goal: jax.Array
    lambda_smooth: jax.Array
    lambda_collision: jax.Array
    lambda_feasibility: jax.Array
    lambda_terminal: jax.Array
    lambda_curvature: jax.Array
    lambda_fitness: jax.Array
    lambda_dynamic: jax.Array
    v_max: jax.Array
    a_max: jax.Array
    kappa_max: jax.Array
    mover_margin: jax.Array
    w_air: jax.Array


_DEFAULT_CONFIG = PlannerConfig()
_CONFIG_FIELDS = ("lambda_smooth", "lambda_collision", "lambda_feasibility", "lambda_terminal", "lambda_curvature",
                  "lambda_fitness", "lambda_dynamic", "v_max", "a_max", "kappa_max", "mover_margin")


def plan_params(start_pos, start_vel, start_acc, goal, config: PlannerConfig = _DEFAULT_CONFIG, dtype=jnp.float32) -> PlanParams:
    """theta at ``config``'s values (the optimiser's, ``config.optimizer``, and the search's w_air) and the given
    start state and goal (3,); every leaf of ``dtype``."""
    opt = config.optimizer
    f = lambda v: jnp.asarray(v, dtype)
    return PlanParams(start_pos=f(start_pos), start_vel=f(start_vel), start_acc=f(start_acc), goal=f(goal),
                      w_air=f(config.search.w_air), **{k: f(getattr(opt, k)) for k in _CONFIG_FIELDS})


@flax.struct.dataclass
class FixedPlan:
    """What the last minimisation of a plan's back end held fixed, and where it ended.

    x0 (N, 3) m: the back end's result (the solve's starting point); init (N, 3) m: that minimisation's initial
    curve (``solve_unrolled``'s starting point); problem: its ``Problem`` (fixed rows, free rows, mask, dt,
    reference; the goal is replaced by theta's); ground (N,) frozen-z rows; data: the collision term's pytree;
    m: the inflated map; collision_scale (): its collision weight over the first round's (2^restarts);
    refined () bool: the last stage was the re-timed fitness stage; start_pos, start_vel, start_acc, goal (3,):
    the start state and goal the forward used (theta's fixed rows are expressed relative to them); result: the
    forward's ``PlanResult``."""

    x0: jax.Array
    init: jax.Array
    problem: Problem
    ground: jax.Array
    data: object
    m: OccupancyMap
    collision_scale: jax.Array
    refined: jax.Array
    start_pos: jax.Array
    start_vel: jax.Array
    start_acc: jax.Array
    goal: jax.Array
    result: PlanResult


@dataclasses.dataclass(frozen=True)
class SolveOptions:
    """The continuous solve's settings (static). newton_steps: damped Newton steps from the back end's result
    (each with a backtracking line search over ``backtracks`` halvings; a step that lowers the cost by none is
    not taken); damping: Tikhonov lambda = damping * max(1, max |diag H|) added to the Hessian in the Newton
    steps and in the implicit backward solve (H is positive semi-definite at a minimum; lambda keeps the solve
    finite where it is near singular, at a relative bias of about lambda / (smallest eigenvalue));
    tolerance: the stationarity flag's bound on |grad| / max(1, |x|) (the optimiser's g_epsilon)."""

    newton_steps: int = 4
    backtracks: int = 12
    damping: float = 1e-10
    tolerance: float = 1e-3


@flax.struct.dataclass
class DiffPlan:
    """A plan whose control points carry the implicit gradient.

    control_points (N, 3) m (differentiable in ``params``), mask (N,), dt () s, ground (N,), params (theta),
    fixed (``FixedPlan``); terms (``CostTerms`` of the last stage's objective at Q*, differentiable) and cost ()
    that objective; residual () |grad_Q J| / max(1, |x|) at Q*; stationary () bool: residual <= tolerance (the
    implicit gradient assumes it); shift () m: max |Q* - the back end's result| (the back end stops at
    |g| < g_epsilon max(1, |x|), so along weakly curved directions Q* may lie decimetres away); success () the
    forward plan's. Where ``converged`` is false the gradient is still finite (the damped solve, at a
    non-stationary point or of a failed plan) but is not a plan's dQ*/dtheta."""

    control_points: jax.Array
    mask: jax.Array
    dt: jax.Array
    ground: jax.Array
    params: PlanParams
    fixed: FixedPlan
    terms: CostTerms
    cost: jax.Array
    residual: jax.Array
    stationary: jax.Array
    shift: jax.Array
    success: jax.Array

    @property
    def converged(self) -> jax.Array:
        """() bool: a successful plan at a stationary point (where the gradient is dQ*/dtheta)."""
        return self.stationary & self.success

    @property
    def duration(self) -> jax.Array:
        """(n - 3) dt s; held fixed (its gradient is zero)."""
        return (num_valid(self.mask) - 3) * self.dt


# ----------------------------------------------------------------------------------------------
# Discrete forward
# ----------------------------------------------------------------------------------------------


@flax.struct.dataclass
class _Kept(OptResult):
    """An ``OptResult`` with what its minimisation held fixed (``_planner._best`` and ``_after_retry`` select it
    with the rest)."""

    kept: dict = None


def _keeping_loop(term, cfg: OptimizerConfig) -> lane_pool.Loop:
    """``optimizer_loop`` whose result also keeps the last minimisation's fixed parts."""
    loop = optimizer_loop(term, cfg)

    def finish(x, s):
        res = loop.finish(x, s)
        kept = {"x0": s.x, "init": assemble(s.problem.base, s.problem, s.ground), "problem": s.problem,
                "ground": s.ground, "data": s.data, "collision_scale": s.lambda_collision / cfg.lambda_collision,
                # re-timing stretches dt by more than 1 + feasibility_tolerance
                "refined": s.problem.dt > x.problem.dt}
        return _Kept(**{f.name: getattr(res, f.name) for f in dataclasses.fields(OptResult)}, kept=kept)

    return dataclasses.replace(loop, finish=finish)


def plan_fixed(term, m: OccupancyMap, start_pos, start_vel, start_acc, goal, config: PlannerConfig,
               movers=None, goal_vel=None) -> FixedPlan:
    """The discrete forward: ``planner.plan_with_collision``'s pipeline (its own steps: pre-check, search,
    candidates, best candidate, retry from the other initial curve) with the back end's fixed parts kept.
    Inputs as ``plan_with_collision``'s (float32)."""
    cfg = config
    st, path, chosen = _planner.run_pipeline(term, m, start_pos, start_vel, start_acc, goal, cfg,
                                             _keeping_loop(term, cfg.optimizer), movers, goal_vel)
    result = _planner._plan_result(m, st, path, chosen, cfg)
    return FixedPlan(**chosen.result.kept, m=m, start_pos=st.pos, start_vel=st.vel, start_acc=st.acc, goal=st.goal,
                     result=result)


# ----------------------------------------------------------------------------------------------
# The objective J(x; theta) and its stationary point
# ----------------------------------------------------------------------------------------------


def _problem(params: PlanParams, fixed: FixedPlan) -> Problem:
    """The last stage's problem at theta: start rows moved by the change of their ``boundary_control_points``,
    fixed end rows translated with the goal, theta's goal; exactly ``fixed.problem`` at the forward's theta."""
    p = fixed.problem
    dt = p.dt
    start = boundary_control_points(params.start_pos, params.start_vel, params.start_acc, dt) - boundary_control_points(
        fixed.start_pos, fixed.start_vel, fixed.start_acc, dt)
    index = jnp.arange(p.base.shape[0])
    end = (index >= 3) & p.mask & ~p.free
    shift = jnp.where((index < 3)[:, None], start[jnp.clip(index, 0, 2)], jnp.where(end[:, None], params.goal - fixed.goal, 0.0))
    return p.replace(base=p.base + shift, goal=params.goal)


def objective(term, x: jax.Array, params: PlanParams, fixed: FixedPlan) -> jax.Array:
    """J(x; theta) (): the last stage's weighted cost (the optimiser's ``cost_terms`` and ``weighted_cost``) at
    variables x (N, 3) m, with ``params`` in place of the config's floats."""
    terms = cost_terms(x, _problem(params, fixed), fixed.ground, params, term, fixed.data, fixed.m, fixed.refined)
    lam = jnp.where(fixed.refined, 0.0, params.lambda_collision * fixed.collision_scale)
    return weighted_cost(terms, params, lam)


def variable_mask(fixed: FixedPlan) -> jax.Array:
    """(N, 3) bool: the entries of x the minimisation moves (free rows; not the z of ground rows)."""
    return costs.variable_mask(fixed.problem, fixed.ground)


def _hessian(term, x, params, fixed, damping):
    """Damped Hessian (3N, 3N) of J over the variables, identity on the other entries."""
    return damped_hessian(lambda z: objective(term, z, params, fixed), x, variable_mask(fixed), damping)


def _newton(term, opts: SolveOptions, x, params, fixed):
    fun = lambda z: objective(term, z, params, fixed)
    vm = variable_mask(fixed)

    def step(x, _):
        return newton_step(fun, x, vm, opts.damping, opts.backtracks), None

    return jax.lax.scan(step, x, None, length=opts.newton_steps)[0]


@functools.partial(jax.custom_vjp, nondiff_argnums=(0, 1))
def _stationary(term, opts: SolveOptions, x0, params, fixed):
    """Q*'s variables (N, 3): Newton-polished from x0; backward by the implicit function theorem."""
    return _newton(term, opts, x0, params, fixed)


def _stationary_fwd(term, opts, x0, params, fixed):
    x = _newton(term, opts, x0, params, fixed)
    return x, (x, params, fixed)


def _stationary_bwd(term, opts, res, x_bar):
    x, params, fixed = res
    h, vm = _hessian(term, x, params, fixed, opts.damping)
    v = masked_solve(h.T, vm, x_bar.reshape(-1)).reshape(x.shape)
    _, vjp = jax.vjp(lambda p: jax.grad(objective, argnums=1)(term, x, p, fixed), params)
    (params_bar,) = vjp(-v)
    fixed_bar = jax.tree.map(lambda a: jnp.zeros_like(a) if jnp.issubdtype(a.dtype, jnp.inexact)
                             else jnp.zeros(a.shape, jax.dtypes.float0), fixed)
    return jnp.zeros_like(x), params_bar, fixed_bar


_stationary.defvjp(_stationary_fwd, _stationary_bwd)


def _diff_plan(term, x, params: PlanParams, fixed: FixedPlan, tolerance: float) -> DiffPlan:
    problem = _problem(params, fixed)
    q = assemble(x, problem, fixed.ground)
    g = jax.grad(objective, argnums=1)(term, jax.lax.stop_gradient(x), jax.lax.stop_gradient(params), fixed)
    g = jnp.where(variable_mask(fixed), g, 0.0)
    residual = jnp.sqrt(jnp.sum(g**2)) / jnp.maximum(1.0, jnp.sqrt(jnp.sum(jax.lax.stop_gradient(x) ** 2)))
    terms = cost_terms(x, problem, fixed.ground, params, term, fixed.data, fixed.m, fixed.refined)
    lam = jnp.where(fixed.refined, 0.0, params.lambda_collision * fixed.collision_scale)
    return DiffPlan(control_points=q, mask=problem.mask, dt=problem.dt, ground=fixed.ground, params=params, fixed=fixed,
                    terms=terms, cost=weighted_cost(terms, params, lam), residual=residual,
                    stationary=residual <= tolerance, shift=jnp.max(jnp.abs(jax.lax.stop_gradient(q) - fixed.x0)),
                    success=fixed.result.success)


def solve(term, params: PlanParams, fixed: FixedPlan, options: SolveOptions = SolveOptions()) -> DiffPlan:
    """The continuous solve: Q* (N, 3) m, the stationary point of ``objective`` near the back end's result, with
    the implicit gradient in ``params``. ``fixed`` is never differentiated (zero cotangents). Its dtype follows
    ``params`` and ``fixed`` (``to_dtype`` both to float64 for float64 gradients; the Hessian of the jerk cost
    is badly conditioned, about (pi / n)^6 between its extreme eigenvalues, though float32 gradients agreed with
    float64 ones to 2e-6 relative on the tests' problems)."""
    fixed = jax.lax.stop_gradient(fixed)
    x = _stationary(term, options, fixed.x0, params, fixed)
    return _diff_plan(term, x, params, fixed, options.tolerance)


def _lbfgs_direction(g, s_mem, y_mem, rho, gamma):
    """-H g by the two-loop recursion over memory (newest first; rows with rho 0 are empty and skipped)."""
    q = g
    alphas = []
    for i in range(s_mem.shape[0]):
        a = rho[i] * jnp.sum(s_mem[i] * q)
        q = q - a * y_mem[i]
        alphas.append(a)
    r = gamma * q
    for i in reversed(range(s_mem.shape[0])):
        b = rho[i] * jnp.sum(y_mem[i] * r)
        r = r + s_mem[i] * (alphas[i] - b)
    return -r


def solve_unrolled(term, params: PlanParams, fixed: FixedPlan, steps: int, method: str = "newton", memory: int = 8,
                   backtracks: int = 20, damping: float = 1e-10, tolerance: float = 1e-3) -> DiffPlan:
    """The same objective minimised by ``steps`` iterations from ``fixed.init`` (the last stage's initial curve) as
    a ``lax.scan``, differentiated by reverse mode through every iteration (memory O(steps)); the reference for
    ``solve``'s implicit gradient.

    method "newton": damped Newton steps (``SolveOptions``' step, Hessian included in the derivative): once the
    iterates converge, one more step's derivative is -H^-1 d(grad J)/dtheta, so a long unroll's gradient is the
    implicit one. method "lbfgs": L-BFGS (``memory`` pairs, Armijo backtracking over ``backtracks`` halvings of a
    unit step) with the curvature memory and the step sizes as constants (``stop_gradient``), so each step's
    derivative is I - alpha H_k grad^2 J; its iterates converge like the back end's, but its derivative converges
    only as fast as the memory covers the derivative's directions, and on the jerk cost's weakly curved modes that
    takes far longer than the iterates (docs/differentiable-planning.md). A pair (s, y) with s.y <= 1e-12 |s| |y|
    or |s| at rounding level is not stored."""
    fixed = jax.lax.stop_gradient(fixed)
    if method == "newton":
        options = SolveOptions(newton_steps=steps, backtracks=backtracks, damping=damping)
        return _diff_plan(term, _newton(term, options, fixed.init, params, fixed), params, fixed, tolerance)
    if method != "lbfgs":
        raise ValueError(f"solve_unrolled: method {method!r} is not 'newton' or 'lbfgs'")
    vm = variable_mask(fixed)
    fun = lambda z: objective(term, z, params, fixed)
    x0 = fixed.init
    size = x0.size
    zeros = jnp.zeros((memory, size), x0.dtype)

    def step(carry, _):
        x, s_mem, y_mem, rho, gamma = carry
        value, g = jax.value_and_grad(fun)(x)
        g = jnp.where(vm, g, 0.0)
        first = jnp.sum(rho != 0) == 0
        # First step: the gradient scaled to at most a unit step (the line search halves from there).
        scale0 = 1.0 / jnp.maximum(1.0, jnp.sqrt(jnp.sum(g**2)))
        d = _lbfgs_direction(g.reshape(size), s_mem, y_mem, rho, jnp.where(first, scale0, gamma)).reshape(x.shape)
        d = jnp.where(vm, d, 0.0)
        slope = jnp.sum(g * d)
        d = jnp.where(slope < 0, d, -scale0 * g)  # not a descent direction: steepest descent
        slope = jnp.sum(g * d)
        x_new = line_step(fun, x, d, value, slope, backtracks)
        g_new = jnp.where(vm, jax.grad(fun)(x_new), 0.0)
        # The curvature memory is a preconditioner: its derivative is dropped (differentiated, the pairs' tiny
        # differences near convergence make it explode), so each step's derivative is I - alpha H_k grad^2 J.
        s, y = jax.lax.stop_gradient(((x_new - x).reshape(size), (g_new - g).reshape(size)))
        sy, yy = jnp.sum(s * y), jnp.sum(y * y)
        keep = (sy > 1e-12 * jnp.sqrt(jnp.sum(s * s) * yy)) & (jnp.sqrt(jnp.sum(s * s)) > 1e3 * jnp.finfo(x.dtype).eps * jnp.maximum(1.0, jnp.sqrt(jnp.sum(x * x))))
        safe_sy = jnp.where(keep, sy, 1.0)
        push = lambda mem, new: jnp.where(keep, jnp.concatenate([new[None], mem[:-1]]), mem)
        carry = (x_new, push(s_mem, s), push(y_mem, y), push(rho, 1.0 / safe_sy),
                 jnp.where(keep, safe_sy / jnp.where(keep, yy, 1.0), gamma))
        return carry, None

    init = (x0, zeros, zeros, jnp.zeros(memory, x0.dtype), jnp.ones((), x0.dtype))
    x = jax.lax.scan(step, init, None, length=steps)[0][0]
    return _diff_plan(term, x, params, fixed, tolerance)


def to_dtype(tree, dtype):
    """``tree`` with its floating leaves cast to ``dtype`` (e.g. a float32 ``FixedPlan`` and ``PlanParams`` to
    float64 under ``jax.enable_x64``); other leaves unchanged."""
    return jax.tree.map(lambda a: a.astype(dtype) if jnp.issubdtype(jnp.asarray(a).dtype, jnp.floating) else a, tree)


def plan_differentiable(occupancy, origin, resolution, start_pos, start_vel, start_acc, goal,
                        config: PlannerConfig = _DEFAULT_CONFIG, movers=None, goal_vel=None, params: PlanParams | None = None,
                        options: SolveOptions = SolveOptions()) -> DiffPlan:
    """``planner.plan`` whose control points carry the implicit gradient: the discrete forward (``plan_fixed``,
    float32, the {p, v} collision term) at the given start state and goal, then ``solve`` at ``params``
    (default: ``plan_params`` of those and ``config``). Differentiate through ``params``: the discrete forward
    takes the inputs' values only (it is not differentiated)."""
    m = make_map(occupancy, origin, resolution, config.robot_radius, config.max_inflation_voxels)
    f32 = lambda a: jax.lax.stop_gradient(jnp.asarray(a, jnp.float32))
    inputs = [f32(a) for a in (start_pos, start_vel, start_acc, goal)]
    term = pair_term(config)
    fixed = plan_fixed(term, m, *inputs, config, movers, goal_vel)
    params = plan_params(*inputs, config) if params is None else params
    return solve(term, params, fixed, options)


# ----------------------------------------------------------------------------------------------
# Scalars of a plan
# ----------------------------------------------------------------------------------------------


def curve_energy(control_points: jax.Array, mask: jax.Array, dt: jax.Array, z_ground: jax.Array, w_air: jax.Array,
                 samples: int = 256, w_time: float = 10.0, softness: float = 0.02) -> jax.Array:
    """A smooth energy () of a uniform cubic B-spline (control points (N, 3) m, mask (N,), knot interval dt s) in the
    search's units (``kinodynamic_astar``'s edge cost, integrated along the curve): int |a|^2 dt + w_time T +
    w_air int sigma((h - ground_judge) / softness) dt, h = z - z_ground the height above the floor (m), ground_judge
    0.1 m, T = (n - 3) dt; by the trapezoid rule over ``samples`` uniform times."""
    duration = (num_valid(mask) - 3) * dt
    t = jnp.linspace(0.0, 1.0, samples) * duration
    pos, _, acc = evaluate_bspline(control_points, mask, dt, t)
    air = jax.nn.sigmoid((pos[:, 2] - z_ground - 0.1) / softness)
    w = jnp.full(samples, 1.0).at[0].set(0.5).at[-1].set(0.5) * duration / (samples - 1)
    return jnp.sum(w * (jnp.sum(acc**2, -1) + w_air * air)) + w_time * duration


def energy(plan: DiffPlan, samples: int = 256, w_time: float = 10.0, softness: float = 0.02) -> jax.Array:
    """``curve_energy`` () of a plan's curve with theta's flying-energy weight w_air; T is held fixed
    (``DiffPlan.duration``)."""
    return curve_energy(plan.control_points, plan.mask, plan.dt, plan.fixed.problem.z_ground, plan.params.w_air,
                        samples, w_time, softness)


def soft_clearance(plan: DiffPlan, field: jax.Array, samples: int = 256, temperature: float = 0.05) -> jax.Array:
    """A smooth minimum () m of the distance field ``field`` (X, Y, Z) m (e.g. ``planner_esdf.esdf`` of the plan's
    map) along the curve: -temperature log mean exp(-d / temperature) over ``samples`` uniform times, d by
    trilinear interpolation. Differentiable in the control points and in the field's values (the map's smooth
    surrogate); between the sampled minimum and that + temperature log(samples)."""
    t = jnp.linspace(0.0, 1.0, samples) * plan.duration
    pos, _, _ = evaluate_bspline(plan.control_points, plan.mask, plan.dt, t)
    d = trilinear(field, plan.fixed.m, pos)
    return -temperature * (jax.nn.logsumexp(-d / temperature) - jnp.log(samples))
